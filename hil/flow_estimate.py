"""The bench's flow estimate: patient flow from the blower's outlet pressure and the pilot line.

The bench has no flow sensor. It has the pilot-line pressure y (the airway pressure at the
Y-piece, ``sensor.delay_samples`` late and through the line's lag) and the blower status's
outlet pressure p_out (at the blower, before the hose). The hose obeys
``p_out(t - d_h) - p_aw(t) = R_h Q + R_h2 Q|Q|`` (:class:`virtual_bench.scenarios.Hose`), so the
drop across it gives the hose flow, and the known leak at the Y-piece the patient flow.

What :class:`FlowEstimator` computes, per sample k (Ts the scenario's, 2 ms)
--------------------------------------------------------------------------
1. The outlet pressure is aligned with the measurement: delayed by the hose's propagation
   delay plus the pilot line's transport delay (``d_h + d_s`` samples) and passed through the
   same first-order lag as the line (``tau_s``), so ``z[k]`` is what the sensor would show of
   ``p_out`` had it sat at the blower. The line's lag is *matched*, not inverted: inverting it
   would multiply the sensor noise by about 2.3 (at tau_s = 3 ms, Ts = 2 ms).
2. Hose flow ``q_hose = f^-1(z[k] - y[k])``, f the hose law (the closed-form inverse the plant
   uses); the leak flow at the measured pressure, ``leak(y[k])``, the scenario's leak law.
3. Patient flow ``q = q_hose - leak`` (``subtract_leak=True``, the default), or the hose flow.

It is therefore the patient (or hose) flow of sample ``k - d_s``, seen through the line's lag:
it cannot be earlier than the pressure it is computed from. Sensor noise and the 0.01 mbar
quantisation of y and of the status's p_out pass straight into it, divided by the hose's
incremental resistance (about 1 to 2.5 mbar s/L): a few hundredths of a L/s.

How good it is (``python -m hil.flow_estimate``: the integral controller on the direct rig, 20
breaths after the start-up at PEEP, seed 0, p_out quantised to the status frame's 0.01 mbar;
the patient-flow estimate against the true patient flow ``q_patient``, the hose-flow estimate
against the true hose flow ``q_patient + q_leak``; lag = the delay of the truth at which the
cross-correlation peaks, in samples of 2 ms; rms in L/s):

===================  ========  ===  ========  ========  ======  ====  ========  ======
scenario             peak |q|  lag  rms lag0  rms @lag  corr    hose  rms @lag  corr
===================  ========  ===  ========  ========  ======  ====  ========  ======
adult-effort-5       1.309     6    0.0290    0.0154    0.9994  6     0.0150    0.9995
adult-effort-10      1.693     6    0.0361    0.0149    0.9996  6     0.0145    0.9997
pediatric-effort-5   0.436     6    0.0192    0.0165    0.9965  6     0.0161    0.9989
pediatric-effort-10  0.501     6    0.0195    0.0164    0.9966  6     0.0160    0.9989
baby-effort-5        0.168     6    0.0162    0.0152    0.9728  6     0.0150    0.9920
baby-effort-10       0.214     6    0.0170    0.0153    0.9797  6     0.0150    0.9926
===================  ========  ===  ========  ========  ======  ====  ========  ======

So the estimate lags the truth by 6 samples (12 ms: the line's 5 samples of transport and its
3 ms lag) and, at that lag, is off by 0.015 L/s rms on every patient: the sensor noise
(0.02 mbar) over the hose resistance. Without noise and quantisation (``sensor.noise_sigma_mbar
= 0``, ``sensor.quantisation_mbar = 0``) the error at lag 6 is 0.0005 L/s rms (adult-effort-10)
and 0.0001 L/s (baby-effort-5): the model part is exact to the lag's discretisation. Ignoring
the hose delay (pairing p_out with the wrong sample) gives 0.09 (adult) to 0.21 L/s (baby) rms,
ignoring the line's lag 0.025 to 0.046 L/s, a linear hose (R_h2 = 0) 0.09 to 0.32 L/s.
Seeds 0 to 4 give the same figures within 0.0002 L/s rms and 0.003 in correlation.

For a trigger the raw estimate is noisy: a 0.05 L/s threshold is 3.3 noise standard
deviations, crossed by noise alone within a few hundred samples. ``average_samples = M``
trades noise for lag (same runs, patient flow, rms at the best lag): M = 4, lag 8 samples,
0.0078 to 0.0084 L/s; M = 8, lag 10 (20 ms), 0.0056 to 0.0059 L/s; M = 16, lag 14, 0.0041 to
0.0051 L/s (correlation 0.996 to 0.9999 at M = 8).

Limits: the estimate trusts the hose and leak parameters; a hose of other resistance scales the
flow (a 10 % error in R_h is a 10 % error in q_hose), an unknown leak shows as a flow offset
(the ``subtract_leak=False`` estimate is the hose flow, which has no such bias). The blower
status's outlet pressure is assumed to be of the same sample as y (as the virtual rig sends it).
"""

from __future__ import annotations

import math

import numpy as np

from drivers.errors import ConfigError
from virtual_bench.scenarios import Hose, Leak, Scenario, SensorModel

# Resolution of the outlet pressure in the blower's status frame (drivers/blower.dbc), mbar.
STATUS_RESOLUTION_MBAR = 0.01


class FlowEstimator:
    """Patient flow (L/s) from the blower outlet pressure and the pilot-line pressure.

    Parameters
    ----------
    hose
        The hose model (resistances, propagation delay in samples).
    sensor
        The pilot line (transport delay in samples, lag time constant).
    ts
        Sample time, s (the scenario's, 2 ms).
    leak
        The leak at the Y-piece whose flow is subtracted, or None to estimate the hose flow.
    average_samples
        Length M of a moving average over the estimate, 1 to 50 samples (1: none). It divides
        the white sensor noise by sqrt(M) and delays the estimate by (M - 1)/2 samples more.

    Attributes
    ----------
    q_hose
        Hose flow estimate of the last step (not averaged), L/s.
    q
        The last value :meth:`step` returned, L/s.
    delay_samples
        Samples by which the estimate lags the true flow (the pilot line's transport delay);
        the line's lag adds about ``tau_s / Ts`` more.
    """

    __slots__ = (
        "_avg",
        "_avg_i",
        "_b",
        "_buf",
        "_i",
        "_kl",
        "_leak",
        "_orifice",
        "_p_lam",
        "_rh1",
        "_rh2",
        "_z",
        "delay_samples",
        "q",
        "q_hose",
        "ts",
    )

    def __init__(
        self,
        hose: Hose,
        sensor: SensorModel,
        ts: float,
        leak: Leak | None = None,
        *,
        average_samples: int = 1,
    ):
        if (
            isinstance(average_samples, bool)
            or not isinstance(average_samples, int)
            or not 1 <= average_samples <= 50
        ):
            raise ConfigError(
                f"{average_samples!r}", where="average_samples", accepted="an integer 1 to 50"
            )
        self._avg = [0.0] * average_samples if average_samples > 1 else None
        self.ts = float(ts)
        self._rh1 = float(hose.resistance)
        self._rh2 = float(hose.resistance_quadratic)
        tau = sensor.time_constant_s
        self._b = 1.0 - math.exp(-self.ts / tau) if tau > 0.0 else 1.0
        self.delay_samples = int(sensor.delay_samples)
        # p_out of d_h + d_s samples ago: a ring of that length + 1, written then read ahead
        self._buf = [0.0] * (hose.delay_samples + sensor.delay_samples + 1)
        self._leak = leak is not None and leak.k > 0.0
        self._kl = float(leak.k) if leak is not None else 0.0
        self._orifice = leak is not None and leak.kind == "orifice"
        self._p_lam = float(leak.p_laminar_mbar) if leak is not None else 1.0
        self.reset()

    @classmethod
    def from_scenario(
        cls, scenario: Scenario, *, subtract_leak: bool = True, average_samples: int = 1
    ) -> FlowEstimator:
        """The estimator of ``scenario``'s hose, pilot line and (``subtract_leak``) leak."""
        return cls(
            scenario.hose,
            scenario.sensor,
            scenario.ts,
            scenario.leak if subtract_leak else None,
            average_samples=average_samples,
        )

    def reset(self, p_out_mbar: float = 0.0) -> None:
        """Start as if the outlet pressure had been ``p_out_mbar`` for ever (default: ambient),
        with no flow so far."""
        self._buf[:] = [float(p_out_mbar)] * len(self._buf)
        self._i = 0
        self._z = float(p_out_mbar)
        self.q_hose = self.q = 0.0
        self._avg_i = 0
        if self._avg is not None:
            self._avg[:] = [0.0] * len(self._avg)

    def step(self, p_out_mbar: float, p_measured_mbar: float) -> float:
        """One sample: the blower's outlet pressure and the measured airway pressure, mbar, of
        the same sample; returns the flow estimate, L/s (patient flow, or the hose flow when
        built without a leak), of the sample ``delay_samples`` earlier."""
        buf = self._buf
        i = self._i
        buf[i] = p_out_mbar
        i += 1
        if i == len(buf):
            i = 0
        self._i = i
        p_aligned = buf[i]  # written d_h + d_s steps ago
        z = self._z
        z += self._b * (p_aligned - z)  # the pilot line's lag, matched
        self._z = z
        dp = z - p_measured_mbar
        rh1 = self._rh1
        q_hose = 2.0 * dp / (rh1 + math.sqrt(rh1 * rh1 + 4.0 * self._rh2 * abs(dp)))
        self.q_hose = q_hose
        if self._leak:
            p = p_measured_mbar
            if self._orifice:
                q_hose -= self._kl * p / math.sqrt(abs(p) + self._p_lam)
            else:
                q_hose -= self._kl * p
        avg = self._avg
        if avg is not None:
            j = self._avg_i
            avg[j] = q_hose
            self._avg_i = j + 1 if j + 1 < len(avg) else 0
            q_hose = sum(avg) / len(avg)
        self.q = q_hose
        return q_hose


def compare(estimate: np.ndarray, truth: np.ndarray, max_lag: int = 40) -> dict[str, float]:
    """How well ``estimate`` tracks ``truth`` (same samples, L/s).

    Returns
    -------
    dict
        ``lag``: the delay (samples, 0 to ``max_lag - 1``) of ``truth`` at which the two
        correlate best; ``corr``: that correlation; ``rms_at_lag``: the rms of
        ``estimate[k] - truth[k - lag]``; ``rms_lag0``: the rms of ``estimate - truth``;
        ``truth_rms``, ``truth_peak``: the truth's rms and largest magnitude, L/s.
    """
    estimate = np.asarray(estimate, dtype=float)
    truth = np.asarray(truth, dtype=float)
    n = estimate.size
    best = (0, -math.inf)
    for lag in range(min(max_lag, n - 1)):
        c = float(np.corrcoef(estimate[lag:], truth[: n - lag])[0, 1])
        if c > best[1]:
            best = (lag, c)
    lag = best[0]
    return {
        "lag": lag,
        "corr": best[1],
        "rms_at_lag": float(np.sqrt(np.mean((estimate[lag:] - truth[: n - lag]) ** 2))),
        "rms_lag0": float(np.sqrt(np.mean((estimate - truth) ** 2))),
        "truth_rms": float(np.sqrt(np.mean(truth**2))),
        "truth_peak": float(np.max(np.abs(truth))),
    }


def measure(
    names: tuple[str, ...] | None = None, breaths: int = 20, seed: int = 0
) -> dict[str, dict[str, dict[str, float]]]:
    """The estimate against the truth on named scenarios (default: the six spontaneously
    breathing paper patients), under the integral controller on the direct rig.

    Each run's samples after the start-up are used; ``p_out`` is quantised to the blower
    status's 0.01 mbar. Returns ``{name: {"patient": compare(...), "hose": compare(...)}}``.
    """
    from hil.records import CHANNEL_INDEX
    from hil.session import RunSpec, run_controller
    from virtual_bench.scenarios import effort_scenario_names, get_scenario

    out = {}
    for name in names or effort_scenario_names():
        scenario = get_scenario(name)
        spec = RunSpec(scenario, breaths, seed=seed)
        data = run_controller(spec, "integral", None, on_fault="hold").data
        start = spec.startup_samples
        y = data[CHANNEL_INDEX["measured"]].tolist()
        p_out = (
            np.round(data[CHANNEL_INDEX["p_out"]] / STATUS_RESOLUTION_MBAR) * STATUS_RESOLUTION_MBAR
        ).tolist()
        q_patient = data[CHANNEL_INDEX["q_patient"]]
        q_hose = q_patient + data[CHANNEL_INDEX["q_leak"]]
        row = {}
        for label, truth, subtract in (("patient", q_patient, True), ("hose", q_hose, False)):
            est = FlowEstimator.from_scenario(scenario, subtract_leak=subtract)
            q = np.array([est.step(a, b) for a, b in zip(p_out, y, strict=True)])
            row[label] = compare(q[start:], truth[start:])
        out[name] = row
    return out


def main() -> None:
    """Print :func:`measure`'s table (``python -m hil.flow_estimate``)."""
    print(
        f"{'scenario':20s} {'peak':>6s} {'lag':>4s} {'rms lag0':>9s} {'rms@lag':>8s} "
        f"{'corr':>7s} | hose: {'lag':>3s} {'rms@lag':>8s} {'corr':>7s}"
    )
    for name, row in measure().items():
        p, h = row["patient"], row["hose"]
        print(
            f"{name:20s} {p['truth_peak']:6.3f} {p['lag']:4d} {p['rms_lag0']:9.4f} "
            f"{p['rms_at_lag']:8.4f} {p['corr']:7.4f} | hose: {h['lag']:3d} "
            f"{h['rms_at_lag']:8.4f} {h['corr']:7.4f}"
        )


if __name__ == "__main__":
    main()
