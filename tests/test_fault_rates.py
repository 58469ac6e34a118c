"""Rate changes of a fault schedule cut a run into segments at breath boundaries."""

from __future__ import annotations

import pytest

from drivers.errors import ConfigError
from virtual_bench.faults import (
    FaultSchedule,
    parse_fault_option,
    rate_segments,
    segment_start_samples,
)
from virtual_bench.scenarios import get_scenario


def _schedule(*options: str) -> FaultSchedule:
    return FaultSchedule(fault=tuple(parse_fault_option(o) for o in options))


def test_no_rate_change_is_one_segment():
    scenario = get_scenario("pediatric")
    (seg,) = rate_segments(_schedule("sensor_offset@1-2"), scenario, 8)
    assert (seg.first_breath, seg.n_breaths, seg.scenario) == (0, 8, scenario)


def test_a_change_in_breaths_is_at_that_breath_like_the_faults_benchmark():
    scenario = get_scenario("pediatric")  # 20 /min: 1500 samples of 2 ms per breath
    segs = rate_segments(_schedule("rate@6,rate_per_min=24"), scenario, 14)
    assert [(s.first_breath, s.n_breaths) for s in segs] == [(0, 6), (6, 8)]
    assert segs[1].scenario.ventilation.rate_per_min == 24
    assert [s.scenario.samples_per_breath for s in segs] == [1500, 1250]
    # the benchmark's own rule: b1 = round(t_rate / period_s), t_rate = 6 * period_s
    period_s = scenario.samples_per_breath * scenario.ts
    assert segs[1].first_breath == round(6 * period_s / period_s)
    assert segment_start_samples(segs) == [0, 6 * 1500]


def test_changes_in_seconds_follow_the_periods_of_the_run_as_it_is_then():
    scenario = get_scenario("pediatric")  # 3 s breaths
    # 12 s = breath 4 at 3 s; then 2.5 s breaths (24 /min): 12 + 2 * 2.5 = 17 s = breath 6
    segs = rate_segments(
        _schedule("rate@12s,rate_per_min=24", "rate@17s,rate_per_min=30"), scenario, 10
    )
    assert [(s.first_breath, s.n_breaths) for s in segs] == [(0, 4), (4, 2), (6, 4)]
    assert [s.scenario.ventilation.rate_per_min for s in segs] == [20, 24, 30]
    assert segment_start_samples(segs) == [0, 4 * 1500, 4 * 1500 + 2 * 1250]


@pytest.mark.parametrize(
    ("options", "fragment"),
    [
        (("rate@6.5,rate_per_min=24",), "not a breath boundary"),
        (("rate@13s,rate_per_min=24",), "not at a breath boundary"),
        (("rate@0,rate_per_min=24",), "the run's start"),
        (("rate@14,rate_per_min=24",), "never happens"),
        (("rate@3,rate_per_min=24", "rate@3,rate_per_min=30"), "change before it"),
        # pediatric's Ti is 1 s: at 70 /min the period (0.857 s) is shorter than Ti
        (("rate@3,rate_per_min=70",), "ventilation.inspiratory_time_s"),
    ],
)
def test_a_rate_change_that_cannot_happen_is_refused_by_name(options, fragment):
    scenario = get_scenario("pediatric")
    with pytest.raises(ConfigError) as info:
        rate_segments(_schedule(*options), scenario, 14)
    assert fragment in str(info.value)
    assert "--fault rate@" in str(info.value)
