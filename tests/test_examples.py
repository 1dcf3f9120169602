"""The parameter-identification and control scripts of examples/ run end to end at their small size.

Each script exits 1 when it misses its stated tolerance (the scripts check it themselves, from the
recovered value against the truth they were given), so these tests pass only if the fit works. The
dam break runs the explicit scheme (the projection's small fit takes 3 min here) with 5 L-BFGS iterations
(g = 9.842 from the fifth, 0.3 % off; the fourth 9.825, the third 10.09, 2.8 % and outside the 2 %); the
control problem the projection, with 5 L-BFGS iterations (its miss is within dx/4 from the fourth; the
default 20 spend their time on the penalty's plateau).
"""
from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_example(name, argv, tmp_path):
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        module = importlib.import_module(name)
    finally:
        sys.path.pop(0)
    code = module.main([*argv, "--small", "--out", str(tmp_path)])
    record = json.loads((tmp_path / f"{name}.json").read_text())
    assert (tmp_path / f"{name}.png").exists()
    return code, record


def test_identify_dam_break_small(tmp_path):
    code, record = run_example("identify_dam_break",
                               ["--method", "wcsph", "--true", "9.81", "--guess", "6", "--iterations", "5"], tmp_path)
    assert code == 0, record
    assert abs(record["recovered"] - 9.81) / 9.81 <= record["tolerance"], record


def test_control_initial_velocity_small(tmp_path):
    code, record = run_example("control_initial_velocity", ["--iterations", "5"], tmp_path)
    assert code == 0, record
    assert record["ok"] and record["miss_m"] <= record["tolerance"], record


@pytest.mark.slow  # 55 s here; the identify_viscosity notebook runs the same fit in the default suite
def test_identify_viscosity_small(tmp_path):
    code, record = run_example("identify_viscosity", [], tmp_path)
    assert code == 0, record
