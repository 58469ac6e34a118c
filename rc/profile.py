"""The N-periodic target pressure profile of pressure-controlled mandatory ventilation.

One breath is: a linear rise from PEEP to IPAP starting at the first sample, IPAP held until the
end of the inspiratory time Ti, a linear fall back to PEEP, PEEP until the breath period Ti + Te
ends. Sample time Ts = 2 ms by default; pressures in mbar, times in s.

The default rise time is **50 ms** (25 samples): sharp enough to be a demanding target, and the
rise time at which the project's tracking targets are stated. The fall time defaults to the rise
time. A rise or fall time of 0 is an ideal step. The improvement of repetitive control over the
integral controller depends strongly on this rise time: always state it with a result.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rc._checks import finite_number, non_negative, positive
from rc.errors import RCParameterError

DEFAULT_RISE_TIME_S = 0.05


@dataclass(frozen=True)
class BreathProfile:
    """Target airway pressure of one breath, repeated every period.

    Parameters
    ----------
    peep
        Positive end-expiratory pressure, mbar, >= 0.
    ipap
        Inspiratory positive airway pressure, mbar, >= ``peep``.
    inspiratory_time_s
        Ti, s, > 0: from the start of the rise to the start of the fall.
    expiratory_time_s
        Te, s, > 0: from the start of the fall to the end of the breath.
    rise_time_s
        Duration of the linear ramp PEEP -> IPAP, s, in [0, Ti) (at least one sample at IPAP).
        Default 0.05 s (50 ms).
    fall_time_s
        Duration of the linear ramp IPAP -> PEEP, s, in [0, Te]. ``None`` (default): equal to
        ``rise_time_s``.
    ts
        Sample time, s (default 0.002).

    Notes
    -----
    Times are converted to whole samples with ``round(t / ts)``: the period is
    ``N = round((Ti + Te) / ts)`` samples, inspiration lasts ``n_i = round(Ti / ts)`` samples, the
    ramps ``n_r = round(rise / ts)`` and ``n_f = round(fall / ts)`` samples. Sample ``n`` of a
    breath is

    - ``peep + (ipap - peep) * min(n / n_r, 1)`` for ``0 <= n < n_i`` (``ipap`` if ``n_r = 0``),
    - ``ipap - (ipap - peep) * min((n - n_i) / n_f, 1)`` for ``n_i <= n < N`` (``peep`` if
      ``n_f = 0``),

    so sample 0 is PEEP, the target reaches IPAP at sample ``n_r`` and PEEP again at sample
    ``n_i + n_f``.
    """

    peep: float
    ipap: float
    inspiratory_time_s: float
    expiratory_time_s: float
    rise_time_s: float = DEFAULT_RISE_TIME_S
    fall_time_s: float | None = None
    ts: float = 0.002

    def __post_init__(self) -> None:
        peep = non_negative("peep", self.peep)
        ipap = finite_number("ipap", self.ipap)
        if ipap < peep:
            raise RCParameterError(
                "ipap", self.ipap, f"a pressure >= peep ({peep} mbar)", "IPAP below PEEP"
            )
        ti = positive("inspiratory_time_s", self.inspiratory_time_s)
        te = positive("expiratory_time_s", self.expiratory_time_s)
        ts = positive("ts", self.ts)
        rise = non_negative("rise_time_s", self.rise_time_s)
        fall = rise if self.fall_time_s is None else non_negative("fall_time_s", self.fall_time_s)
        object.__setattr__(self, "fall_time_s", fall)
        n_i, n = round(ti / ts), round((ti + te) / ts)
        if n_i < 1 or n - n_i < 1:
            raise RCParameterError(
                "inspiratory_time_s" if n_i < 1 else "expiratory_time_s",
                ti if n_i < 1 else te,
                f"at least one sample of ts = {ts} s",
            )
        if round(rise / ts) >= n_i:
            raise RCParameterError(
                "rise_time_s",
                rise,
                f"a time in [0, inspiratory_time_s = {ti}) s",
                "the rise must end before the inspiration does (one sample at IPAP at least)",
            )
        if round(fall / ts) > n - n_i:
            raise RCParameterError(
                "fall_time_s",
                fall,
                f"a time in [0, expiratory_time_s = {te}] s",
                "the fall does not fit in the expiration",
            )

    @classmethod
    def from_rate(
        cls,
        rate_per_min: float,
        inspiratory_time_s: float,
        peep: float,
        ipap: float,
        rise_time_s: float = DEFAULT_RISE_TIME_S,
        fall_time_s: float | None = None,
        ts: float = 0.002,
    ) -> BreathProfile:
        """Profile from a respiratory rate (breaths/min) and an inspiratory time (s).

        The expiratory time is ``60 / rate - Ti``; an inspiratory time not shorter than the period
        is an :class:`~rc.errors.RCParameterError` naming ``inspiratory_time_s``.
        """
        rate = positive("rate_per_min", rate_per_min)
        ti = positive("inspiratory_time_s", inspiratory_time_s)
        period = 60.0 / rate
        if ti >= period:
            raise RCParameterError(
                "inspiratory_time_s", ti, f"a time < the breath period 60 / rate = {period:g} s"
            )
        return cls(peep, ipap, ti, period - ti, rise_time_s, fall_time_s, ts)

    @property
    def period_samples(self) -> int:
        """N, samples per breath: ``round((Ti + Te) / ts)``."""
        return round((self.inspiratory_time_s + self.expiratory_time_s) / self.ts)

    @property
    def period_s(self) -> float:
        """Breath period actually produced, s (``N * ts``)."""
        return self.period_samples * self.ts

    @property
    def inspiratory_samples(self) -> int:
        return round(self.inspiratory_time_s / self.ts)

    @property
    def rise_samples(self) -> int:
        return round(self.rise_time_s / self.ts)

    @property
    def fall_samples(self) -> int:
        return round(self.fall_time_s / self.ts)  # type: ignore[operator]

    def samples(self) -> np.ndarray:
        """One breath of target pressure, mbar, shape ``(N,)``, sample time ``ts``."""
        n, n_i, n_r, n_f = (
            self.period_samples,
            self.inspiratory_samples,
            self.rise_samples,
            self.fall_samples,
        )
        k = np.arange(n, dtype=float)
        span = self.ipap - self.peep
        rise = np.ones(n) if n_r == 0 else np.minimum(k / n_r, 1.0)
        fall = np.ones(n) if n_f == 0 else np.minimum((k - n_i) / n_f, 1.0)
        out = np.where(k < n_i, self.peep + span * rise, self.ipap - span * fall)
        # Exact plateau values (no rounding residue from peep + span * 1.0).
        out[(k < n_i) & (rise >= 1.0)] = self.ipap
        out[(k >= n_i) & (fall >= 1.0)] = self.peep
        return out

    def target(self, n_samples: int, start_sample: int = 0) -> np.ndarray:
        """The periodic target over ``n_samples`` samples, mbar, shape ``(n_samples,)``.

        Sample ``i`` of the result is sample ``(start_sample + i) mod N`` of the breath.
        """
        if (
            isinstance(n_samples, bool)
            or not isinstance(n_samples, (int, np.integer))
            or n_samples < 0
        ):
            raise RCParameterError("n_samples", n_samples, "an integer >= 0")
        one = self.samples()
        idx = (np.arange(n_samples) + int(start_sample)) % one.size
        return one[idx]
