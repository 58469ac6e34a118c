"""Per-breath tracking metrics, computed from the samples of one breath.

The paper's figure of merit is the error 2-norm per breath, ``||e||_2 = sqrt(sum_k e[k]^2)`` over
the N samples of the breath (not normalised to the breath length, so short breaths score lower).
It is reported at the sensor (e = target - measured pilot-line pressure) and, where the ground
truth exists, at the patient (e = target - true airway pressure): the sensor line is delayed, so
an RC that perfects the measured pressure leaves the true one a few samples early.
"""

from __future__ import annotations

import math

import numpy as np

# Band around the plateau inside which the pressure counts as settled: 5 % of IPAP - PEEP.
SETTLING_BAND_FRACTION = 0.05

METRIC_UNITS = {
    "breath": "",  # the breath's number, counted from 1
    "e2_sensor": "mbar",
    "e2_patient": "mbar",
    "rms_sensor": "mbar",
    "rms_patient": "mbar",
    "overshoot": "mbar",
    "undershoot": "mbar",
    "rise_time": "s",
    "settling_time": "s",
    "tidal_volume": "mL",
    "peak_p_aw": "mbar",
}


def _rise_time(measured: np.ndarray, peep: float, ipap: float, ts: float) -> float:
    """10 %-90 % rise time of ``measured`` from PEEP to IPAP, s (NaN if never reached)."""
    span = ipap - peep
    if span <= 0:
        return math.nan
    above10 = np.flatnonzero(measured >= peep + 0.1 * span)
    above90 = np.flatnonzero(measured >= peep + 0.9 * span)
    if above10.size == 0 or above90.size == 0:
        return math.nan
    return float(above90[0] - above10[0]) * ts


def _settling_time(measured: np.ndarray, ipap: float, band: float, ts: float) -> float:
    """Time from breath start after which ``measured`` stays within ``band`` of IPAP, s."""
    outside = np.flatnonzero(np.abs(measured - ipap) > band)
    if outside.size == 0:
        return 0.0
    if outside[-1] == measured.size - 1:
        return math.nan  # still outside at the end of inspiration: never settled
    return float(outside[-1] + 1) * ts


def breath_metrics(
    index: int,
    target: np.ndarray,
    measured: np.ndarray,
    p_aw: np.ndarray,
    volume: np.ndarray,
    *,
    peep: float,
    ipap: float,
    inspiratory_samples: int,
    ts: float,
) -> dict[str, float]:
    """Metrics of one breath.

    Parameters
    ----------
    index
        Breath index in the run (0-based); the result's ``"breath"`` is ``index + 1``.
    target, measured, p_aw, volume
        Samples of the breath, shape ``(N,)``: target and measured airway pressure (mbar), true
        airway pressure at the patient (mbar; NaN where unknown) and lung volume (L; NaN where
        unknown), sampled every ``ts`` seconds.
    peep, ipap
        Profile levels, mbar.
    inspiratory_samples
        Samples of the inspiratory phase (Ti / Ts).
    ts
        Sample time, s.

    Returns
    -------
    dict
        Keys and units in :data:`METRIC_UNITS`; ``"breath"`` is the breath's number counted
        from 1 (an int, as the run table shows it), every other value a float. Overshoot is
        the peak measured pressure above IPAP during inspiration; undershoot the lowest below
        PEEP during expiration (both >= 0). Rise and settling times are those of the measured
        pressure in inspiration.
    """
    e_sensor = target - measured
    e_patient = target - p_aw
    n = target.size
    insp = measured[:inspiratory_samples]
    expi = measured[inspiratory_samples:]
    e2_patient = float(np.sqrt(np.sum(e_patient**2)))
    return {
        "breath": int(index) + 1,
        "e2_sensor": float(np.sqrt(np.sum(e_sensor**2))),
        "e2_patient": e2_patient,
        "rms_sensor": float(np.sqrt(np.mean(e_sensor**2))),
        "rms_patient": e2_patient / math.sqrt(n),
        "overshoot": max(0.0, float(insp.max() - ipap)) if insp.size else math.nan,
        "undershoot": max(0.0, float(peep - expi.min())) if expi.size else math.nan,
        "rise_time": _rise_time(insp, peep, ipap, ts),
        "settling_time": _settling_time(
            insp, ipap, SETTLING_BAND_FRACTION * max(ipap - peep, 1e-9), ts
        ),
        "tidal_volume": float(1000.0 * (np.max(volume) - np.min(volume))),
        "peak_p_aw": float(np.max(p_aw)),
    }


def convergence_breath(
    e2: np.ndarray, tolerance: float = 0.10, final_breaths: int = 3
) -> int | None:
    """First breath (counted from 1) from which the error 2-norm stays within ``tolerance`` of
    its final value (the mean of the finite ones of the last ``final_breaths`` breaths):
    ``e2[b] <= (1 + tol) * final`` for this breath and every later one (NaN never is).

    Returns
    -------
    int or None
        A breath of the run, 1 to ``len(e2)``; None when the last breath itself is outside the
        band (the error still grows: it has not settled), or there is no finite final value.
    """
    e2 = np.asarray(e2, dtype=float)
    if e2.size == 0:
        return None
    tail = e2[-final_breaths:]
    tail = tail[np.isfinite(tail)]
    if tail.size == 0:
        return None
    final = float(np.mean(tail))
    outside = np.flatnonzero(~(e2 <= (1.0 + tolerance) * final))  # NaN counts as outside
    if not outside.size:
        return 1
    if outside[-1] == e2.size - 1:
        return None
    return int(outside[-1]) + 2
