"""Check that the RC converged in a two-process run over vcan0, and matches the direct loop.

    python check_run.py RUN_VCAN.json RUN_DIRECT.json [--rtol 0.01] [--min-improvement 10]

Both files are ``hil run --json`` output for the same scenario, seed and number of breaths: one
through ``hil bench serve`` on socketcan:vcan0 (``--rig examples/rigs/vcan-standalone.toml``), one
with ``--rig direct`` (plant and controllers in-process, no wire). In lockstep the run is
deterministic, so the wire may only add the protocols' quantisation (0.1 ubar set-points, the
sensor frame's pressure resolution).

Checks, each printed:
  - the RC converges over vcan: its last breath's error 2-norm at the sensor is at most
    ``--max-final-fraction`` (default 0.1) of its first breath's, and the integral controller's
    last-breath error is at least ``--min-improvement`` (default 10) times the RC's;
  - every breath's error 2-norm at the sensor (both controllers; at the patient too where the run
    reports it: over the wire it cannot, the plant is in the rig process) over vcan equals the
    direct loop's within ``--rtol`` (default 1 %).
Exit status 0 ok, 1 a check failed, 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def _e2(run: dict, controller: str, key: str) -> list[float | None]:
    return [None if b[key] is None else float(b[key]) for b in run["per_breath"][controller]]


def check(
    vcan: dict, direct: dict, rtol: float, min_improvement: float, max_final_fraction: float
) -> list[str]:
    problems = []
    for field in ("scenario", "seed", "breaths"):
        if vcan.get(field) != direct.get(field):
            problems.append(
                f"{field} differs: vcan {vcan.get(field)!r}, direct {direct.get(field)!r}"
            )
    for controller in ("integral", "rc"):
        if controller not in vcan.get("per_breath", {}):
            problems.append(f"the vcan run has no {controller} result")
    if problems:
        return problems

    rc = _e2(vcan, "rc", "e2_sensor")
    integral = _e2(vcan, "integral", "e2_sensor")
    if None in rc or None in integral:
        return ["the vcan run has no error at the sensor for some breath"]
    print(f"check_run: RC e2 at the sensor per breath, vcan:  {[round(x, 3) for x in rc]} mbar")
    print(
        f"check_run: integral e2 per breath, vcan:          {[round(x, 3) for x in integral]} mbar"
    )
    if not rc[-1] <= max_final_fraction * rc[0]:
        problems.append(
            f"RC did not converge: last breath e2 {rc[-1]:.3f} > "
            f"{max_final_fraction} x first {rc[0]:.3f}"
        )
    improvement = integral[-1] / rc[-1] if rc[-1] > 0 else math.inf
    print(f"check_run: integral / RC error at the last breath: {improvement:.1f}x")
    if not improvement >= min_improvement:
        problems.append(f"RC improvement {improvement:.1f}x < {min_improvement}x over the integral")

    worst = 0.0
    for controller in ("integral", "rc"):
        for key in ("e2_sensor", "e2_patient"):
            a, b = _e2(vcan, controller, key), _e2(direct, controller, key)
            if all(x is None for x in a):
                # The plant lives in the rig process: over the wire the host sees the sensor only.
                print(f"check_run: {controller} {key}: not measured over the wire, not compared")
                continue
            if len(a) != len(b) or None in a or None in b:
                problems.append(f"{controller} {key}: breaths missing, vcan {a}, direct {b}")
                continue
            for breath, (x, y) in enumerate(zip(a, b, strict=True)):
                rel = abs(x - y) / max(abs(y), 1e-12)
                worst = max(worst, rel)
                if rel > rtol:
                    problems.append(
                        f"{controller} {key} breath {breath}: vcan {x:.5f} vs direct {y:.5f} "
                        f"({rel:.2%} > {rtol:.2%})"
                    )
    print(
        f"check_run: largest per-breath difference vcan vs direct: {worst:.3%} "
        f"(tolerance {rtol:.2%})"
    )
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("vcan", type=Path)
    parser.add_argument("direct", type=Path)
    parser.add_argument("--rtol", type=float, default=0.01)
    parser.add_argument("--min-improvement", type=float, default=10.0)
    parser.add_argument("--max-final-fraction", type=float, default=0.1)
    args = parser.parse_args(argv)
    try:
        vcan = json.loads(args.vcan.read_text())
        direct = json.loads(args.direct.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        print(f"check_run: error: {exc}", file=sys.stderr)
        return 2
    problems = check(vcan, direct, args.rtol, args.min_improvement, args.max_final_fraction)
    for problem in problems:
        print(f"check_run: FAILED: {problem}")
    if not problems:
        print("check_run: ok")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
