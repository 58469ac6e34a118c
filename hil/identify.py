"""Closed-loop FRF identification of the complementary sensitivity T, as in the paper.

For each scenario and operating pressure (its PEEP and its IPAP level) the plant runs under the
benchmark integral controller C(z) = 0.01257/(z - 1) with the reference

    r[k] = level                         for the settling phase,
    r[k] = level + multisine[k mod P]    afterwards, for n_periods periods,

and T(e^{jw}) = Y/R is estimated at the excited bins by :func:`rc.frf.estimate_frf` (transient
periods discarded, periods averaged, a variance per frequency). Ts = 2 ms.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.errors import ConfigError
from hil.loop import BreathSchedule, FixedReference, RunLog, make_tick, run_direct
from hil.records import RecordSink
from rc.controllers import IntegralController
from rc.frf import FRF, estimate_frf, multisine
from virtual_bench.plant import PlantFactory, build_plant, make_plant
from virtual_bench.scenarios import Scenario

PAPER_PATIENTS = ("adult", "pediatric", "baby")
# Largest fraction of the excitation's samples whose command may saturate.
MAX_SATURATED_FRACTION = 0.001


@dataclass(frozen=True)
class IdentificationSettings:
    """The excitation experiment.

    Attributes
    ----------
    period_samples
        P, samples per multisine period (2 s at Ts = 2 ms: 0.5 Hz resolution).
    n_periods
        Periods applied after settling, including the transient ones.
    n_transient
        Leading periods discarded.
    rms_mbar
        RMS of the multisine, mbar: small against the operating point so the loop stays linear
        (and the blower away from 0).
    f_max_hz
        Highest excited frequency, Hz (close to Nyquist, 250 Hz, so the stability check sees the
        whole axis).
    settle_s
        Constant-reference phase before the excitation, s.
    seed
        Seed of the multisine phases and of the plant noise.
    """

    period_samples: int = 1000
    n_periods: int = 102
    n_transient: int = 2
    rms_mbar: float = 1.0
    f_max_hz: float = 240.0
    settle_s: float = 3.0
    seed: int = 0


def identify_level(
    scenario: Scenario,
    level_mbar: float,
    settings: IdentificationSettings = IdentificationSettings(),
    plant_factory: PlantFactory = make_plant,
    label: str = "",
    sinks: Sequence[RecordSink] = (),
) -> FRF:
    """FRF of T at one operating pressure ``level_mbar`` of ``scenario``.

    Every sample of the experiment (reference, measured pressure, command, ground truth) goes
    to ``sinks`` as the run of controller ``identify-<label>``."""
    plant = build_plant(scenario, plant_factory)
    ts = plant.ts
    excitation = multisine(
        settings.period_samples, ts, settings.f_max_hz, settings.rms_mbar, settings.seed
    )
    n_settle = round(settings.settle_s / ts)
    r = np.concatenate(
        [np.full(n_settle, level_mbar), level_mbar + np.tile(excitation.signal, settings.n_periods)]
    )
    controller = IntegralController(u_max=scenario.blower.p_max_mbar)
    label = label or f"{scenario.name}@{level_mbar:g}mbar"
    # The experiment is one long "period" (no breaths); the log only records and hands over.
    reference = FixedReference(r, ts, level_mbar)
    log = RunLog(f"identify-{label}", reference, sinks=sinks, breath_metrics=False)
    tick = make_tick(controller, controller, log, BreathSchedule.constant(reference, 1))
    result = run_direct(plant, tick, log, r.size, seed=settings.seed)
    y = result.channel("measured")
    saturated = int(np.count_nonzero(result.channel("saturated")[n_settle:]))
    # A saturated loop is not the linear T the FRF stands for: refuse rather than mislead.
    if saturated > MAX_SATURATED_FRACTION * (r.size - n_settle):
        raise ConfigError(
            f"the blower command saturated in {saturated} of {r.size - n_settle} samples while "
            f"identifying {scenario.name} at {level_mbar:g} mbar: the loop cannot hold this "
            "operating point, so its FRF would be meaningless",
            where=f"identify {scenario.name}",
            accepted=f"an operating point the blower reaches within [0, "
            f"{scenario.blower.p_max_mbar:g}] mbar, and a smaller --rms",
        )
    return estimate_frf(
        r[n_settle:],
        y[n_settle:],
        settings.period_samples,
        settings.n_transient,
        excitation.excited_bins,
        ts=ts,
        label=label,
        operating_point=level_mbar,
    )


def identify(
    scenarios: Sequence[Scenario],
    settings: IdentificationSettings = IdentificationSettings(),
    plant_factory: PlantFactory = make_plant,
    on_done: Callable[[FRF], None] | None = None,
    sinks: Sequence[RecordSink] = (),
) -> list[FRF]:
    """FRFs of T for every scenario at its PEEP and at its IPAP level (2 per scenario); every
    experiment's samples go to ``sinks``."""
    frfs = []
    for scenario in scenarios:
        v = scenario.ventilation
        for name, level in (("peep", v.peep_mbar), ("ipap", v.ipap_mbar)):
            frf = identify_level(
                scenario, level, settings, plant_factory, f"{scenario.name}-{name}", sinks
            )
            frfs.append(frf)
            if on_done is not None:
                on_done(frf)
    return frfs


FRF_FILE_FORMAT = "ventilator-rc-bench/frfs"
FRF_FILE_VERSION = 1


def save_frfs(frfs: Sequence[FRF], path: str | Path, settings: IdentificationSettings) -> Path:
    """Write FRFs and the experiment that measured them to a human-readable JSON file."""
    doc = {
        "format": FRF_FILE_FORMAT,
        "version": FRF_FILE_VERSION,
        "experiment": dataclasses.asdict(settings),
        "frfs": [
            {
                "label": f.label,
                "operating_point_mbar": f.operating_point,
                "ts_s": f.ts,
                "freq_hz": f.freq_hz.tolist(),
                "response_re": f.response.real.tolist(),
                "response_im": f.response.imag.tolist(),
                "variance": f.variance.tolist(),
            }
            for f in frfs
        ],
    }
    path = Path(path)
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


def load_frfs(path: str | Path) -> list[FRF]:
    """Read a file written by :func:`save_frfs`; anything else is a ConfigError naming the file
    and the field."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError("file not found", where=str(path)) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"not a JSON FRF file: {exc}", where=str(path)) from None
    if not isinstance(doc, dict) or doc.get("format") != FRF_FILE_FORMAT:
        raise ConfigError("not an FRF file", where=f"{path}:format", accepted=repr(FRF_FILE_FORMAT))
    if doc.get("version") != FRF_FILE_VERSION:
        raise ConfigError(
            f"FRF file version {doc.get('version')!r}",
            where=f"{path}:version",
            accepted=str(FRF_FILE_VERSION),
        )
    frfs = []
    for i, item in enumerate(doc.get("frfs") or []):
        where = f"{path}:frfs[{i}]"
        try:
            frfs.append(
                FRF(
                    freq_hz=np.asarray(item["freq_hz"], dtype=float),
                    response=np.asarray(item["response_re"], dtype=float)
                    + 1j * np.asarray(item["response_im"], dtype=float),
                    variance=np.asarray(item["variance"], dtype=float),
                    ts=float(item["ts_s"]),
                    label=str(item["label"]),
                    operating_point=item["operating_point_mbar"],
                )
            )
        except KeyError as exc:
            raise ConfigError(f"missing field {exc.args[0]!r}", where=where) from None
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"invalid FRF: {exc}", where=where) from None
    if not frfs:
        raise ConfigError("no FRFs in the file", where=f"{path}:frfs", accepted="at least one")
    return frfs
