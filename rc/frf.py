"""Frequency response functions (FRFs) from periodic closed-loop experiments.

The complementary sensitivity ``T = y / r`` of the integral-controlled loop is identified with a
periodic multisine on top of an operating-point reference: after the transient periods, every
period is Fourier transformed, the spectra are averaged, and ``T = Y / R`` at the excited bins.
With periodic excitation ``R`` is the same in every period, so the spread of the per-period ratios
gives the noise variance of the estimate (Pintelon & Schoukens 2012).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from rc._checks import ArrayValueEquality, complex_vector, integer, positive, real_vector
from rc.errors import RCParameterError


@dataclass(frozen=True, eq=False)
class FRF(ArrayValueEquality):
    """A measured (non-parametric) frequency response.

    Parameters
    ----------
    freq_hz
        Frequencies, Hz, shape ``(K,)``, increasing, in (0, 1 / (2 ts)].
    response
        Complex response at ``freq_hz``, shape ``(K,)``.
    variance
        Variance of ``response`` per frequency, ``E|T_hat - T|^2``, shape ``(K,)`` (0 if unknown).
    ts
        Sample time of the experiment, s.
    label
        What was measured, e.g. ``"pediatric@35mbar"``.
    operating_point
        Reference level the FRF was measured around, mbar (``None`` if not applicable).
    """

    freq_hz: np.ndarray
    response: np.ndarray
    variance: np.ndarray
    ts: float = 0.002
    label: str = ""
    operating_point: float | None = None

    def __post_init__(self) -> None:
        f = real_vector("freq_hz", self.freq_hz)
        object.__setattr__(self, "ts", positive("ts", self.ts))
        if np.any(np.diff(f) <= 0) or f[0] <= 0 or f[-1] > 0.5 / self.ts * (1 + 1e-12):
            raise RCParameterError(
                "freq_hz",
                f"[{f[0]:g} .. {f[-1]:g}] Hz",
                f"increasing frequencies in (0, {0.5 / self.ts:g}] Hz",
            )
        object.__setattr__(self, "freq_hz", f)
        object.__setattr__(self, "response", complex_vector("response", self.response, f.size))
        var = real_vector("variance", self.variance)
        if var.shape != f.shape or np.any(var < 0):
            raise RCParameterError("variance", f"shape {var.shape}", f"{f.size} numbers >= 0")
        object.__setattr__(self, "variance", var)
        if self.operating_point is not None:
            object.__setattr__(self, "operating_point", float(self.operating_point))
        object.__setattr__(self, "label", str(self.label))

    @property
    def z(self) -> np.ndarray:
        """``exp(j 2 pi f ts)`` at each frequency."""
        return np.exp(2j * np.pi * self.freq_hz * self.ts)


class Multisine(NamedTuple):
    """A periodic multisine: unpack as ``signal, excited_bins = multisine(...)``.

    Attributes
    ----------
    signal
        One period, shape ``(period_samples,)``, zero mean, the requested RMS.
    excited_bins
        DFT bins excited (``f = bin / (period_samples * ts)``), shape ``(K,)``, int.
    """

    signal: np.ndarray
    excited_bins: np.ndarray


def multisine(
    period_samples: int,
    ts: float = 0.002,
    f_max_hz: float = 240.0,
    rms: float = 1.0,
    seed: int | None = 0,
    f_min_hz: float = 0.0,
    phases: str = "random",
) -> Multisine:
    """One period of a flat-amplitude multisine.

    Parameters
    ----------
    period_samples
        P, samples per period (frequency resolution ``1 / (P ts)``).
    ts
        Sample time, s.
    f_max_hz
        Highest excited frequency, Hz (every bin ``1 .. floor(f_max P ts)`` above ``f_min_hz``,
        below Nyquist, is excited). Excite close to Nyquist so the stability check sees the whole
        frequency axis.
    rms
        RMS of the signal, mbar.
    seed
        Seed of the random phases (``phases="random"``).
    f_min_hz
        Lowest excited frequency, Hz (bins strictly above it; 0: from bin 1).
    phases
        ``"random"`` (uniform, seeded) or ``"schroeder"`` (low crest factor, deterministic).
    """
    p = integer("period_samples", period_samples, minimum=4)
    ts = positive("ts", ts)
    rms = positive("rms", rms)
    f_max = positive("f_max_hz", f_max_hz)
    top = min(int(np.floor(f_max * p * ts + 1e-9)), (p - 1) // 2)  # strictly below Nyquist
    bottom = int(np.floor(float(f_min_hz) * p * ts + 1e-9)) + 1
    bins = np.arange(max(bottom, 1), top + 1)
    if bins.size == 0:
        raise RCParameterError(
            "f_max_hz", f_max_hz, f"a frequency >= 1 / (P ts) = {1 / (p * ts):g} Hz"
        )
    k = np.arange(bins.size)
    if phases == "random":
        phi = np.random.default_rng(seed).uniform(0, 2 * np.pi, bins.size)
    elif phases == "schroeder":
        phi = -np.pi * k * (k + 1) / bins.size
    else:
        raise RCParameterError("phases", phases, "'random' or 'schroeder'")
    spectrum = np.zeros(p // 2 + 1, dtype=complex)
    spectrum[bins] = np.exp(1j * phi)
    signal = np.fft.irfft(spectrum, n=p)
    signal *= rms / np.sqrt(np.mean(signal**2))
    return Multisine(signal, bins)


def estimate_frf(
    r: np.ndarray,
    y: np.ndarray,
    period_samples: int,
    n_periods_transient: int,
    excited_bins: np.ndarray,
    ts: float = 0.002,
    label: str = "",
    operating_point: float | None = None,
) -> FRF:
    """``T = Y / R`` at the excited bins, from periodic closed-loop signals.

    Parameters
    ----------
    r
        Reference (operating point plus multisine), mbar, shape ``(n,)``, sample time ``ts``.
    y
        Measured output, mbar, shape ``(n,)``.
    period_samples
        P, samples per excitation period; the signals start at a period boundary.
    n_periods_transient
        Leading periods discarded (transient). At least 2 periods must remain; a trailing partial
        period is ignored.
    excited_bins
        DFT bins excited by the multisine (from :func:`multisine`).

    Returns
    -------
    FRF
        ``response = mean_p(Y_p) / mean_p(R_p)``, ``variance = var_p(Y_p / R_p) / n_p`` (sample
        variance over the ``n_p`` kept periods, divided by ``n_p``: the variance of the mean).
    """
    r = np.asarray(r, dtype=float)
    y = np.asarray(y, dtype=float)
    if r.ndim != 1 or r.shape != y.shape:
        raise RCParameterError("y", f"shape {y.shape}", f"a 1-D signal of the shape of r {r.shape}")
    p = integer("period_samples", period_samples, minimum=4)
    n_tr = integer("n_periods_transient", n_periods_transient, minimum=0)
    n_p = r.size // p - n_tr
    if n_p < 2:
        raise RCParameterError(
            "n_periods_transient",
            n_tr,
            f"at most {r.size // p - 2} (the signals hold {r.size // p} periods of {p} samples, "
            "and 2 must remain)",
        )
    bins = np.asarray(excited_bins, dtype=int)
    if bins.ndim != 1 or bins.size == 0 or bins.min() < 1 or bins.max() > p // 2:
        raise RCParameterError("excited_bins", "bins", f"1-D DFT bins in [1, {p // 2}]")
    seg = slice(n_tr * p, (n_tr + n_p) * p)
    rk = np.fft.rfft(r[seg].reshape(n_p, p), axis=1)[:, bins]
    yk = np.fft.rfft(y[seg].reshape(n_p, p), axis=1)[:, bins]
    if np.any(np.abs(rk.mean(axis=0)) == 0):
        raise RCParameterError("excited_bins", "bins", "bins where r has energy")
    response = yk.mean(axis=0) / rk.mean(axis=0)
    per_period = yk / rk
    variance = np.sum(np.abs(per_period - per_period.mean(axis=0)) ** 2, axis=0) / (n_p - 1) / n_p
    return FRF(bins / (p * ts), response, variance, ts, label, operating_point)


def mean_frf(frfs, label: str = "mean") -> FRF:
    """Average of FRFs measured on the same frequency grid.

    ``response = mean_i T_i``; ``variance = sum_i var_i / n^2`` (independent experiments).
    """
    frfs = list(frfs)
    if not frfs:
        raise RCParameterError("frfs", [], "at least one FRF")
    first = frfs[0]
    for f in frfs[1:]:
        if (
            f.freq_hz.shape != first.freq_hz.shape
            or not np.allclose(f.freq_hz, first.freq_hz)
            or f.ts != first.ts
        ):
            raise RCParameterError(
                "frfs", f.label, f"FRFs on the same frequency grid and ts as {first.label!r}"
            )
    n = len(frfs)
    response = sum(f.response for f in frfs) / n
    variance = sum(f.variance for f in frfs) / n**2
    return FRF(first.freq_hz.copy(), response, variance, first.ts, label, None)
