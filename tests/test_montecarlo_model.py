"""The Monte Carlo encounter model: sampler determinism and distributions, the CPA construction, the statistics.

No FMU is flown here (see ``test_montecarlo_batch.py``); every check has an independent answer:
SciPy's distributions (KS tests with fixed seeds), the raw PCG64 stream, the DAA definitions of
:mod:`fmu_src.mpc.well_clear` and a brute-force search for the closest approach, SciPy's exact
binomial interval, and a simulated coverage of the risk-ratio interval.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib

import numpy as np
import pytest
from scipy import stats

from fmu_src.mpc import well_clear as wc
from orchestrator.montecarlo.construct import (
    GeometryError,
    encounter_scenario,
    ownship_start,
    ownship_velocity,
    participant_start,
    participant_velocity,
    scenario_data,
    scenario_toml,
    toml_text,
    wind_ned,
)
from orchestrator.montecarlo.distributions import Integer, ModelError, Normal, Uniform
from orchestrator.montecarlo.model import DEFAULT_MODEL, GEOMETRY_CLASSES, load_model, parse_model
from orchestrator.montecarlo.sampler import PARTICIPANT_FIELDS, sample_encounter
from orchestrator.montecarlo.stats import clopper_pearson, risk_ratio
from orchestrator.scenario import parse_scenario


def test_encounter_depends_only_on_seed_and_index_in_any_order_and_process() -> None:
    forward = [sample_encounter(DEFAULT_MODEL, 11, i) for i in range(40)]
    backward = [sample_encounter(DEFAULT_MODEL, 11, i) for i in reversed(range(40))][::-1]
    assert forward == backward
    assert sample_encounter(DEFAULT_MODEL, 12, 5) != forward[5]  # the seed matters
    # Another interpreter (another "worker") draws the same encounters, here only every fifth.
    code = (
        "import json; from orchestrator.montecarlo.model import DEFAULT_MODEL; "
        "from orchestrator.montecarlo.sampler import sample_encounter; "
        "print(json.dumps([sample_encounter(DEFAULT_MODEL, 11, i).to_dict() for i in range(35, -1, -5)]))"
    )
    other = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert other == [json.loads(json.dumps(forward[i].to_dict())) for i in range(35, -1, -5)]  # floats exact


def test_fields_are_the_inverse_cdf_of_the_documented_uniform_stream() -> None:
    # Independent of the sampler's code: the raw PCG64 stream of SeedSequence([seed, index, j]) and SciPy's ppf.
    enc = sample_encounter(DEFAULT_MODEL, 4, 9)
    p = enc.participants[0]
    u = np.random.Generator(np.random.PCG64(np.random.SeedSequence([4, 9, 0]))).random(len(PARTICIPANT_FIELDS))
    f = dict(zip(PARTICIPANT_FIELDS, u))
    assert p.horizontal_miss == pytest.approx(stats.uniform(-500, 1000).ppf(f["horizontal_miss"]), abs=1e-9)
    assert p.vertical_miss == pytest.approx(stats.uniform(-100, 200).ppf(f["vertical_miss"]), abs=1e-9)
    assert p.time_to_cpa == pytest.approx(stats.uniform(30, 20).ppf(f["time_to_cpa"]), abs=1e-9)


@pytest.mark.parametrize(
    ("dist", "reference"),
    [
        (Uniform(30.0, 50.0), stats.uniform(30.0, 20.0)),
        (Normal(0.0, 1.5, -5.0, 5.0), stats.truncnorm(-5.0 / 1.5, 5.0 / 1.5, loc=0.0, scale=1.5)),
        (Normal(2.0, 1.0, 1.0, 10.0), stats.truncnorm(-1.0, 8.0, loc=2.0, scale=1.0)),
    ],
)
def test_continuous_distributions_pass_a_ks_test(dist, reference) -> None:
    u = np.random.default_rng(2024).random(4000)
    x = np.array([dist.value(v) for v in u])
    assert stats.kstest(x, reference.cdf).pvalue > 0.01


def test_symmetric_and_integer_distributions() -> None:
    u = np.random.default_rng(7).random(6000)
    x = np.array([Uniform(20.0, 160.0, symmetric=True).value(v) for v in u])
    assert stats.kstest(np.abs(x), stats.uniform(20.0, 140.0).cdf).pvalue > 0.01
    assert stats.binomtest(int(np.sum(x > 0)), len(x), 0.5).pvalue > 0.01
    k = np.array([Integer(2, 4).value(v) for v in u])
    counts = np.bincount(k, minlength=5)[2:]
    assert stats.chisquare(counts).pvalue > 0.01 and set(k) == {2, 3, 4}


def test_sampled_classes_and_misses_follow_the_model() -> None:
    encs = [sample_encounter(DEFAULT_MODEL, 3, i) for i in range(3000)]
    counts = np.array([sum(e.geometry_class == c for e in encs) for c in GEOMETRY_CLASSES])
    expected = np.array(DEFAULT_MODEL.geometry_class.probabilities()) * len(encs)
    assert stats.chisquare(counts, expected).pvalue > 0.01
    hmd = [e.participants[0].horizontal_miss for e in encs]
    assert stats.kstest(hmd, stats.uniform(-500, 1000).cdf).pvalue > 0.01
    vertical = [e.participants[0] for e in encs if e.geometry_class == "vertical"]
    assert all(
        p.vertical_rate == pytest.approx((p.vertical_miss - p.relative_altitude) / p.time_to_cpa) for p in vertical
    )


def _straight_line_cpa(enc, p, brute: bool) -> tuple[float, float, float]:
    """Horizontal CPA time, miss and the vertical separation there, by fmu_src's DAA functions and by brute force."""
    s0 = participant_start(enc, p) - ownship_start()
    v = participant_velocity(enc, p) - ownship_velocity(enc)
    t = float(wc.time_to_horizontal_cpa(s0, v))
    hmd = float(wc.horizontal_miss_distance(s0, v))
    if brute:
        grid = np.linspace(0.0, 2 * p.time_to_cpa, 20_001)
        rel = s0[None, :] + grid[:, None] * v[None, :]
        k = int(np.argmin(np.hypot(rel[:, 0], rel[:, 1])))
        assert t == pytest.approx(grid[k], abs=5e-3)
        assert hmd == pytest.approx(float(np.hypot(*rel[k, :2])), abs=1.0)
    dz = -(s0[2] + t * v[2])  # altitude of the intruder above the ownship
    return t, hmd, dz


def test_unequipped_cpa_from_straight_lines_is_the_sampled_miss_and_time() -> None:
    seen = set()
    for i in range(200):
        enc = sample_encounter(DEFAULT_MODEL, 5, i)
        for p in enc.participants:
            if p.kind == "obstacle":
                # The tower's surface is |miss| from the ownship's straight path, abeam it at t_c.
                c = participant_start(enc, p)
                own = ownship_start() + ownship_velocity(enc) * p.time_to_cpa
                assert abs(c[1]) - p.radius == pytest.approx(abs(p.horizontal_miss), abs=1e-9)
                assert c[0] == pytest.approx(own[0]) and c[2] == 0.0
                continue
            t, hmd, dz = _straight_line_cpa(enc, p, brute=i < 40)
            assert t == pytest.approx(p.time_to_cpa, abs=1e-9)
            assert hmd == pytest.approx(abs(p.horizontal_miss), abs=1e-6)
            assert dz == pytest.approx(p.vertical_miss, abs=1e-9)
            seen.add(p.subclass)
    assert seen >= {"head_on", "crossing", "overtaking", "overtaken", "vertical"}


def test_ground_speed_follows_the_wind_triangle() -> None:
    enc = sample_encounter(parse_model({"wind_speed": 12.0, "wind_from_deg": 90.0}), 1, 0)  # from the east
    np.testing.assert_allclose(wind_ned(enc), [0.0, -12.0, 0.0], atol=1e-12)
    v = ownship_velocity(enc)  # northbound: the crosswind costs sqrt(75^2 - 12^2)
    assert v[0] == pytest.approx(math.sqrt(75.0**2 - 12.0**2)) and v[1] == 0.0


def test_scenario_file_reads_back_to_the_same_scenario() -> None:
    for i in range(60):
        enc = sample_encounter(DEFAULT_MODEL, 8, i)
        data = scenario_data(enc)
        assert tomllib.loads(toml_text(data)) == data
        text = scenario_toml(enc)
        a, b = encounter_scenario(enc), parse_scenario(tomllib.loads(text), "<file>")
        assert (a.aircraft, a.objects, a.simulation) == (b.aircraft, b.objects, b.simulation)


def test_manoeuvring_intruder_is_an_aircraft_that_turns_at_the_sampled_time() -> None:
    model = parse_model({"manoeuvre_probability": 1.0, "geometry_class": "crossing"})
    enc = sample_encounter(model, 2, 0)
    p = enc.participants[0]
    assert p.manoeuvre and 0.3 * p.time_to_cpa <= p.manoeuvre_time <= 0.9 * p.time_to_cpa
    scn = encounter_scenario(enc)
    intruder = scn.aircraft[1]
    assert not intruder.avoid and intruder.fly_over[0]
    turn_at = participant_start(enc, p) + participant_velocity(enc, p) * p.manoeuvre_time
    np.testing.assert_allclose(intruder.waypoints_ned[0], turn_at, atol=1e-9)
    leg = np.subtract(intruder.waypoints_ned[1], intruder.waypoints_ned[0])
    assert math.atan2(leg[1], leg[0]) == pytest.approx(math.remainder(p.bearing + p.manoeuvre_turn, 2 * math.pi))


def test_model_file_overrides_and_clear_errors(tmp_path) -> None:
    f = tmp_path / "m.toml"
    f.write_text(
        'time_to_cpa = { distribution = "uniform", low = 20.0, high = 25.0 }\n[bearing_deg]\nhead_on = 180.0\n'
    )
    m = load_model(f)
    assert m.time_to_cpa == Uniform(20.0, 25.0) and m.bearing_deg["head_on"].value(0.3) == 180.0
    assert m.horizontal_miss == DEFAULT_MODEL.horizontal_miss  # untouched fields keep their default
    assert parse_model(json.loads(json.dumps(m.to_toml()))) == m  # the stored form reloads to the same model
    bad = [
        ({"time_to_cpa": {"distribution": "uniform", "low": 20.0}}, "'time_to_cpa'.high is missing"),
        (
            {"time_to_cpa": {"distribution": "uniform", "low": 1.0, "high": 3.0}},
            "'time_to_cpa'.low = 1.0: must be within [5, 600]",
        ),
        ({"tme_to_cpa": 3.0}, "field 'tme_to_cpa': unknown field"),
        (
            {"vertical_rate": {"distribution": "normal", "mean": 0.0, "std": -1.0}},
            "'vertical_rate'.std = -1.0: must be > 0",
        ),
        ({"geometry_class": "loop"}, "field 'geometry_class'.options = ['loop']: must be distinct names among"),
        ({"bearing_deg": {"sideways": 90.0}}, "field 'bearing_deg.sideways': unknown class"),
        ({"uav_count": 2.5}, "field 'uav_count' = 2.5: must be an integer"),
        ({"wind_speed": {"distribution": "gamma"}}, "'wind_speed'.distribution = 'gamma': must be one of"),
        ({"manoeuvre_probability": {"distribution": "uniform", "low": 0.0, "high": 1.0}}, "must be a number"),
    ]
    for data, message in bad:
        with pytest.raises(ModelError) as exc:
            parse_model(data, "m.toml")
        assert message in str(exc.value) and "m.toml" in str(exc.value), (data, str(exc.value))
    f.write_text("time_to_cpa = [")
    with pytest.raises(ModelError, match="not valid TOML"):
        load_model(f)


def test_equal_velocities_have_no_cpa_and_say_so() -> None:
    model = parse_model(
        {"geometry_class": "overtaking", "intruder_speed": {"overtaking": 75.0}, "bearing_deg": {"overtaking": 0.0},
         "wind_speed": 0.0}
    )  # fmt: skip
    with pytest.raises(GeometryError, match="relative speed 0.00 m/s"):
        encounter_scenario(sample_encounter(model, 1, 0))


def test_a_draw_without_a_cpa_is_drawn_again_from_its_own_stream() -> None:
    # Encounter 563 of seed 1: its first intruder (vertical class) was drawn on the ownship's course at
    # 75.6 m/s, 0.87 m/s of horizontal closure in the wind: no CPA. It is drawn again from [1, 563, 0, 1].
    enc = sample_encounter(DEFAULT_MODEL, 1, 563)
    raw = np.random.Generator(np.random.PCG64(np.random.SeedSequence([1, 563, 0]))).random(len(PARTICIPANT_FIELDS))
    again = np.random.Generator(np.random.PCG64(np.random.SeedSequence([1, 563, 0, 1]))).random(len(PARTICIPANT_FIELDS))
    p = enc.participants[0]
    assert p.subclass == "vertical"
    assert p.time_to_cpa == pytest.approx(stats.uniform(30, 20).ppf(again[PARTICIPANT_FIELDS.index("time_to_cpa")]))
    assert p.time_to_cpa != pytest.approx(stats.uniform(30, 20).ppf(raw[PARTICIPANT_FIELDS.index("time_to_cpa")]))
    u = (participant_velocity(enc, p) - ownship_velocity(enc))[:2]
    assert np.hypot(*u) >= 1.0
    encounter_scenario(enc)  # flyable now
    # the other participants keep their first draw: every field from [1, 563, j]
    for j in (1, 2):
        u = np.random.Generator(np.random.PCG64(np.random.SeedSequence([1, 563, j]))).random(len(PARTICIPANT_FIELDS))
        want = stats.uniform(-500, 1000).ppf(u[PARTICIPANT_FIELDS.index("horizontal_miss")])
        assert enc.participants[j].horizontal_miss == pytest.approx(want, abs=1e-9)
    # and over 1,000 encounters every moving participant has a CPA
    for i in range(1000):
        e = sample_encounter(DEFAULT_MODEL, 1, i)
        for q in e.participants:
            if q.kind != "obstacle":
                assert np.hypot(*(participant_velocity(e, q) - ownship_velocity(e))[:2]) >= 1.0, (i, q)


def test_clopper_pearson_matches_scipy_exact_interval() -> None:
    for x, n in [(0, 10), (1, 10), (3, 100), (50, 100), (100, 100), (7, 2000)]:
        ci = stats.binomtest(x, n).proportion_ci(confidence_level=0.95, method="exact")
        assert clopper_pearson(x, n) == pytest.approx((ci.low, ci.high), abs=1e-12)


def test_risk_ratio_hand_case_and_zero_events() -> None:
    rr = risk_ratio(2, 2000, 180, 2000)
    assert rr.ratio == pytest.approx((2 / 2000) / (180 / 2000))
    l1, u1 = stats.binomtest(2, 2000).proportion_ci(0.975, "exact")
    l0, u0 = stats.binomtest(180, 2000).proportion_ci(0.975, "exact")
    assert rr.ci == pytest.approx((l1 / u0, u1 / l0), rel=1e-12)
    assert rr.ci[0] < rr.ratio < rr.ci[1]
    zero = risk_ratio(0, 500, 40, 500)
    assert zero.ratio == 0.0 and zero.ci[0] == 0.0 and 0.0 < zero.ci[1] < 0.2
    assert risk_ratio(3, 500, 0, 500).ratio is None and math.isinf(risk_ratio(3, 500, 0, 500).ci[1])


def test_risk_ratio_interval_covers_the_true_ratio_at_least_95_percent() -> None:
    # Paired, positively correlated outcomes as in a batch: an equipped event mostly where the unequipped one was.
    rng = np.random.default_rng(99)
    n, p0, keep = 400, 0.1, 0.2  # true ratio = keep
    hits = 0
    trials = 600
    for _ in range(trials):
        x0 = rng.random(n) < p0
        x1 = x0 & (rng.random(n) < keep)
        rr = risk_ratio(int(x1.sum()), n, int(x0.sum()), n)
        hits += rr.ci[0] <= keep <= rr.ci[1]
    assert hits / trials >= 0.95


def test_the_run_aggregates_count_only_the_pairs_of_an_equipped_aircraft() -> None:
    """Two intruders that meet (a manoeuvring intruder is an aircraft declared ``avoid = false``) are the same in
    both runs and nobody's to resolve: their NMAC is no NMAC of the equipped aircraft (all eight of the 2,000-pair
    run's equipped NMACs and losses of separation were such pairs). Every pair stays in ``pairs_json``."""
    from orchestrator.montecarlo.rows import metric_columns

    def pair(a, b, avoiding, sep, nmac, los, wc_s):
        return {"a": a, "b": b, "avoiding": avoiding, "min_separation": sep, "nmac": nmac,
                "loss_of_separation": los, "time_well_clear_violated": wc_s, "min_tau_mod": 5.0,
                "horizontal_miss_distance": sep}  # fmt: skip

    pairs = [pair("own", "intruder1", True, 1200.0, False, False, 0.0),
             pair("own", "intruder2", True, 900.0, False, False, 3.0),
             pair("intruder2", "intruder1", False, 15.9, True, True, 40.0)]  # fmt: skip
    m = {"pairs": pairs, "wall_time": 1.0, "real_time_factor": 50.0,
         "aircraft": {"own": {"speed_cmd": 75.0, "airspeed_max_dev_percent": None}}}  # fmt: skip
    own_p = np.array([[0.0, 0.0, -1000.0], [75.0, 0.0, -1000.0]])
    row = metric_columns(m, own_p)
    assert (row["nmac"], row["loss_of_separation"], row["nmac_pairs"], row["los_pairs"]) == (False, False, 0, 0)
    assert row["min_separation"] == 900.0 and row["worst_b"] == "intruder2"
    assert row["loss_of_well_clear"] and row["lowc_pairs"] == 1 and row["time_well_clear_violated"] == 3.0
    assert len(json.loads(row["pairs_json"])) == 3
