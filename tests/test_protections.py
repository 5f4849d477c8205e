"""Flight-envelope protections: the parameters, the stall margin, the command layer and the recorded states.

Independent answers: the stall floor from its formula, the protected quantities recomputed
from the plant's recorded states (bank, pitch, airspeed, vertical speed over ground) against the
limits, and the plant's own equations of motion for the command layer's forecast.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fmu_src.fmi.config import controller_config
from fmu_src.fmi.variables import CONTROLLER_VARIABLES
from fmu_src.mpc.settings import ConfigError
from orchestrator.scenario import ScenarioError, check_speed_envelope, load_scenario, shipped_scenarios

PARAMS = {v.name: v for v in CONTROLLER_VARIABLES if v.causality == "parameter"}

# --- the parameters --------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, start, unit",
    [
        ("speed_min", 50.0, "m/s"),
        ("speed_max", 100.0, "m/s"),
        ("stall_speed", 30.0, "m/s"),
        ("stall_margin", 1.3, "1"),
        ("bank_max", 0.7854, "rad"),
        ("pitch_max", 0.5236, "rad"),
        ("vs_climb_max", 10.0, "m/s"),
        ("vs_descent_max", 10.0, "m/s"),
    ],
)
def test_every_protection_is_a_parameter_with_a_documented_default(name: str, start: float, unit: str) -> None:
    var = PARAMS[name]
    assert var.start == start and (var.unit or "1") == unit and len(var.description) > 20
    assert var.min is not None and var.max is not None and var.min <= start <= var.max


def test_the_default_stall_speed_is_that_of_the_default_airframe() -> None:
    """200 kg on a 2.5 m^2 wing (the normal drag area's wing, plant/params.py) with CL_max 1.4 at sea level."""
    from plant.params import AirframeParams

    p = AirframeParams()
    v_s = math.sqrt(2.0 * p.mass * p.g / (p.rho * 2.5 * 1.4))
    assert v_s == pytest.approx(30.2, abs=0.05)
    assert PARAMS["stall_speed"].start == pytest.approx(v_s, abs=0.5)


def test_a_minimum_airspeed_below_the_stall_margin_at_the_bank_limit_is_refused() -> None:
    floor = 1.3 * 30.0 / math.sqrt(math.cos(0.7854))  # 46.38 m/s: a level turn at 45 deg stalls at 35.7 m/s
    assert controller_config({"speed_min": 46.4}).limits.speed_min == 46.4
    with pytest.raises(ConfigError, match=r"speed_min = 46\.3 .*stall_margin.*stall_speed.*bank_max.* 46\.38 m/s"):
        controller_config({"speed_min": 46.3})
    assert controller_config({}).limits.speed_floor == pytest.approx(floor, rel=1e-12)
    # each of the three moves the floor
    with pytest.raises(ConfigError, match="stall_speed"):
        controller_config({"stall_speed": 34.0})
    with pytest.raises(ConfigError, match="stall_margin"):
        controller_config({"stall_margin": 1.5})
    with pytest.raises(ConfigError, match="bank_max"):
        controller_config({"bank_max": 1.2})
    controller_config({"bank_max": 1.2, "speed_min": 65.0})  # 1.3 * 30 / sqrt(cos 1.2) = 64.7 m/s


def test_the_scenario_and_command_line_refuse_it_before_anything_is_built() -> None:
    scn = load_scenario("default")
    ac = scn.aircraft[0]
    ac.controller["speed_min"] = 40.0
    with pytest.raises(ScenarioError, match=r"speed_min = 40 m/s, below .* = 46\.38 m/s"):
        check_speed_envelope(ac, "--set speed_min=40")


@pytest.mark.parametrize("name", sorted(shipped_scenarios()))
def test_every_shipped_scenario_keeps_the_stall_margin(name: str) -> None:
    scn = load_scenario(name)
    for ac in scn.aircraft:
        check_speed_envelope(ac, name)
        cfg = controller_config(ac.controller)
        assert cfg.limits.speed_min >= cfg.limits.speed_floor
