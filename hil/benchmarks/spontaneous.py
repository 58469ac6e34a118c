"""``hil benchmark spontaneous``: the three controllers on spontaneously breathing patients.

The paper's three patients (``adult``, ``pediatric``, ``baby``) with efforts of 5 and 10 mbar and a
15 % coefficient of variation of the effort rate (the shipped ``<patient>-effort-<A>`` scenarios),
ventilated in assist/control pressure control (``hil run --mode pc-ac``: triggered by the
patient, time-cycled, the paper's target profile restarted at each breath's start), with the
default trigger settings on every patient (``--trigger-detector level``: the former rule at its
per-patient thresholds, :data:`TRIGGER_LPM`, for comparison). The
integral controller, the paper's fixed-period RC and the triggered RC
(:class:`rc.TriggeredRepetitiveController`) run on the same patients and seeds.

Reported per case (patient x effort x seed), per controller: the aligned error at the sensor and at
the patient (:func:`hil.metrics.aligned_error`; "b30": the mean over breaths 26-30, one breath
alone varies with its effort), the ratios integral / triggered RC and fixed RC / triggered RC, the
asynchrony index, the trigger delay (median, from the effort's onset to the trigger) and the rise
delay (median, from the onset to the true airway pressure at PEEP + 10 % of the span: what the
patient feels; the loop's 12 samples and the blower's rise after the trigger), and any safety fault
(a run that faults is reported as such). The floor that the non-repeating part of the effort sets
is given two ways: (1) *decomposition*: the integral loop's aligned error of breaths 10-30 split
into its mean over the breaths (on the time-since-start axis: what repeats) and the rest; a
controller that removed exactly the repeating part would leave the rest, whose aligned norm (median
over the breaths) is the floor; (2) *zero variability*: the triggered RC on the same patient with
the rate and amplitude variability set to 0 (every effort alike), which shows how much of its error
the variability causes. A third, the *causal floor*: the error of a perfect controller that cannot
act before the trigger (the pressure the target delayed by the loop's 12 samples on the rise, exact
elsewhere; :func:`causal_floor`): the part of the error no memory indexed by the time since the
trigger can remove, whatever the variability.

Rise times (``--rise-times``): the scenarios' 50 ms and 100 ms. A triggered breath's rise cannot
be anticipated (the breath starts when the patient triggers it): the loop's 12-sample delay
leaves the causal floor on the rise, the largest part of the triggered RC's error, so the ratio
to the integral controller depends on the rise time (3.1 to 4.6 at 50 ms, 4.1 to 5.9 at 100 ms,
3 seeds).

``--safety-minutes M``: each patient with 5 and 10 mbar efforts, integral and triggered RC, M
simulated minutes each: the alarms raised (a disconnection or occlusion here is a false alarm).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time

import numpy as np

PATIENTS = ("adult", "pediatric", "baby")
AMPLITUDES = (5, 10)
CONTROLLERS = ("integral", "rc", "triggered-rc")
N_PERIODS = 34  # nominal periods per run: 38 to 46 breaths at the shipped effort rates
B30 = (26, 30)  # breaths (from 1) whose mean is the "breath 30" figure
FLOOR_BREATHS = (10, 30)
# The ``level`` detector's flow trigger per patient, L/min (``--trigger-detector level``, the
# former default, for comparison): 2 on the R = 50 mbar s/L patients; the adult's flows are ten
# times larger (R = 5) and so is the model error of the effort flow (1 to 2 L/min of a 60
# L/min expiration): at 2 L/min half its breaths were auto-triggers, at 5 none. The default
# ``ramp`` detector runs the one default setting on every patient (its threshold adapts to the
# noise it measures).
TRIGGER_LPM = {"adult": 5.0, "pediatric": 2.0, "baby": 2.0}
TARGET_VS_INTEGRAL = 3.0
TARGET_VS_RC = 2.0
TARGET_DELAY_S = 0.1


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "spontaneous",
        help="integral, fixed-period RC and triggered RC on breathing patients",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    from hil.commands._options import seed_value

    parser.add_argument("--design", metavar="FILE", help="design file (default: the shipped one)")
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 per case (default 3)")
    parser.add_argument("--seed0", type=seed_value, default=0, help="first seed (default 0)")
    parser.add_argument(
        "--patients", default=",".join(PATIENTS), help="comma-separated (default all three)"
    )
    parser.add_argument(
        "--safety-minutes",
        type=float,
        default=0.0,
        metavar="M",
        help="also run M simulated minutes per patient and effort and count the alarms",
    )
    parser.add_argument(
        "--rise-times",
        default="0.05,0.1",
        metavar="S,S",
        help="target rise times, s (default 0.05,0.1: the scenarios' 50 ms and 100 ms)",
    )
    parser.add_argument(
        "--trigger-detector",
        choices=("ramp", "level"),
        default="ramp",
        help="flow trigger: ramp (default: the one default setting on every patient) or level "
        "(the former rule, at 5 L/min on the adult and 2 on the others)",
    )
    parser.add_argument("--no-floor", action="store_true", help="skip the zero-variability runs")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(handler=spontaneous_command)


def _mode(patient: str, detector: str = "ramp"):
    """The benchmark's ventilation: assist/control with the default trigger settings (the
    ``level`` detector: its per-patient threshold, :data:`TRIGGER_LPM`)."""
    from hil.ventilation import VentilationMode

    if detector == "level":
        return VentilationMode(
            mode="pc-ac", trigger_detector="level", flow_trigger_lpm=TRIGGER_LPM[patient]
        )
    return VentilationMode(mode="pc-ac", trigger_detector=detector)


def _run(
    scenario, patient, kind, design, seed, n_periods, keep=False, rise_time_s=None, detector="ramp"
):
    """One controller's run; (result, fault message or None)."""
    from drivers.errors import SafetyFault
    from hil.session import RunSpec, run_controller

    spec = RunSpec(scenario, n_periods, seed, rise_time_s, ventilation=_mode(patient, detector))
    try:
        return run_controller(spec, kind, design, keep_samples=keep), None
    except SafetyFault as exc:
        return exc.run_result, str(exc)


def _b30(values: np.ndarray) -> float | None:
    lo, hi = B30
    part = values[lo - 1 : hi]
    return float(np.mean(part)) if part.size == hi - lo + 1 else None


def onset_delay_bound(
    amplitude_mbar: float,
    rise_s: float,
    resistance: float,
    sigma_lps: float,
    ts: float,
    *,
    sigmas: float = 5.0,
    lag_s: float = 0.0,
) -> float:
    """The least delay (s) from an effort's onset at which any detector can see it at
    ``sigmas`` standard deviations of white noise: the matched filter that knows the onset.

    The effort's flow is ``Pmus / R`` with the raised-cosine rise ``Pmus(t) = A (1 - cos(pi t /
    rise)) / 2`` (``resistance`` R in mbar s/L, the patient's plus the hose's); its energy
    over the first T seconds in units of the sample noise, ``sqrt(sum f^2) / sigma`` (sigma in
    L/s per sample of ``ts`` s), grows with T; the bound is the first T at which it reaches
    ``sigmas``, plus ``lag_s`` (the flow estimate's lag, 12 ms on the bench).
    """
    n = 0
    energy = 0.0
    while True:
        t = min(n * ts, rise_s)
        f = amplitude_mbar * 0.5 * (1.0 - math.cos(math.pi * t / rise_s)) / resistance
        energy += f * f
        if math.sqrt(energy) / sigma_lps >= sigmas:
            return n * ts + lag_s
        n += 1


def decomposition_floor(result, n_nominal: int) -> dict[str, float | None]:
    """The floor of the non-repeating part, from one run's samples (module docstring, (1)).

    Breaths ``FLOOR_BREATHS`` of ``result`` (kept samples), each on its own time-since-start
    axis: the repeating part is the mean error over the breaths at each time since the start
    (over the breaths that reach it), the floor each breath's aligned norm of its error minus
    that mean; returned: the median over the breaths, at the sensor and at the patient, mbar.
    """
    from hil.metrics import aligned_error

    starts = result.breath_starts
    lo, hi = FLOOR_BREATHS
    if len(starts) < hi + 1:
        return {"sensor": None, "patient": None}
    out = {}
    for where, channel in (("sensor", "measured"), ("patient", "p_aw")):
        target, y = result.channel("target"), result.channel(channel)
        errors = [
            target[starts[b] : starts[b + 1]] - y[starts[b] : starts[b + 1]]
            for b in range(lo - 1, hi)
        ]
        longest = max(e.size for e in errors)
        padded = np.full((len(errors), longest), np.nan)
        for i, e in enumerate(errors):
            padded[i, : e.size] = e
        mean = np.nanmean(padded, axis=0)
        left = [aligned_error(e - mean[: e.size], n_nominal) for e in errors]
        out[where] = float(np.median(left))
    return out


def causal_floor(profile, delay_samples: int) -> float:
    """The aligned error (mbar) of a perfect controller that cannot act before the trigger:
    the pressure is the target ``delay_samples`` late on the rise (nothing after the trigger
    reaches the sensor sooner), exact elsewhere (the fall comes at a known time since the
    start, so a memory anticipates it). A lower bound for any causal controller on a
    triggered breath; the variability of the effort adds to it."""
    from hil.metrics import aligned_error

    r = profile.samples()
    n = r.size
    late = np.concatenate([np.full(delay_samples, profile.peep), r[: n - delay_samples]])
    rise = np.arange(n) < profile.inspiratory_samples  # the rise and the plateau after it
    return aligned_error(np.where(rise, r - late, 0.0), n)


def run_case(
    patient: str,
    amplitude: int,
    seed: int,
    design,
    *,
    floor: bool = True,
    rise_time_s=None,
    detector: str = "ramp",
) -> dict:
    from hil.metrics import asynchrony_summary
    from virtual_bench.scenarios import get_scenario, with_overrides

    name = f"{patient}-effort-{amplitude}"
    scenario = get_scenario(name)
    n_nominal = scenario.samples_per_breath
    rise = scenario.ventilation.rise_time_s if rise_time_s is None else rise_time_s
    case: dict = {
        "scenario": name,
        "patient": patient,
        "amplitude_mbar": amplitude,
        "seed": seed,
        "rise_time_s": rise,
    }
    from hil.session import profile_for

    profile = profile_for(scenario, rise)
    case["floor_causal"] = {
        "sensor": causal_floor(profile, scenario.total_delay_samples),
        # the airway pressure answers a command after the blower's dead time, the hose and
        # the loop's sample, before the pilot line
        "patient": causal_floor(
            profile, scenario.blower.dead_time_samples + scenario.hose.delay_samples + 1
        ),
    }
    for kind in CONTROLLERS:
        result, fault = _run(
            scenario, patient, kind, design, seed, N_PERIODS, kind == "integral", rise, detector
        )
        e_s = result.metric("e2_aligned_sensor") if len(result.breaths) else np.empty(0)
        e_p = result.metric("e2_aligned_patient") if len(result.breaths) else np.empty(0)
        summary = asynchrony_summary(result.breaths)
        case[kind] = {
            "fault": fault,
            "breaths": len(result.breaths),
            "e2_aligned_sensor": e_s.tolist(),
            "e2_aligned_patient": e_p.tolist(),
            "b30_sensor": _b30(e_s),
            "b30_patient": _b30(e_p),
            "asynchrony_index": summary.get("asynchrony_index"),
            "trigger_delay_median": summary.get("trigger_delay_median"),
            "trigger_delay_p95": summary.get("trigger_delay_p95"),
            "rise_delay_median": summary.get("rise_delay_median"),
            "ineffective": summary.get("ineffective"),
            "auto_trigger": summary.get("auto_trigger"),
            "double_trigger": summary.get("double_trigger"),
            "backup": summary.get("backup"),
            "ptp_trigger_median": summary.get("ptp_trigger_median"),
            "alarms": sorted({e.kind for e in result.events if e.severity != "info"}),
        }
        if kind == "integral":
            case["floor_decomposition"] = decomposition_floor(result, n_nominal)
    if floor:
        still = with_overrides(scenario, {"effort.rate_cv": 0.0, "effort.amplitude_cv": 0.0})
        result, fault = _run(
            still, patient, "triggered-rc", design, seed, N_PERIODS, False, rise, detector
        )
        e_s = result.metric("e2_aligned_sensor") if len(result.breaths) else np.empty(0)
        e_p = result.metric("e2_aligned_patient") if len(result.breaths) else np.empty(0)
        case["floor_zero_variability"] = {
            "fault": fault,
            "b30_sensor": _b30(e_s),
            "b30_patient": _b30(e_p),
        }
    trc, i, rc = case["triggered-rc"], case["integral"], case["rc"]

    def ratio(a, b):
        return a / b if a is not None and b else None

    case["ratio_integral_trc"] = ratio(i["b30_sensor"], trc["b30_sensor"])
    case["ratio_rc_trc"] = ratio(rc["b30_sensor"], trc["b30_sensor"])
    case["ratio_integral_trc_patient"] = ratio(i["b30_patient"], trc["b30_patient"])
    return case


def safety_case(
    patient: str,
    amplitude: int,
    kind: str,
    design,
    minutes: float,
    seed: int,
    detector: str = "ramp",
) -> dict:
    from hil.metrics import asynchrony_summary
    from virtual_bench.scenarios import get_scenario

    scenario = get_scenario(f"{patient}-effort-{amplitude}")
    periods = max(1, round(minutes * 60.0 / scenario.ventilation.period_s))
    started = time.perf_counter()
    result, fault = _run(scenario, patient, kind, design, seed, periods, detector=detector)
    alarms = [
        {"kind": e.kind, "t": e.t, "message": e.message}
        for e in result.events
        if e.severity != "info"
    ]
    summary = asynchrony_summary(result.breaths)
    return {
        "scenario": scenario.name,
        "controller": kind,
        "minutes": result.n_samples * result.ts / 60.0,
        "breaths": len(result.breaths),
        "fault": fault,
        "alarms": alarms,
        "false_disconnection": sum(a["kind"] == "disconnection" for a in alarms),
        "false_occlusion": sum(a["kind"] == "occlusion" for a in alarms),
        "apnoea": sum(a["kind"] == "apnoea" for a in alarms),
        "asynchrony_index": summary.get("asynchrony_index"),
        "auto_trigger": summary.get("auto_trigger"),
        "trigger_delay_median": summary.get("trigger_delay_median"),
        "speed_vs_real_time": (result.n_samples * result.ts) / (time.perf_counter() - started),
    }


def _targets(cases: list[dict]) -> dict:
    ok = [c for c in cases if not any(c[k]["fault"] for k in CONTROLLERS if k != "rc")]

    def all_of(test) -> bool:
        return bool(ok) and all(test(c) for c in ok)

    return {
        "no_fault_integral_or_triggered_rc": len(ok) == len(cases),
        "triggered_rc_3x_below_integral_b30": all_of(
            lambda c: (c["ratio_integral_trc"] or 0) >= TARGET_VS_INTEGRAL
        ),
        "triggered_rc_2x_below_fixed_rc_b30": all_of(
            lambda c: c["rc"]["fault"] is not None or (c["ratio_rc_trc"] or 0) >= TARGET_VS_RC
        ),
        "asynchrony_no_worse_than_integral": all_of(
            lambda c: (
                (c["triggered-rc"]["asynchrony_index"] or 0)
                <= (c["integral"]["asynchrony_index"] or 0) + 1e-9
            )
        ),
        "trigger_delay_median_at_most_100ms": all_of(
            lambda c: (c["triggered-rc"]["trigger_delay_median"] or math.inf) <= TARGET_DELAY_S
        ),
    }


def spontaneous_command(args: argparse.Namespace) -> int:
    from drivers.errors import ConfigError
    from hil.progress import progress_bar
    from hil.records import json_safe
    from hil.session import load_run_design

    patients = tuple(p.strip() for p in args.patients.split(",") if p.strip())
    unknown = [p for p in patients if p not in PATIENTS]
    if unknown or not patients:
        raise ConfigError(
            f"{unknown or args.patients!r}", where="--patients", accepted=", ".join(PATIENTS)
        )
    if not 1 <= args.seeds <= 100:
        raise ConfigError(f"{args.seeds}", where="--seeds", accepted="1 to 100")
    if not 0 <= args.safety_minutes <= 600:
        raise ConfigError(f"{args.safety_minutes}", where="--safety-minutes", accepted="0 to 600")
    try:
        rises = tuple(float(r) for r in args.rise_times.split(",") if r.strip())
    except ValueError:
        rises = ()
    if not rises or not all(0.0 <= r <= 0.5 for r in rises):
        raise ConfigError(
            f"{args.rise_times!r}", where="--rise-times", accepted="comma-separated s, 0 to 0.5"
        )
    design = load_run_design(args.design)
    seeds = [args.seed0 + i for i in range(args.seeds)]
    started = time.perf_counter()
    cases, safety = [], []
    per_patient = len(seeds) * len(rises) + (2 if args.safety_minutes else 0)
    total = len(patients) * len(AMPLITUDES) * per_patient
    with progress_bar(total=total, description="spontaneous", quiet=args.json) as bar:
        for patient in patients:
            for amplitude in AMPLITUDES:
                for rise in rises:
                    for seed in seeds:
                        cases.append(
                            run_case(
                                patient,
                                amplitude,
                                seed,
                                design,
                                floor=not args.no_floor,
                                rise_time_s=rise,
                                detector=args.trigger_detector,
                            )
                        )
                        bar.advance(1)
                if args.safety_minutes:
                    for kind in ("integral", "triggered-rc"):
                        safety.append(
                            safety_case(
                                patient,
                                amplitude,
                                kind,
                                design,
                                args.safety_minutes,
                                seeds[0],
                                args.trigger_detector,
                            )
                        )
                        bar.advance(1)
    out = {
        "design": args.design or "shipped default",
        "mode": dataclasses.asdict(_mode("pediatric", args.trigger_detector))
        | ({"flow_trigger_lpm": TRIGGER_LPM} if args.trigger_detector == "level" else {}),
        "b30": f"mean of breaths {B30[0]}-{B30[1]}",
        "error_definition": "aligned error: RMS over the breath of (target restarted at the "
        "breath's start - pressure) x sqrt(N nominal), mbar; at the sensor and at the patient",
        "seconds": time.perf_counter() - started,
        "targets": {
            f"rise {1000 * r:g} ms": _targets([c for c in cases if c["rise_time_s"] == r])
            for r in rises
        },
        "cases": cases,
        "safety": safety,
    }
    if args.json:
        print(json.dumps(json_safe(out), allow_nan=False))
    else:
        _print(out)
    return 0


def _fmt(value, digits: int = 1) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def _print(out: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    if not console.is_terminal:
        console = Console(width=200)
    table = Table(
        title="Spontaneous breathing, assist/control PC: aligned error at the sensor, mean of "
        f"breaths {B30[0]}-{B30[1]}, mbar [at the patient]; asynchrony index %; trigger "
        "delay median ms (effort onset to trigger; rise delay: onset to the airway pressure "
        "at PEEP + 10 %)",
        title_justify="left",
    )
    for col in (
        "scenario",
        "rise ms",
        "seed",
        "I b30",
        "RC b30",
        "TRC b30",
        "I/TRC",
        "RC/TRC",
        "floor (decomp.)",
        "causal floor",
        "TRC b30, CV 0",
        "AI I / RC / TRC",
        "delay I / TRC",
        "rise delay I / TRC",
        "faults",
    ):
        table.add_column(col, justify="right")
    for c in out["cases"]:
        i, rc, trc = c["integral"], c["rc"], c["triggered-rc"]
        fz = c.get("floor_zero_variability", {})
        fd = c["floor_decomposition"]
        table.add_row(
            c["scenario"],
            f"{1000 * c['rise_time_s']:g}",
            str(c["seed"]),
            f"{_fmt(i['b30_sensor'])} [{_fmt(i['b30_patient'])}]",
            "fault" if rc["fault"] else f"{_fmt(rc['b30_sensor'])} [{_fmt(rc['b30_patient'])}]",
            f"{_fmt(trc['b30_sensor'])} [{_fmt(trc['b30_patient'])}]",
            _fmt(c["ratio_integral_trc"], 2),
            "-" if rc["fault"] else _fmt(c["ratio_rc_trc"], 2),
            f"{_fmt(fd['sensor'])} [{_fmt(fd['patient'])}]",
            f"{_fmt(c['floor_causal']['sensor'])} [{_fmt(c['floor_causal']['patient'])}]",
            f"{_fmt(fz.get('b30_sensor'))} [{_fmt(fz.get('b30_patient'))}]" if fz else "-",
            " / ".join(_fmt(x["asynchrony_index"]) for x in (i, rc, trc)),
            " / ".join(
                _fmt(
                    None if x["trigger_delay_median"] is None else 1000 * x["trigger_delay_median"],
                    0,
                )
                for x in (i, trc)
            ),
            " / ".join(
                _fmt(
                    None if x.get("rise_delay_median") is None else 1000 * x["rise_delay_median"],
                    0,
                )
                for x in (i, trc)
            ),
            ", ".join(
                f"{k}: {x['fault'].split(':')[0]}"
                for k, x in (("RC", rc), ("I", i), ("TRC", trc))
                if x["fault"]
            )
            or "-",
        )
    console.print(table)
    if out["safety"]:
        table = Table(
            title="Long runs: alarms (a disconnection or occlusion is false)", title_justify="left"
        )
        for col in (
            "scenario",
            "controller",
            "minutes",
            "breaths",
            "disconnection",
            "occlusion",
            "apnoea",
            "other alarms",
            "AI %",
            "auto-triggers",
            "delay ms",
            "x real time",
        ):
            table.add_column(col, justify="right")
        for s in out["safety"]:
            other = sorted(
                {a["kind"] for a in s["alarms"]} - {"disconnection", "occlusion", "apnoea"}
            )
            table.add_row(
                s["scenario"],
                s["controller"],
                _fmt(s["minutes"]),
                str(s["breaths"]),
                str(s["false_disconnection"]),
                str(s["false_occlusion"]),
                str(s["apnoea"]),
                ", ".join(other) or "-",
                _fmt(s["asynchrony_index"]),
                str(s["auto_trigger"]),
                _fmt(
                    None if s["trigger_delay_median"] is None else 1000 * s["trigger_delay_median"],
                    0,
                ),
                _fmt(s["speed_vs_real_time"], 0),
            )
        console.print(table)
    for rise, targets in out["targets"].items():
        console.print(
            f"targets at {rise}: "
            + ", ".join(f"{k} {'PASS' if v else 'FAIL'}" for k, v in targets.items())
        )
    console.print(f"{out['seconds']:.0f} s")
