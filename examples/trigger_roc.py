"""Delay against false triggers of the two flow-trigger detectors, on a constructed expiration.

The harness of ``tests/test_trigger_detector.py`` (a passive pediatric lung, R = 50 mbar s/L,
R C = 0.5 s, the flow estimate's white noise of 1.1 L/min per sample, a 5 mbar raised-cosine
effort 1.2 s after the cycle; no estimate lag): the median delay over 20 seeds, and the false
triggers in 6 minutes of noise alone (each false trigger restarts the expiration).

Run from the repository: ``python examples/trigger_roc.py``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_trigger_detector import TS, _breath, _cycler


def measure(detector: str, **settings) -> tuple[float, int, float]:
    delays = []
    for seed in range(20):
        cycler, rng = _cycler(detector, seed, **settings)
        at, onset = _breath(cycler, rng, 1.2, 5.0, 2.5)
        delays.append((at - onset) * TS if at is not None and at > onset else np.nan)
    false, minutes = 0, 0.0
    for seed in range(100, 106):
        cycler, rng = _cycler(detector, seed, **settings)
        left = 60.0
        while left > 1.0:
            at, _ = _breath(cycler, rng, None, 0.0, left)
            if at is None:
                break
            false += 1
            left -= at * TS
        minutes += 1.0
    return float(np.nanmedian(delays)), false, minutes


def main() -> None:
    rows = [(f"ramp k = {k:g}", measure("ramp", trigger_sigmas=k)) for k in (3.0, 4.0, 5.0, 6.0)]
    rows += [
        (f"level {lpm:g} L/min", measure("level", flow_trigger_lpm=lpm)) for lpm in (1.0, 1.5, 2.0)
    ]
    for name, (delay, false, minutes) in rows:
        print(f"{name}: median delay {1000 * delay:.0f} ms, {false} false in {minutes:g} min")


if __name__ == "__main__":
    main()
