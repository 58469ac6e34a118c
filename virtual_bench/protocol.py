"""The plant seam: what the direct loop (and the virtual rig) step, one sample at a time.

Users plug in their own model with ``--plant package.module:factory`` where
``factory(scenario: virtual_bench.scenarios.Scenario) -> Plant``.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol, runtime_checkable


class PlantTruth(NamedTuple):
    """Ground truth of the latest sample (NaN where a model does not know a quantity).

    Attributes
    ----------
    p_aw
        True airway pressure at the patient's mouth (Y-piece), mbar.
    p_lung
        Alveolar (lung) pressure, mbar.
    q_patient
        Flow into the patient, L/s (positive on inspiration).
    volume
        Lung volume above the end-expiratory rest volume, L.
    q_leak
        Leak flow to ambient, L/s.
    p_out
        Blower outlet pressure, mbar.
    p_mus
        Patient's inspiratory muscle pressure Pmus >= 0, mbar (0 for a sedated patient). With
        it the lung obeys ``p_aw + p_mus = R q_patient + volume / C`` and ``p_lung`` is the
        alveolar pressure ``volume / C - p_mus``.
    effort_onset
        1.0 at the sample where a patient effort starts (its Pmus still 0), else 0.0.
        :func:`virtual_bench.effort.efforts_from_truth` turns the two channels back into the
        list of efforts.

    The last two fields default to 0.0, so a model written for the first six keeps working
    and says what it is, a lung without effort (``PlantTruth(0, 0, 0, 0, 0, 0)`` is the
    sedated plant at rest). Where there is no ground truth at all (hardware) every field is
    NaN (:data:`hil.loop.NAN_TRUTH`), and recordings made before these two fields existed read
    back NaN for them.
    """

    p_aw: float
    p_lung: float
    q_patient: float
    volume: float
    q_leak: float
    p_out: float
    p_mus: float = 0.0
    effort_onset: float = 0.0


@runtime_checkable
class Plant(Protocol):
    """A sampled plant from blower command to measured airway pressure.

    Attributes
    ----------
    ts
        Sample time, s (2e-3 for the shipped models).
    """

    ts: float

    def reset(self, seed: int | None = None) -> float:
        """Return to the initial state (all pressures at ambient, at rest) and reseed the noise.

        Returns the measured airway pressure of sample 0, mbar.
        """

    def step(self, command: float) -> float:
        """Apply blower command ``command`` (mbar) for one sample; return the next measured airway
        pressure, mbar."""

    def truth(self) -> PlantTruth:
        """Ground truth of the sample last returned by :meth:`step` (or :meth:`reset`)."""
