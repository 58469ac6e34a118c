"""The two-step design and its file: round trip, and every way a file can be refused."""

import json

import numpy as np
import pytest

from rc import (
    FORMAT_VERSION,
    DesignFileError,
    RCParameterError,
    RepetitiveController,
    design_rc,
    load_design,
    save_design,
)
from rc.design import _checksum
from rc.linear import complementary_sensitivity, exact_frf

TS = 0.002
FREQ = np.arange(0.5, 250.0, 0.5)


def plant(tau_lung, gain, delay=12):
    p1, p2 = np.exp(-TS / tau_lung), np.exp(-TS / 0.005)
    return np.concatenate([np.zeros(delay), [gain * (1 - p1) * (1 - p2)]]), np.convolve(
        [1, -p1], [1, -p2]
    )


def frfs(noise=0.0):
    rng = np.random.default_rng(0)
    out = []
    for i, (tau, gain) in enumerate([(0.02, 0.8), (0.04, 0.6), (0.015, 0.9)]):
        f = exact_frf(*complementary_sensitivity(*plant(tau, gain)), FREQ, TS, f"patient{i}")
        resp = f.response + noise * (rng.normal(size=FREQ.size) + 1j * rng.normal(size=FREQ.size))
        out.append(type(f)(FREQ, resp, np.full(FREQ.size, 2 * noise**2), TS, f.label, 5.0 + i))
    return out


@pytest.fixture(scope="module")
def design():
    return design_rc(frfs(noise=2e-4))


def test_round_trip_is_exact(design, tmp_path):
    path = save_design(design, tmp_path / "design.json")
    loaded = load_design(path)
    assert loaded == design
    assert loaded.frfs[1].operating_point == 6.0 and loaded.frfs[1].label == "patient1"
    np.testing.assert_array_equal(loaded.frfs[2].response, design.frfs[2].response)
    # saving the loaded design gives the same bytes
    assert save_design(loaded, tmp_path / "again.json").read_text() == path.read_text()
    # and it runs
    ctl = RepetitiveController(loaded, 1500)
    assert np.isfinite(ctl.step(5.0, 0.0))


def test_file_is_human_readable_and_complete(design, tmp_path):
    doc = json.loads(save_design(design, tmp_path / "d.json").read_text())
    assert doc["format"] == "ventilator-rc-design" and doc["format_version"] == FORMAT_VERSION
    assert doc["summary"]["stable"] is True
    assert [w["label"] for w in doc["summary"]["worst_per_frf"]] == [
        "patient0",
        "patient1",
        "patient2",
    ]
    d = doc["design"]
    assert d["delay"] == 12 and d["cutoff_hz"] == 23.0 and len(d["q_taps"]) == 51
    assert set(d["versions"]) == {"numpy", "scipy", "rc"}
    assert set(d["frfs"][0]["response"]) == {"real", "imag"}
    assert set(d["fit_errors"]) == {"0-5 Hz", "5-15 Hz", "15-30 Hz", "30-60 Hz"}


def rewrite(path, edit):
    doc = json.loads(path.read_text())
    edit(doc)
    body = {k: v for k, v in doc.items() if k != "checksum"}
    doc["checksum"] = _checksum(body)  # a consistent file, so the field check is what refuses it
    path.write_text(json.dumps(doc))


def test_other_format_version_is_refused(design, tmp_path):
    path = save_design(design, tmp_path / "d.json")
    rewrite(path, lambda d: d.update(format_version=FORMAT_VERSION + 1))
    with pytest.raises(DesignFileError) as info:
        load_design(path)
    assert info.value.field == "format_version" and info.value.value == FORMAT_VERSION + 1
    assert str(path) in str(info.value) and str(FORMAT_VERSION) in info.value.accepted
    assert isinstance(info.value, RCParameterError)


def test_hand_edited_or_damaged_file_is_refused(design, tmp_path):
    path = save_design(design, tmp_path / "d.json")
    path.write_text(path.read_text().replace('"cutoff_hz": 23.0', '"cutoff_hz": 40.0'))
    with pytest.raises(DesignFileError) as info:
        load_design(path)
    assert info.value.field == "checksum" and "modified" in str(info.value)
    path.write_text(save_design(design, tmp_path / "x.json").read_text()[:-200])  # truncated
    with pytest.raises(DesignFileError) as info:
        load_design(path)
    assert info.value.field == "<json>" and str(path) in str(info.value)
    with pytest.raises(DesignFileError) as info:
        load_design(tmp_path / "missing.json")
    assert info.value.field == "<file>"


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda d: d["design"].pop("q_taps"), "design.q_taps"),
        (lambda d: d["design"]["model"].pop("a"), "design.model.a"),
        (lambda d: d["design"].update(preview="13"), "design.preview"),
        (lambda d: d["design"]["frfs"][1].update(variance=[1.0]), "design.frfs[1].variance"),
        (lambda d: d["design"].update(q_taps=[0.1, 0.5, 0.4]), "design.q_taps"),
        (lambda d: d["design"]["frfs"][0]["response"].pop("imag"), "design.frfs[0].response.imag"),
    ],
)
def test_missing_or_malformed_fields_are_named(design, tmp_path, edit, field):
    path = save_design(design, tmp_path / "d.json")
    rewrite(path, edit)
    with pytest.raises(DesignFileError) as info:
        load_design(path)
    assert info.value.field == field, str(info.value)
    assert str(path) in str(info.value)


def test_design_options_estimate_and_auto(design):
    auto = design_rc(frfs(noise=2e-4), delay="estimate", cutoff_hz="auto", margin=0.9)
    assert abs(auto.delay - 12) <= 1
    assert auto.meets_margin and auto.worst.max_value < 0.9
    assert auto.cutoff_hz > 10.0
    with pytest.raises(RCParameterError) as info:
        design_rc(frfs(), cutoff_hz="high")
    assert info.value.field == "cutoff_hz"
    with pytest.raises(RCParameterError) as info:
        design_rc([])
    assert info.value.field == "frfs"


def test_design_reports_which_frf_breaks_the_condition():
    # noisy FRFs: above ~60 Hz |T| is below the noise, the fit's inverse is large there and the
    # measured noise times |L| breaks the condition at high frequency
    # (the paper's unweighted fit and hard ZPETC split; the weighted fit leaves them out)
    bad = design_rc(frfs(noise=1e-3), weighted_fit=False, zpetc_rule="split")
    assert not bad.stable
    assert "VIOLATED" in bad.stability_report() and bad.worst.label in bad.stability_report()
    assert bad.worst.at_hz > 23.0
    # where it fails, the FRF is at its noise floor: flagged as a margin judged on noise
    assert bad.worst.judged_on_noise and "judged on noise" in bad.stability_report()
    assert design_rc(frfs(noise=1e-3)).stable
