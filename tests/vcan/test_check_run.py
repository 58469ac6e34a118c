"""The two-process run check (``.ci/vcan/check_run.py``) on hand-built ``hil run --json`` output.

Needs no vcan, so it runs on the host too: it must pass a converged run that matches the direct
loop, and fail one that did not converge, one that differs from the direct loop, and one for
another seed.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _load_checker():
    spec = importlib.util.spec_from_file_location(
        "check_run", REPO / ".ci" / "vcan" / "check_run.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(spec.name, module)
    spec.loader.exec_module(module)
    return module


checker = _load_checker()

# Per-breath error 2-norms at the sensor, mbar (the shape of a real 4-breath pediatric run).
RC = [321.2, 42.27, 5.725, 5.479]
INTEGRAL = [321.2, 295.97, 295.95, 295.95]


def _run(rc, integral, *, seed=0, patient=True):
    def breaths(values):
        return [
            {
                "breath": float(i),
                "e2_sensor": v,
                "e2_patient": 0.9 * v if patient else None,
            }
            for i, v in enumerate(values)
        ]

    return {
        "scenario": "pediatric",
        "seed": seed,
        "breaths": len(rc),
        "per_breath": {"rc": breaths(rc), "integral": breaths(integral)},
    }


def _check(vcan, direct):
    return checker.check(vcan, direct, rtol=0.01, min_improvement=10, max_final_fraction=0.1)


def test_converged_run_matching_the_direct_loop_passes() -> None:
    vcan = _run([x * 1.0005 for x in RC], INTEGRAL, patient=False)
    assert _check(vcan, _run(RC, INTEGRAL)) == []


def test_a_run_that_did_not_converge_fails() -> None:
    stuck = [321.2, 300.0, 290.0, 280.0]
    problems = _check(_run(stuck, INTEGRAL), _run(stuck, INTEGRAL))
    assert len(problems) == 2
    assert problems[0].startswith("RC did not converge")
    assert problems[1].startswith("RC improvement 1.1x < 10")


def test_a_breath_off_the_direct_loop_fails() -> None:
    off = [*RC[:2], RC[2] * 1.05, RC[3]]
    problems = _check(_run(off, INTEGRAL), _run(RC, INTEGRAL))
    # Sensor and patient errors both differ by 5 % at breath 2.
    assert [p.split(":")[0] for p in problems] == [
        "rc e2_sensor breath 2",
        "rc e2_patient breath 2",
    ]


def test_different_seed_or_breath_count_is_refused() -> None:
    assert _check(_run(RC, INTEGRAL, seed=1), _run(RC, INTEGRAL)) == [
        "seed differs: vcan 1, direct 0"
    ]
    problems = _check(_run(RC[:3], INTEGRAL[:3]), _run(RC, INTEGRAL))
    assert problems == ["breaths differs: vcan 3, direct 4"]


def test_cli(tmp_path) -> None:
    vcan, direct = tmp_path / "vcan.json", tmp_path / "direct.json"
    vcan.write_text(json.dumps(_run(RC, INTEGRAL, patient=False)))
    direct.write_text(json.dumps(_run(RC, INTEGRAL)))
    assert checker.main([str(vcan), str(direct)]) == 0
    assert checker.main([str(vcan), str(direct), "--min-improvement", "100"]) == 1
    assert checker.main([str(vcan), str(tmp_path / "missing.json")]) == 2


@pytest.mark.parametrize("bad", ["", "{"])
def test_unreadable_json_is_bad_input(tmp_path, bad) -> None:
    path = tmp_path / "bad.json"
    path.write_text(bad)
    assert checker.main([str(path), str(path)]) == 2
