"""The benchmark suite's own arithmetic (examples/benchmarks.py): errors, the Pareto front and the failure
classes. The benchmarks themselves are not tests (timings belong in their JSON); `--small` runs them."""
import importlib.util
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("benchmarks", EXAMPLES / "benchmarks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_pareto_front_keeps_only_undominated_points(bench):
    points = [(1.0, 0.5), (2.0, 0.1), (3.0, 0.2), (0.5, 0.9), (2.0, 0.1)]
    front = bench.pareto(points)
    assert [points[i] for i in front] == [(0.5, 0.9), (1.0, 0.5), (2.0, 0.1), (2.0, 0.1)]
    assert 2 not in front  # (3, 0.2) is dominated by (2, 0.1)


def test_dam_error_is_the_largest_relative_deviation(bench):
    ref = {"failure": None, "frames": [{"time": t, "front": 1.0 + t} for t in (0.0, 0.1, 0.2, 0.3)]}
    run = {"failure": None, "frames": [{"time": t, "front": (1.0 + t) * (1.0 + 0.1 * t)} for t in (0.0, 0.15, 0.3)]}
    err = bench.dam_error(run, ref, "front")
    assert err == pytest.approx(0.03 * 1.3 / 1.3, rel=0.05)  # at t = 0.3: 3 %
    assert bench.dam_error(dict(run, failure={"reason": "x"}), ref, "front") is None


def test_tgv_error_needs_the_frame_and_no_failure(bench):
    run = {"failure": None, "frames": [{"time": 0.5, "max_speed_error": -0.2, "l2_error": 0.3},
                                       {"time": 1.0, "max_speed_error": -0.1, "l2_error": 0.2}]}
    assert bench.tgv_error_at(run, 1.0) == (0.1, 0.2)
    assert bench.tgv_error_at(run, 2.0) is None
    assert bench.tgv_error_at(dict(run, failure={"reason": "x"}), 1.0) is None


def test_merge_keeps_the_other_runs_with_the_date_they_were_measured(bench, tmp_path):
    import argparse
    import json

    stored = {"machine": {"date": "2026-12-16"}, "t_end": {"taylor_green": 1.0, "dam_break": 0.6},
              "runs": [{"method": "wcsph", "case": "taylor_green"}, {"method": "isph", "case": "dam_break"},
                       {"method": "isph", "case": "taylor_green"}, {"method": "wcsph", "case": "dam_break", "date": "2026-12-14"}]}
    (tmp_path / "bench_chart.json").write_text(json.dumps(stored))
    args = argparse.Namespace(merge=True, out=tmp_path, methods=["isph"], cases=["taylor_green"])
    kept = bench._kept_runs(args, "bench_chart.json", stored["t_end"])
    # the isph Taylor-Green run is redone; the others stay, each with its own date (or the report's)
    assert [(r["method"], r["case"], r["date"]) for r in kept] == [
        ("wcsph", "taylor_green", "2026-12-16"), ("isph", "dam_break", "2026-12-16"), ("wcsph", "dam_break", "2026-12-14")]
    with pytest.raises(SystemExit, match="ran to"):
        bench._kept_runs(args, "bench_chart.json", {"taylor_green": 2.0, "dam_break": 0.6})


def test_paired_flatness_is_the_median_of_each_rounds_max_over_min(bench):
    # round 2 is a slow phase for every size: per-round ratios see through it, the per-size medians' ratio does not
    per = {1000: [2.0, 4.0, 2.2], 50000: [1.0, 2.0, 1.0], 200000: [1.1, 2.5, 1.2]}
    got = bench.paired_flatness_of(per)
    assert got["max_over_min_rounds"] == pytest.approx([2.0, 2.0, 2.2])
    assert got["max_over_min_median"] == pytest.approx(2.0)
    assert got["us_per_particle_step_median"] == {"1000": 2.2, "50000": 1.0, "200000": 1.2}
    with pytest.raises(ValueError, match="same number"):
        bench.paired_flatness_of({1000: [1.0, 2.0], 50000: [1.0]})
    with pytest.raises(ValueError, match="two sizes"):
        bench.paired_flatness_of({1000: [1.0]})


def test_paired_rounds_take_the_median_of_the_rounds_that_ran(bench):
    def row(dfsph, run, process, status="ok", code=0):
        return {"dfsph": {"wall_time_s": dfsph, "returncode": code},
                "vsph_jax": {"run_time_s": run, "process_wall_s": process, "status": status}}

    rows = [row(2.0, 2.2, 8.0), row(4.0, 3.0, 9.0), row(2.5, 2.5, 7.5), row(2.0, 1.0, 5.0, status="failed")]
    got = bench.summarise_pairs(rows)
    ratios = [r.get("ratio_run") for r in got["rounds"]]
    assert ratios[:3] == pytest.approx([1.1, 0.75, 1.0]) and ratios[3] is None
    assert got["median_ratio_run"] == pytest.approx(1.0)  # of 1.1, 0.75, 1.0: the failed round left out
    assert got["median_ratio_process"] == pytest.approx(3.0)  # 4.0, 2.25, 3.0
    assert got["median_dfsph_wall_time_s"] == pytest.approx(2.5) and got["median_vsph_run_time_s"] == pytest.approx(2.5)
    assert bench.summarise_pairs([row(2.0, 1.0, 5.0, code=1)])["median_ratio_run"] is None


def test_throughput_merge_keeps_the_other_methods_paired_flatness(bench):
    old = {"machine": {"date": "2026-12-19"}, "rows": [
        {"method": "wcsph", "dimension": 2, "us_per_particle_step": 0.6},
        {"method": "wcsph", "dimension": 2, "us_per_particle_step": 0.9}],
        "flatness_paired_2d": {"wcsph": {"max_over_min_median": 1.4, "date": "2026-12-19"}}}
    rows = [{"method": "isph", "dimension": 2, "us_per_particle_step": 3.0},
            {"method": "isph", "dimension": 2, "us_per_particle_step": 1.5},
            {"method": "isph", "dimension": 3, "us_per_particle_step": 9.0}]
    report = bench.merge_throughput(old, rows, ["isph"], "float32", {}, {"isph": {"max_over_min_median": 1.7}})
    assert report["flatness_max_over_min_2d"] == pytest.approx({"wcsph": 1.5, "isph": 2.0})  # 2D rows only
    paired = report["flatness_paired_2d"]
    assert paired["wcsph"] == {"max_over_min_median": 1.4, "date": "2026-12-19"}  # kept, with its own date
    assert paired["isph"]["max_over_min_median"] == 1.7 and paired["isph"]["date"] == bench.machine()["date"]


@pytest.mark.parametrize("reason,kind", [
    (None, "stable"), ("non-finite position or velocity", "NaN"), ("particle left the domain", "left domain"),
    ("fluid particle crossed a wall", "through wall"), ("pressure solve did not converge (relative residual 1)", "CG"),
    ("density error beyond its tolerance (max rho/rho0 - 1 = 0.2 > 0.05)", "density"),
    ("energy grew beyond its tolerance (E = 2 > E0 = 1 + 0.05 |E0|)", "energy")])
def test_failure_kinds_cover_every_driver_fault(bench, reason, kind):
    from vsph_jax.diagnostics import FAULTS

    assert bench._failure_kind(reason) == kind
    assert all(bench._failure_kind(f) != "other" for f in FAULTS)


@pytest.mark.slow
@pytest.mark.parametrize("what", ["chart", "stability"])
def test_small_benchmark_writes_its_figures(bench, tmp_path, what):
    import json

    assert bench.main([what, "--small", "--methods", "wcsph", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / f"bench_{what}.json").read_text())
    assert report["runs"] and all(r["method"] == "wcsph" for r in report["runs"])
    assert all(r["neighbor"]["reallocations"] >= 0 for r in report["runs"] if r["failure"] is None)
    assert (tmp_path / f"bench_{what}.png").stat().st_size > 1000
