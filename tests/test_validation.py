"""The validation scripts of examples/ at their small size (each must run and meet its own check).

The full-size results are committed under examples/results/ and quoted in README.md.
"""
import importlib.util
import json
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _script(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_poiseuille_small_meets_tolerance(tmp_path):
    assert _script("validate_poiseuille").main(["--small", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "validate_poiseuille_wcsph.json").read_text())
    assert report["max_error"] <= report["tolerance"]
    assert report["series_vs_refdata_max_abs"] is None or report["series_vs_refdata_max_abs"] < 1e-5
    assert (tmp_path / "validate_poiseuille_wcsph.png").stat().st_size > 1000


def test_dam_break_small_front(tmp_path):
    assert _script("validate_dam_break").main(["--small", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "validate_dam_break_isph.json").read_text())
    finest = report["runs"][-1]
    if finest["front_vs_martin_moyce"] is not None:  # ../shared/refdata present
        assert finest["front_vs_martin_moyce"]["max_abs"] < 0.2  # coarse (dx = a/10) and short (T <= 1.3)
        # the column falls with unilateral walls (measured 2.9 %); bilateral ones hold it up (measured 9.4 % here,
        # 81 % by tau = 2.2)
        assert finest["height_vs_martin_moyce"]["max_abs"] < 0.06
    assert report["runs"][0]["front_vs_finest_max_abs_rel"] < 0.2
    assert finest["Z"][-1] > finest["Z"][0] + 0.2  # the front moved


def test_cavity_small_runs(tmp_path):
    assert _script("validate_cavity").main(["--small", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "validate_cavity_cavity_re100_wcsph.json").read_text())
    assert len(report["u"]["sph"]) == len(report["u"]["ghia"]) == len(report["u"]["sph_window_mean"])
    assert all(abs(u) <= 1.5 for u in report["u"]["sph"])  # bounded by the lid speed (with margin)
    # the window's mean profiles: its 10 frames (the last at t_end), and an error that the mean's own profile gives
    assert report["window_samples"] == 10 and report["window_s"] == report["t_end"]
    assert 0 < report["linf_u_mean_over_lid"] != report["linf_u_over_lid"]
    inner = [0 < y < 1 for y in report["u"]["y"]]
    mean_err = max(abs(a - b) for a, b, keep in zip(report["u"]["sph_window_mean"], report["u"]["ghia"], inner) if keep)
    assert report["linf_u_mean_over_lid"] == pytest.approx(mean_err, rel=1e-12)


def test_cavity_small_runs_with_the_projection_standard_form(tmp_path):
    """The projection's standard form with shifting (the Re = 100 validation's settings, README) runs the
    coarse cavity to its end; a fault (density, wall crossing) would raise SimulationError here."""
    sets = ["projection=standard", "shifting=0.3", "cfl=0.125"]
    argv = ["--small", "--method", "isph", "--out", str(tmp_path)] + [a for kv in sets for a in ("--set", kv)]
    assert _script("validate_cavity").main(argv) == 0
    report = json.loads((tmp_path / "validate_cavity_cavity_re100_isph_standard.json").read_text())
    assert report["overrides"] == sets and report["t_end"] == 0.5
    assert all(abs(u) <= 1.5 for u in report["u"]["sph"])


def test_taylor_green_small_records_each_method(tmp_path):
    assert _script("validate_taylor_green").main(["--small", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "validate_taylor_green.json").read_text())
    assert {r["method"] for r in report["runs"]} == {"wcsph", "isph"}
    for r in report["runs"]:
        assert r["frames"][0]["l2_error"] < 1e-5  # the initial field is the analytic one
        assert r["failure"] is not None or r["frames"][-1]["time"] > 0.19  # ran to the end or says why


def test_taylor_green_projection_with_shifting_runs_through_its_early_clustering(tmp_path):
    """The projection's Taylor-Green settings of the benchmarks and the 2026-12-18 record (standard form, shifting
    0.3 a step, jitter 0.05 dx, Wendland at h = 1.85 dx; the stability map: stable to t = 10 at 30 x 30) at 30 x 30 to
    t = 0.5: through t = 0.2, where the unshifted state at a chunk's end is 6.2 % compressed and the shifted one the
    next step solves on is not (measured 2026-12-23; a closing check of the unshifted state stopped this run there)."""
    settings = ["projection=standard", "shifting=0.3", "perturbation=0.05", "cfl=0.5", "kernel=wendland_c2",
                "h_factor=1.85", "pressure_stabilization=0.2", "neighbor_capacity=1.25"]
    argv = ["--methods", "isph", "--n", "30", "--t-end", "0.5", "--out", str(tmp_path)]
    assert _script("validate_taylor_green").main(argv + [a for s in settings for a in ("--set", s)]) == 0
    (run,) = json.loads((tmp_path / "validate_taylor_green_shifting_isph.json").read_text())["runs"]
    assert run["failure"] is None and run["frames"][-1]["time"] > 0.49
    assert run["max_abs_speed_error"] < 0.1  # measured 4.3 %


@pytest.mark.slow
def test_constraint_drift_small(tmp_path):
    assert _script("constraint_drift").main(["--small", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "constraint_drift.json").read_text())
    velocity = [r for r in report["runs"] if r["constraint"] == "velocity"]
    assert all(r["failure"] is None and abs(r["volume_drift"][-1]) < 0.01 for r in velocity)
