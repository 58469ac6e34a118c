"""Scenarios: the shipped data, unit conversion, variants, validation, TOML files, overrides and
the ``hil scenarios`` command."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from importlib import resources
from pathlib import Path

import pytest

from drivers.errors import ConfigError
from hil.cli import main as hil_main
from virtual_bench.scenarios import (
    MBAR_PER_CMH2O,
    BlowerModel,
    Effort,
    Hose,
    Leak,
    Patient,
    Scenario,
    SensorModel,
    Ventilation,
    effort_scenario_names,
    get_scenario,
    iso_expected_tidal_volume_l,
    parse_overrides,
    scenario_names,
    variant_names,
    with_overrides,
)

SHARED_DATA = Path("/work/shared/data")


def package_csv(name: str) -> list[dict[str, str]]:
    text = resources.files("virtual_bench.data").joinpath(name).read_text()
    return list(csv.DictReader(text.splitlines()))


# -- named scenarios ---------------------------------------------------------------------------


def test_scenario_names_are_the_paper_patients_then_the_21_iso_cases():
    names = scenario_names()
    assert names[:3] == ("adult", "pediatric", "baby")
    assert names[3:] == tuple(f"iso-{i}" for i in range(1, 22))


@pytest.mark.skipif(not SHARED_DATA.is_dir(), reason="the team's shared data is not mounted")
@pytest.mark.parametrize("name", ["paper_patients.csv", "iso_80601_2_12_pressure_control.csv"])
def test_shipped_csv_is_a_faithful_copy_of_the_reference_data(name):
    shipped = resources.files("virtual_bench.data").joinpath(name).read_text()
    assert shipped == (SHARED_DATA / name).read_text()


def test_paper_patients_are_table_1():
    # Table 1 of Reinders et al. (2020), typed in independently of the CSV.
    table_1 = {
        "adult": (5, 0.050, 15, 5, 15, 1.5, 2.5),
        "pediatric": (50, 0.010, 20, 5, 35, 1.0, 2.0),
        "baby": (50, 0.003, 30, 10, 25, 0.6, 1.4),
    }
    for name, (r, c, rate, peep, ipap, ti, te) in table_1.items():
        s = get_scenario(name)
        assert (s.patient.resistance, s.patient.compliance) == (r, c)
        v = s.ventilation
        assert (v.rate_per_min, v.peep_mbar, v.ipap_mbar, v.inspiratory_time_s) == (
            rate,
            peep,
            ipap,
            ti,
        )
        assert v.expiratory_time_s == pytest.approx(te, abs=1e-12)
        assert v.rise_time_s == 0.05
        assert s.samples_per_breath == round(60 / rate / 0.002)
        assert s.total_delay_samples == 12
        assert s.ts == 0.002


def test_iso_cases_are_converted_to_mbar_and_l_per_mbar():
    rows = package_csv("iso_80601_2_12_pressure_control.csv")
    assert len(rows) == 21
    for row in rows:
        s = get_scenario(f"iso-{row['case']}")
        cm = 0.980665
        assert s.patient.resistance == pytest.approx(float(row["resistance_cmh2o_s_per_l"]) * cm)
        assert s.patient.compliance == pytest.approx(
            float(row["compliance_ml_per_cmh2o"]) * 1e-3 / cm
        )
        assert s.ventilation.peep_mbar == pytest.approx(float(row["peep_cmh2o"]) * cm)
        assert s.ventilation.ipap_mbar == pytest.approx(float(row["pip_cmh2o"]) * cm)
        period = 60 / float(row["rate_per_min"])
        ti = float(row["inspiratory_time_s"])
        assert s.ventilation.expiratory_time_s == pytest.approx(period - ti)
        # the same hose and leak as the paper's patients (ISO gives no leak)
        assert s.hose == get_scenario("pediatric").hose
        assert s.leak == get_scenario("pediatric").leak
        assert iso_expected_tidal_volume_l(s.name) == float(row["expected_tidal_volume_ml"]) / 1000


def test_iso_case_7_is_the_pediatric_patient_in_cmh2o():
    iso7, ped = get_scenario("iso-7"), get_scenario("pediatric")
    assert iso7.patient.resistance == pytest.approx(ped.patient.resistance * MBAR_PER_CMH2O)
    assert iso7.patient.compliance == pytest.approx(ped.patient.compliance / MBAR_PER_CMH2O)
    assert iso7.samples_per_breath == ped.samples_per_breath == 1500
    # R*C (a time) does not depend on the pressure unit
    assert iso7.patient.resistance * iso7.patient.compliance == pytest.approx(0.5)


# -- variants ----------------------------------------------------------------------------------


def test_variants_change_only_their_part():
    base = get_scenario("pediatric")
    long = get_scenario("pediatric+long-hose")
    assert long.name == "pediatric+long-hose"
    assert long.hose.delay_samples == 8 and long.total_delay_samples == 15
    assert dataclasses.replace(long, hose=base.hose, name=base.name) == base
    assert get_scenario("adult+large-leak").leak.k == 2 * base.leak.k
    assert get_scenario("baby+no-leak").leak.k == 0.0
    both = get_scenario("iso-7+narrow-hose+no-leak")
    assert both.hose.resistance == 3.0 and both.leak.k == 0.0
    assert set(variant_names()) >= {"long-hose", "no-leak", "large-leak", "linear-leak"}


@pytest.mark.parametrize(
    "name, fragment",
    [
        ("adult+long-hose+short-hose", "two hose variants"),
        ("adult+no-leak+large-leak", "two leak variants"),
        ("adult+purple-hose", "unknown scenario variant"),
    ],
)
def test_bad_variants_are_config_errors(name, fragment):
    with pytest.raises(ConfigError, match=fragment) as info:
        get_scenario(name)
    assert info.value.accepted


def test_unknown_scenario_name_lists_the_accepted_names():
    with pytest.raises(ConfigError) as info:
        get_scenario("teenager")
    text = str(info.value)
    assert "'teenager'" in text
    for name in ("adult", "pediatric", "baby", "iso-1", "iso-21", "long-hose", ".toml"):
        assert name in text


# -- validation --------------------------------------------------------------------------------

PED = get_scenario("pediatric")


@pytest.mark.parametrize(
    "build, where",
    [
        (lambda: Patient(resistance=-5, compliance=0.01), "patient.resistance"),
        (lambda: Patient(resistance=0, compliance=0.01), "patient.resistance"),
        (lambda: Patient(resistance=5, compliance=-0.01), "patient.compliance"),
        (lambda: Patient(resistance=5, compliance=math.nan), "patient.compliance"),
        (
            lambda: Patient(resistance=5, compliance=0.01, resistance_quadratic=-1),
            "patient.resistance_quadratic",
        ),
        (lambda: Patient(resistance=5, compliance=0.01, resistance_2=5), "patient.compliance_2"),
        (
            lambda: Patient(resistance=5, compliance=0.01, resistance_2=5, compliance_2=0),
            "patient.compliance_2",
        ),
        (lambda: Ventilation(0, 5, 20, 1.0), "ventilation.rate_per_min"),
        (lambda: Ventilation(20, -1, 20, 1.0), "ventilation.peep_mbar"),
        (lambda: Ventilation(20, 10, 8, 1.0), "ventilation.ipap_mbar"),
        (lambda: Ventilation(20, 10, 10, 1.0), "ventilation.ipap_mbar"),
        (lambda: Ventilation(20, 5, 20, 3.0), "ventilation.inspiratory_time_s"),
        (lambda: Ventilation(20, 5, 20, 4.0), "ventilation.inspiratory_time_s"),
        (lambda: Ventilation(20, 5, 20, 0.0), "ventilation.inspiratory_time_s"),
        (lambda: Ventilation(20, 5, 20, 1.0, rise_time_s=1.5), "ventilation.rise_time_s"),
        (lambda: Ventilation(20, 5, 20, 1.0, rise_time_s=-0.01), "ventilation.rise_time_s"),
        (lambda: Hose(resistance=0.0), "hose.resistance"),
        (lambda: Hose(resistance_quadratic=-1), "hose.resistance_quadratic"),
        (lambda: Hose(delay_samples=-1), "hose.delay_samples"),
        (lambda: Hose(delay_samples=2.5), "hose.delay_samples"),
        (lambda: Leak(kind="sieve"), "leak.kind"),
        (lambda: Leak(k=-0.1), "leak.k"),
        (lambda: Leak(p_laminar_mbar=0.0), "leak.p_laminar_mbar"),
        (lambda: BlowerModel(dead_time_samples=-1), "blower.dead_time_samples"),
        (lambda: BlowerModel(time_constant_s=0.0), "blower.time_constant_s"),
        (lambda: BlowerModel(p_max_mbar=0.5), "blower.p_max_mbar"),
        (lambda: BlowerModel(slew_rate_mbar_per_s=0.0), "blower.slew_rate_mbar_per_s"),
        (lambda: SensorModel(delay_samples=-2), "sensor.delay_samples"),
        (lambda: SensorModel(noise_sigma_mbar=-0.1), "sensor.noise_sigma_mbar"),
        (lambda: SensorModel(quantisation_mbar=2.0), "sensor.quantisation_mbar"),
        (lambda: SensorModel(offset_mbar=9.0), "sensor.offset_mbar"),
        (lambda: dataclasses.replace(PED, ts=0.0), "ts"),
        (lambda: dataclasses.replace(PED, name=""), "name"),
        (
            lambda: dataclasses.replace(PED, blower=BlowerModel(p_max_mbar=30.0)),
            "ventilation.ipap_mbar",
        ),
        (
            lambda: dataclasses.replace(PED, ts=0.3),
            "ts",
        ),
        (
            lambda: dataclasses.replace(PED, patient=Patient(resistance=1.0, compliance=0.001)),
            "patient.compliance",
        ),
        (
            lambda: dataclasses.replace(
                PED, patient=Patient(5.0, 0.01, resistance_2=2.0, compliance_2=0.0005)
            ),
            "patient.compliance_2",
        ),
        (
            lambda: dataclasses.replace(
                PED, ventilation=Ventilation(20, 5, 20, 2.995, rise_time_s=0.0)
            ),
            "ventilation.expiratory_time_s (60/rate - Ti)",
        ),
    ],
)
def test_every_bad_value_is_a_config_error_naming_the_field_and_the_accepted_range(build, where):
    with pytest.raises(ConfigError) as info:
        build()
    assert info.value.where == where
    assert info.value.accepted, "the error must say what is accepted"
    assert info.value.exit_code == 2


def test_range_messages_are_readable():
    with pytest.raises(ConfigError) as info:
        Patient(resistance=-5, compliance=0.01)
    assert str(info.value) == (
        "patient.resistance: -5 is out of range (accepted: 0 < x <= 1000 mbar*s/L)"
    )
    with pytest.raises(ConfigError) as info:
        Ventilation(20, 5, 20, 3.0)
    assert "shorter than the period 60/rate = 3 s" in str(info.value)


def test_period_too_short_for_the_whole_breath_is_refused():
    with pytest.raises(ConfigError, match="IPAP 8 mbar is not above PEEP 10 mbar"):
        Ventilation(20, 10, 8, 1.0)


# -- TOML files --------------------------------------------------------------------------------


def write(tmp_path: Path, text: str, name: str = "custom.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_a_full_custom_scenario_from_toml(tmp_path):
    path = write(
        tmp_path,
        """
        ts = 0.002
        [patient]
        resistance = 20
        compliance = 0.02
        resistance_quadratic = 3.5
        [ventilation]
        rate_per_min = 15
        peep_mbar = 5
        ipap_mbar = 20
        inspiratory_time_s = 1.2
        [leak]
        kind = "linear"
        k = 0.02
        [sensor]
        noise_sigma_mbar = 0.0
        """,
        name="my-patient.toml",
    )
    s = get_scenario(str(path))
    assert s.name == "my-patient"
    assert s.patient == Patient(20.0, 0.02, 3.5)
    assert s.ventilation.expiratory_time_s == pytest.approx(2.8)
    assert s.leak == Leak(kind="linear", k=0.02)
    assert s.sensor == SensorModel(noise_sigma_mbar=0.0)
    assert s.hose == Hose() and s.blower == BlowerModel()
    assert s.samples_per_breath == 2000


def test_a_toml_scenario_from_a_named_base_with_variants(tmp_path):
    path = write(
        tmp_path,
        """
        name = "pediatric, stiffer"
        base = "pediatric+long-hose"
        [patient]
        compliance = 0.005
        """,
    )
    s = get_scenario(path)
    base = get_scenario("pediatric+long-hose")
    assert s.name == "pediatric, stiffer"
    assert s.patient == dataclasses.replace(base.patient, compliance=0.005)
    assert (s.ventilation, s.hose, s.leak) == (base.ventilation, base.hose, base.leak)


@pytest.mark.parametrize(
    "text, key",
    [
        ("colour = 'red'\n[patient]\nresistance = 5\ncompliance = 0.01\n", "'colour'"),
        ("base = 'adult'\n[patient]\nresistence = 5\n", "'resistence'"),
        ("base = 'adult'\n[blower]\ntau = 0.01\n", "'tau'"),
    ],
)
def test_an_unknown_key_in_a_toml_scenario_names_the_key_and_the_file(tmp_path, text, key):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        get_scenario(path)
    message = str(info.value)
    assert key in message
    assert str(path) in message
    assert info.value.accepted  # the accepted keys are listed


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("base = 'adult'\n[patient]\nresistance = 'high'\n", "patient:resistance"),
        ("base = 'adult'\n[patient]\nresistance = -3\n", "patient.resistance"),
        ("base = 'adult'\n[ventilation]\nipap_mbar = 3\n", "ventilation.ipap_mbar"),
        ("[patient]\nresistance = 5\ncompliance = 0.01\n", "missing table [ventilation]"),
        ("base = 'grandad'\n", "unknown scenario 'grandad'"),
        ("base = 'adult'\npatient = 3\n", "expected a table"),
        ("base = 'adult'\nts = 'fast'\n", ":ts"),
        ("this is not toml", "not valid TOML"),
    ],
)
def test_bad_toml_scenarios_name_the_file_and_the_field(tmp_path, text, fragment):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        get_scenario(path)
    assert fragment in str(info.value)
    assert str(path) in str(info.value)


def test_a_missing_toml_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        get_scenario(str(tmp_path / "nowhere.toml"))


# -- overrides ---------------------------------------------------------------------------------


def test_overrides_from_the_command_line_are_typed_and_validated():
    s = with_overrides(
        get_scenario("adult"),
        parse_overrides(
            ["patient.resistance=20", "hose.delay_samples = 7", "leak.kind=linear", "ts=0.001"]
        ),
    )
    assert s.patient.resistance == 20.0 and isinstance(s.patient.resistance, float)
    assert s.hose.delay_samples == 7 and isinstance(s.hose.delay_samples, int)
    assert s.leak.kind == "linear"
    assert s.ts == 0.001 and s.samples_per_breath == 4000
    assert with_overrides(s, {"patient.resistance_2": "10", "patient.compliance_2": "0.01"})
    assert get_scenario("adult").patient.resistance == 5  # the original is untouched
    typed = with_overrides(get_scenario("adult"), {"leak.k": 0, "hose.delay_samples": 4})
    assert isinstance(typed.leak.k, float) and isinstance(typed.hose.delay_samples, int)


@pytest.mark.parametrize(
    "overrides, fragment",
    [
        ({"patient.resistence": "20"}, "unknown scenario key 'patient.resistence'"),
        ({"lung.resistance": "20"}, "unknown scenario key"),
        ({"patient.resistance": "twenty"}, "cannot read 'twenty'"),
        ({"hose.delay_samples": "2.5"}, "cannot read '2.5'"),
        ({"ventilation.ipap_mbar": "1"}, "not above PEEP"),
        ({"patient.compliance": "-1"}, "patient.compliance"),
    ],
)
def test_bad_overrides_are_config_errors(overrides, fragment):
    with pytest.raises(ConfigError, match=fragment.replace("(", r"\(")) as info:
        with_overrides(get_scenario("adult"), overrides)
    assert info.value.accepted or "out of range" not in str(info.value)


def test_parse_overrides_refuses_items_without_a_value():
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        parse_overrides(["patient.resistance"])


# -- hil scenarios -----------------------------------------------------------------------------


def test_hil_scenarios_json_lists_every_named_scenario(capsys):
    assert hil_main(["scenarios", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    rows = {row["name"]: row for row in data["scenarios"]}
    assert tuple(rows) == scenario_names()
    assert rows["pediatric"]["samples_per_breath"] == 1500
    assert rows["iso-16"]["expiratory_time_s"] == pytest.approx(0.8)
    assert rows["baby"]["compliance_l_per_mbar"] == 0.003
    assert "long-hose" in data["variants"]


def test_hil_scenarios_table_and_one_scenario_in_full(capsys):
    assert hil_main(["scenarios"]) == 0
    table = capsys.readouterr().out
    for name in scenario_names():
        assert name in table
    assert hil_main(["scenarios", "baby+no-leak", "--json"]) == 0
    full = json.loads(capsys.readouterr().out)
    assert full["name"] == "baby+no-leak"
    assert full["leak"]["k"] == 0.0
    assert full["derived"]["total_delay_samples"] == 12
    assert Scenario(
        name=full["name"],
        patient=Patient(**full["patient"]),
        ventilation=Ventilation(**full["ventilation"]),
        hose=Hose(**full["hose"]),
        leak=Leak(**full["leak"]),
        blower=BlowerModel(**full["blower"]),
        sensor=SensorModel(**full["sensor"]),
        ts=full["ts"],
    ) == get_scenario("baby+no-leak")
    assert hil_main(["scenarios", "adult"]) == 0
    assert "slew_rate_mbar_per_s" in capsys.readouterr().out


def test_hil_scenarios_unknown_name_exits_2(capsys):
    assert hil_main(["scenarios", "teenager"]) == 2
    assert "unknown scenario 'teenager'" in capsys.readouterr().err


# -- switching the leak kind -------------------------------------------------------------------


def test_switching_the_leak_kind_keeps_the_flow_at_20_mbar():
    base = get_scenario("pediatric")
    linear = with_overrides(base, {"leak.kind": "linear"}).leak
    # independently: the orifice law at 20 mbar, 0.1 * 20 / sqrt(20.5), divided by 20 mbar
    assert linear.kind == "linear"
    assert linear.k == pytest.approx(0.1 / math.sqrt(20.5), rel=1e-12)
    assert linear.flow(20.0) == pytest.approx(base.leak.flow(20.0), rel=1e-12)
    # the shipped variant was made the same way, to 2 digits
    assert linear.k == pytest.approx(get_scenario("pediatric+linear-leak").leak.k, abs=1e-4)
    back = with_overrides(with_overrides(base, {"leak.kind": "linear"}), {"leak.kind": "orifice"})
    assert back.leak.k == pytest.approx(base.leak.k, rel=1e-12)


def test_a_leak_coefficient_given_with_the_kind_is_kept():
    leak = with_overrides(get_scenario("pediatric"), {"leak.kind": "linear", "leak.k": "0.01"}).leak
    assert (leak.kind, leak.k) == ("linear", 0.01)
    same = with_overrides(get_scenario("pediatric"), {"leak.kind": "orifice"}).leak
    assert same == get_scenario("pediatric").leak


def test_a_switch_whose_coefficient_would_be_out_of_range_names_leak_k():
    strong = with_overrides(get_scenario("pediatric"), {"leak.kind": "linear", "leak.k": "1.5"})
    with pytest.raises(ConfigError) as info:
        with_overrides(strong, {"leak.kind": "orifice"})
    assert info.value.where == "leak.k" and "set leak.k with leak.kind" in info.value.accepted


@pytest.mark.parametrize("base", ['base = "pediatric"\n', ""])
def test_a_toml_leak_of_another_kind_converts_the_coefficient(tmp_path, base):
    body = (
        ""
        if base
        else (
            "[patient]\nresistance = 50.0\ncompliance = 0.01\n"
            "[ventilation]\nrate_per_min = 20\npeep_mbar = 5\nipap_mbar = 20\n"
            "inspiratory_time_s = 1\n"
        )
    )
    path = tmp_path / "linear.toml"
    path.write_text(f'{base}{body}[leak]\nkind = "linear"\n')
    leak = get_scenario(path).leak
    assert leak.kind == "linear" and leak.k == pytest.approx(0.1 / math.sqrt(20.5))


# -- files that are not TOML text --------------------------------------------------------------


def test_a_scenario_file_that_is_not_utf8_or_a_directory_is_a_config_error(tmp_path):
    latin = tmp_path / "latin.toml"
    latin.write_bytes('name = "Jürgen"\n'.encode("latin-1"))
    folder = tmp_path / "folder.toml"
    folder.mkdir()
    with pytest.raises(ConfigError, match="not UTF-8"):
        get_scenario(latin)
    with pytest.raises(ConfigError, match="is a directory"):
        get_scenario(str(folder))


# -- the [effort] table (issue 11) -------------------------------------------------------------


def test_an_effort_table_in_a_toml_scenario(tmp_path):
    path = write(
        tmp_path,
        """
        base = "pediatric"
        [effort]
        amplitude_mbar = 8
        rate_per_min = 25
        rate_cv = 0.2
        interval_distribution = "gamma"
        rise_shape = "linear"
        p_double = 0.05
        """,
    )
    s = get_scenario(path)
    assert s.effort == Effort(
        amplitude_mbar=8.0,
        rate_per_min=25.0,
        rate_cv=0.2,
        interval_distribution="gamma",
        rise_shape="linear",
        p_double=0.05,
    )
    assert s.effort.enabled
    assert dataclasses.replace(s, effort=Effort(), name="pediatric") == get_scenario("pediatric")
    assert not get_scenario("pediatric").effort.enabled  # absent: sedated


@pytest.mark.parametrize(
    "text, key",
    [
        ("base = 'adult'\n[effort]\namplitude = 5\n", "'amplitude'"),
        ("base = 'adult'\n[effort]\namplitude_mbar = 5\nrate_var = 0.1\n", "'rate_var'"),
    ],
)
def test_an_unknown_effort_key_names_the_key_and_the_file(tmp_path, text, key):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        get_scenario(path)
    assert key in str(info.value) and str(path) in str(info.value)
    assert "amplitude_mbar" in info.value.accepted and "rate_cv" in info.value.accepted


@pytest.mark.parametrize(
    "key, value, accepted",
    [
        ("amplitude_mbar", "16", "0 <= x <= 15 mbar"),
        ("amplitude_mbar", "-1", "0 <= x <= 15 mbar"),
        ("rate_per_min", "0.5", "1 <= x <= 150 1/min"),
        ("rate_cv", "0.6", "0 <= x <= 0.5"),
        ("amplitude_cv", "-0.1", "0 <= x <= 0.5"),
        ("rise_s", "0.0", "0.02 <= x <= 3 s"),
        ("hold_s", "4", "0 <= x <= 3 s"),
        ("release_s", "0.01", "0.02 <= x <= 3 s"),
        ("p_missed", "0.7", "0 <= x <= 0.5"),
        ("p_double", "1", "0 <= x <= 0.5"),
        ("double_delay_s", "0", "0.02 <= x <= 10 s"),
        ("first_onset_s", "-1", "0 <= x <= 3600 s"),
        ("rise_shape", "square", "half-sine, exponential, linear"),
        ("release_shape", "cosine", "half-sine, exponential, linear"),
        ("interval_distribution", "normal", "lognormal, gamma"),
        ("rate_per_min", "90", "rate < 85.7143 1/min"),  # 0.7 s of effort in 60/90 s
    ],
)
def test_an_out_of_range_effort_value_names_the_key_and_the_range(key, value, accepted):
    with pytest.raises(ConfigError) as info:
        with_overrides(get_scenario("adult"), {f"effort.{key}": value})
    assert info.value.where == f"effort.{key}"
    assert accepted in info.value.accepted


def test_an_out_of_range_effort_value_in_a_file_names_the_file_and_the_key(tmp_path):
    path = write(tmp_path, "base = 'baby'\n[effort]\namplitude_mbar = 20\n")
    with pytest.raises(ConfigError) as info:
        get_scenario(path)
    assert str(path) in str(info.value) and "effort.amplitude_mbar" in str(info.value)
    assert "0 <= x <= 15 mbar" in str(info.value)


def test_effort_set_keys_work_like_the_others(capsys):
    s = with_overrides(
        get_scenario("adult"),
        parse_overrides(
            ["effort.amplitude_mbar=10", "effort.rate_per_min=18", "effort.rate_cv=0.15"]
        ),
    )
    assert (s.effort.amplitude_mbar, s.effort.rate_per_min, s.effort.rate_cv) == (10.0, 18.0, 0.15)
    with pytest.raises(ConfigError, match=r"unknown scenario key 'effort\.amp'") as info:
        with_overrides(s, {"effort.amp": "3"})
    assert "effort.amplitude_mbar" in info.value.accepted
    # and on the command line: `hil scenarios NAME --json` shows it; a bad value exits 2
    assert hil_main(["scenarios", "adult-effort-10", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["effort"]["amplitude_mbar"] == 10.0
    code = hil_main(["run", "--rig", "direct", "--breaths", "1", "--no-record",
                     "--set", "effort.amplitude_mbar=99"])  # fmt: skip
    assert code == 2
    assert "effort.amplitude_mbar" in capsys.readouterr().err


def test_effort_scenario_names_load_with_variants_and_are_named_in_errors():
    assert get_scenario("adult-effort-5+long-hose").hose == Hose(1.6, 2.5, 8)
    assert get_scenario("adult-effort-5+long-hose").effort.amplitude_mbar == 5.0
    with pytest.raises(ConfigError) as info:
        get_scenario("adult-effort-7")
    assert "adult-effort-10" in info.value.accepted
    assert set(effort_scenario_names()).isdisjoint(scenario_names())


def test_hil_scenarios_lists_the_spontaneously_breathing_patients(capsys):
    assert hil_main(["scenarios", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["spontaneous"]
    assert [row["name"] for row in rows] == list(effort_scenario_names())
    baby = rows[-1]
    assert baby == {
        "name": "baby-effort-10",
        "effort_mbar": 10.0,
        "effort_rate_per_min": 36.0,
        "effort_rate_cv": 0.15,
        "set_rate_per_min": 30.0,
    }
    assert hil_main(["scenarios"]) == 0
    assert "pediatric-effort-10" in capsys.readouterr().out
