"""Zero Phase Error Tracking Control inversion (Tomizuka 1987) of a parametric model.

For ``T = z^-(d+p) Bq(z^-1) / Aq(z^-1)`` with ``Bq = Bs Bu`` split into cancellable zeros ``Bs``
(with the gain ``b[0]``) and uncancellable zeros ``Bu`` (monic in ``z^-1``; unstable or close to
the unit circle), the ZPETC inverse is::

    L(z) = z^(d + p + mu) * Aq(z^-1) Bu_rev(z^-1) / (Bs(z^-1) Bu(1)^2) = z^P L_c(z)

with ``mu = deg Bu``, ``Bu_rev`` the reversed coefficients of ``Bu`` (so ``z^mu Bu_rev(z^-1) =
Bu(z)``) and ``P = d + p + mu`` the preview. Then ``T L = |Bu(e^jw)|^2 / Bu(1)^2``: real and
non-negative (zero phase) at every frequency, and 1 at DC. ``L_c`` is causal and stable (its poles
are the cancelled zeros).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rc._checks import ArrayValueEquality, integer, positive, real_vector
from rc.errors import RCParameterError
from rc.fit import ParametricModel


@dataclass(frozen=True, eq=False)
class LearningFilter(ArrayValueEquality):
    """The learning filter ``L = z^preview L_c``.

    Parameters
    ----------
    b, a
        ``L_c`` numerator and denominator in ascending powers of ``z^-1`` (``lfilter`` form),
        ``a[0] = 1``, all poles inside the unit circle.
    preview
        ``P = p + d (+ mu)``, samples of forward shift.
    ts
        Sample time, s.
    """

    b: np.ndarray
    a: np.ndarray
    preview: int
    ts: float = 0.002

    def __post_init__(self) -> None:
        object.__setattr__(self, "b", real_vector("learning_b", self.b))
        a = real_vector("learning_a", self.a)
        if a[0] == 0.0:
            raise RCParameterError("learning_a", a.tolist(), "a[0] != 0")
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "preview", integer("preview", self.preview, minimum=0))
        object.__setattr__(self, "ts", positive("ts", self.ts))

    def causal_response(self, freq_hz: np.ndarray) -> np.ndarray:
        """``L_c(e^{jw})``, complex, shape like ``freq_hz``."""
        zi = np.exp(-2j * np.pi * np.asarray(freq_hz, dtype=float) * self.ts)
        return np.polyval(self.b[::-1], zi) / np.polyval(self.a[::-1], zi)

    def response(self, freq_hz: np.ndarray) -> np.ndarray:
        """``L(e^{jw}) = e^{jw P} L_c(e^{jw})``, complex, shape like ``freq_hz``."""
        w = 2 * np.pi * np.asarray(freq_hz, dtype=float) * self.ts
        return np.exp(1j * w * self.preview) * self.causal_response(freq_hz)


def zero_damping(zeros: np.ndarray, ts: float = 0.002) -> np.ndarray:
    """Damping ratio of the continuous-time root ``s = ln(z) / ts`` of each zero (1 on the
    positive real axis, 0 on the unit circle, small near -1)."""
    zeros = np.asarray(zeros, dtype=complex)
    s = np.log(zeros.astype(complex)) / ts
    return np.where(np.abs(s) > 0, -s.real / np.maximum(np.abs(s), 1e-300), 1.0)


def split_zeros(
    zeros: np.ndarray, min_damping: float = 0.3, max_radius: float = 0.995, fast_radius: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """``(cancellable, uncancellable)`` zeros for ZPETC.

    A zero is cancelled (it becomes a pole of ``L_c``) if it is stable with margin
    (``|z| < max_radius``) and either fast (``|z| < fast_radius``: the pole's response dies out
    within a few samples) or well damped (damping ratio of ``ln(z) / ts`` >= ``min_damping``).
    Unstable zeros and lightly damped ones (e.g. sampling zeros near -1) are not cancelled but
    phase-compensated. A slow real zero near +1 is well damped and is cancelled: leaving it
    uncancelled would give ``|Bu|^2 / Bu(1)^2`` a huge high-frequency gain.
    """
    zeros = np.asarray(zeros, dtype=complex)
    radius = np.abs(zeros)
    damping = zero_damping(zeros) if zeros.size else np.zeros(0)
    cancel = (radius < max_radius) & ((radius < fast_radius) | (damping >= min_damping))
    return zeros[cancel], zeros[~cancel]


def zpetc(model: ParametricModel, min_damping: float = 0.3) -> LearningFilter:
    """ZPETC inverse of ``model`` (see the module docstring).

    Parameters
    ----------
    model
        ``T_fit = z^-d B / A``.
    min_damping
        Zeros are cancelled if well damped (see :func:`split_zeros`; default 0.3), in [0, 1].

    Returns
    -------
    LearningFilter
        ``L_c`` (stable, causal) and the preview ``P = d + p + mu``.
    """
    if not 0.0 <= float(min_damping) <= 1.0:
        raise RCParameterError("min_damping", min_damping, "a damping ratio in [0, 1]")
    cancel, keep = split_zeros(model.zeros, float(min_damping))
    bs = model.b[0] * np.real(np.poly(cancel)) if cancel.size else np.array([model.b[0]])
    bu = np.real(np.poly(keep)) if keep.size else np.array([1.0])
    bu1 = float(np.sum(bu))
    if abs(bu1) < 1e-9:
        raise RCParameterError(
            "model.b", model.b.tolist(), "a numerator without a zero at z = 1 (DC gain != 0)"
        )
    num = np.convolve(model.a, bu[::-1]) / bu1**2
    den = bs / bs[0]
    num = num / bs[0]
    preview = model.total_delay + keep.size
    return LearningFilter(num, den, preview, model.ts)
