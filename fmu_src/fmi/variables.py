"""The declarative variable tables of the two FMUs: the one source of truth.

The pythonfmu slaves register their variables from these tables, the build step
completes ``modelDescription.xml`` (units, ranges, model structure) from them, and the
master and the tests find inputs, outputs and parameters here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from fmu_src.mpc.encounter import EncounterClass, OwnshipRole
from fmu_src.mpc.resolution import ResolutionKind
from fmu_src.mpc.settings import MAX_WAYPOINTS, PLAN_POINTS, WIND_MAX
from fmu_src.mpc.slots import COLUMN_RANGES, MAX_OBSTACLES, OBSTACLE_KINDS, SLOT_COLUMNS
from fmu_src.mpc.status import Status
from plant.dynamics import trim_input
from plant.params import AirframeParams
from plant.state import INPUTS, STATES

#: File in the controller FMU's ``resources/`` that ``build_fmu.py --nn`` writes and the
#: controller reads for ``prediction_model`` 1 and 2.
NN_WEIGHTS_RESOURCE = "nn_weights.npz"


@dataclass(frozen=True)
class FmuVar:
    """One FMU scalar variable.

    Attributes
    ----------
    name : str
        FMU variable name.
    causality : {"parameter", "input", "output"}
    variability : {"fixed", "tunable", "discrete", "continuous"}
    unit : str
        SI unit symbol, ``""`` for dimensionless.
    description : str
    start : float or int or bool
        Start value (defaults for parameters, initial values for inputs and outputs).
    type : {"Real", "Integer", "Boolean"}
    min, max : float, optional
        Allowed range; checked by the slave at initialisation for parameters.
    """

    name: str
    causality: str
    variability: str
    unit: str
    description: str
    start: float | int | bool
    type: str = "Real"
    min: float | None = None
    max: float | None = None


#: Range of weights and penalties without a natural upper bound.
_WEIGHT_MAX = 1e9


def _airframe_parameters(prefix: str) -> list[FmuVar]:
    """Airframe parameters, one per field of :class:`AirframeParams` (same defaults)."""
    out = []
    for f in fields(AirframeParams):
        lo, hi = f.metadata["range"]
        out.append(
            FmuVar(
                f"{prefix}{f.name}",
                "parameter",
                "fixed",
                f.metadata["unit"],
                f.metadata["doc"],
                f.default,
                min=lo,
                max=hi,
            )
        )
    return out


#: Default flight condition of both FMUs: trimmed, wings-level flight due north at
#: ``DEFAULT_SPEED`` m/s and ``DEFAULT_ALTITUDE`` m, so that an FMU simulated on its own
#: (``fmpy simulate``, no inputs connected) starts from, and is fed, a meaningful state.
DEFAULT_ALTITUDE = 1000.0
DEFAULT_SPEED = 75.0
#: Default mission: one waypoint ``DEFAULT_WAYPOINT_DISTANCE`` m due north at the same altitude.
DEFAULT_WAYPOINT_DISTANCE = 10000.0
#: The default state (NED position, body velocity, attitude, rates), by state name.
DEFAULT_STATE = {s.name: 0.0 for s in STATES} | {"p_n_z": -DEFAULT_ALTITUDE, "v_b_x": DEFAULT_SPEED}
#: The trim input of the default airframe at the default speed (holds level flight), by input name.
DEFAULT_INPUT = dict(zip((s.name for s in INPUTS), (float(u) for u in trim_input(AirframeParams(), DEFAULT_SPEED))))
_AIRFRAME = AirframeParams()
#: Physical range of every command: the default airframe's actuator limits, by input name.
INPUT_LIMITS = {s.name: (float(lo), float(hi)) for s, lo, hi in zip(INPUTS, _AIRFRAME.u_min, _AIRFRAME.u_max)}


def _state_vars(causality: str, variability: str) -> list[FmuVar]:
    return [
        FmuVar(s.name, causality, variability, s.unit, s.description, DEFAULT_STATE[s.name], min=s.min, max=s.max)
        for s in STATES
    ]


def _input_vars(causality: str, variability: str, prefix: str = "") -> list[FmuVar]:
    """The six inputs ``F_b``, ``M_b``: trim start values; as plant inputs they keep the signal's
    wide range (any force may be applied, the plant saturates it), as controller outputs the
    range is the airframe's actuator limits (what the controller can command)."""
    out = []
    for s in INPUTS:
        lo, hi = INPUT_LIMITS[s.name] if causality == "output" else (s.min, s.max)
        out.append(
            FmuVar(
                prefix + s.name, causality, variability, s.unit, s.description, DEFAULT_INPUT[s.name], min=lo, max=hi
            )
        )
    return out


# --- plant FMU ----------------------------------------------------------------------------

PLANT_INITIAL_STATE = [
    FmuVar(
        f"{s.name}_0",
        "parameter",
        "fixed",
        s.unit,
        f"initial {s.description}",
        DEFAULT_STATE[s.name],
        min=s.min,
        max=s.max,
    )
    for s in STATES
]

PLANT_VARIABLES: tuple[FmuVar, ...] = tuple(
    _airframe_parameters("")
    + PLANT_INITIAL_STATE
    + [
        FmuVar("wind_n_x", "parameter", "fixed", "m/s", "constant wind towards north, NED", 0.0),
        FmuVar("wind_n_y", "parameter", "fixed", "m/s", "constant wind towards east, NED", 0.0),
        FmuVar("wind_n_z", "parameter", "fixed", "m/s", "constant wind downwards, NED", 0.0),
        FmuVar(
            "turbulence",
            "parameter",
            "fixed",
            "",
            "Dryden turbulence (MIL-F-8785C) added to the wind: 0 none, 1 light, 2 moderate, 3 severe; "
            "scales from the initial height and airspeed",
            0,
            "Integer",
            0,
            3,
        ),
        FmuVar(
            "turbulence_seed",
            "parameter",
            "fixed",
            "",
            "seed of the turbulence's PCG64 random generator (same seed and step: the same gusts)",
            0,
            "Integer",
            0,
            2**31 - 1,
        ),
        FmuVar(
            "max_substep",
            "parameter",
            "fixed",
            "s",
            "largest RK4 sub-step inside a communication step",
            0.025,
            min=1e-5,
            max=1.0,
        ),
    ]
    + _input_vars("input", "continuous")
    + _state_vars("output", "continuous")
    + [
        FmuVar("v_n_x", "output", "continuous", "m/s", "velocity w.r.t. ground, north, NED", 0.0),
        FmuVar("v_n_y", "output", "continuous", "m/s", "velocity w.r.t. ground, east, NED", 0.0),
        FmuVar("v_n_z", "output", "continuous", "m/s", "velocity w.r.t. ground, down, NED", 0.0),
        FmuVar("airspeed", "output", "continuous", "m/s", "magnitude of the air-relative velocity", 0.0),
    ]
)

# --- controller FMU -----------------------------------------------------------------------

CONTROLLER_TUNING: list[FmuVar] = [
    FmuVar(
        "sample_period", "parameter", "fixed", "s", "MPC sample period; the first horizon step", 0.1, min=0.005, max=1.0
    ),
    FmuVar("horizon_steps", "parameter", "fixed", "", "number of prediction steps N", 30, "Integer", 2, 200),
    FmuVar(
        "lookahead",
        "parameter",
        "fixed",
        "s",
        "prediction horizon length (geometric grid when > N * sample_period)",
        24.0,
        min=0.01,
        max=300.0,
    ),
    FmuVar(
        "prediction_mode",
        "parameter",
        "fixed",
        "",
        "0: SDC frozen at x_k (paper), 1: SDC along the shifted previous plan (LTV)",
        1,
        "Integer",
        0,
        1,
    ),
    FmuVar(
        "prediction_model",
        "parameter",
        "fixed",
        "",
        "prediction model of the MPC: 0 SDC model; 1 neural network (full accelerations, exact kinematics); "
        "2 SDC model without drag plus neural-network residual. 1 and 2 need NN weights in the FMU resources",
        0,
        "Integer",
        0,
        2,
    ),
    FmuVar(
        "attitude_coupling",
        "parameter",
        "fixed",
        "",
        "1: the position rows also carry d(R_nb v_b)/dTheta along the plan, so the QP sees that a heading "
        "change moves the aircraft (turns by banking instead of slipping); 0: SDC block R_BI^T only",
        1,
        "Integer",
        0,
        1,
    ),
    FmuVar(
        "model_drag",
        "parameter",
        "fixed",
        "",
        "1: the SDC model includes the quadratic drag term in A22, 0: rigid body only",
        1,
        "Integer",
        0,
        1,
    ),
    FmuVar(
        "disturbance_gain",
        "parameter",
        "fixed",
        "",
        "gain of the additive-acceleration estimator (0 disables it)",
        0.2,
        min=0.0,
        max=1.0,
    ),
    FmuVar(
        "speed_cmd",
        "parameter",
        "tunable",
        "m/s",
        "commanded speed: airspeed (speed_mode 0) or ground speed (speed_mode 1)",
        75.0,
        min=1.0,
        max=400.0,
    ),
    FmuVar(
        "speed_mode",
        "parameter",
        "fixed",
        "",
        "0: speed_cmd is airspeed, from the wind inputs wind_n_*; 1: speed_cmd is ground speed",
        0,
        "Integer",
        0,
        1,
    ),
    FmuVar(
        "acceptance_radius",
        "parameter",
        "fixed",
        "m",
        "waypoint reached within this horizontal distance",
        150.0,
        min=1.0,
        max=1e5,
    ),
    FmuVar(
        "los_distance",
        "parameter",
        "fixed",
        "m",
        "line-of-sight look-ahead distance of the path guidance",
        800.0,
        min=1.0,
        max=1e5,
    ),
    FmuVar(
        "bank_max",
        "parameter",
        "fixed",
        "rad",
        "largest |bank| (protection); the guidance turns below it",
        0.7854,
        min=0.05,
        max=1.4,
    ),
    FmuVar("pitch_max", "parameter", "fixed", "rad", "largest |pitch| (protection)", 0.5236, min=0.05, max=1.4),
    FmuVar(
        "climb_angle_max",
        "parameter",
        "fixed",
        "rad",
        "largest flight-path angle of the guidance",
        0.0873,
        min=0.005,
        max=0.8,
    ),
    FmuVar(
        "speed_min",
        "parameter",
        "fixed",
        "m/s",
        "minimum airspeed (protection, whatever speed_mode); at least stall_margin times the stall speed "
        "at the bank limit, stall_speed / sqrt(cos bank_max)",
        50.0,
        min=0.0,
        max=400.0,
    ),
    FmuVar(
        "speed_max",
        "parameter",
        "fixed",
        "m/s",
        "maximum airspeed (protection, whatever speed_mode)",
        100.0,
        min=1.0,
        max=500.0,
    ),
    FmuVar(
        "stall_speed",
        "parameter",
        "fixed",
        "m/s",
        "stall speed of the airframe in level flight (1 g), declared: the plant has no stall model "
        "(default: 200 kg on a 2.5 m2 wing with CL_max 1.4 at sea level, 30.2 m/s)",
        30.0,
        min=0.0,
        max=400.0,
    ),
    FmuVar(
        "stall_margin",
        "parameter",
        "fixed",
        "",
        "speed_min must be at least stall_margin times the stall speed at the bank limit",
        1.3,
        min=1.0,
        max=3.0,
    ),
    FmuVar(
        "vs_climb_max",
        "parameter",
        "fixed",
        "m/s",
        "largest climb rate (protection), vertical speed over ground -v_n_z",
        10.0,
        min=0.1,
        max=100.0,
    ),
    FmuVar(
        "vs_descent_max",
        "parameter",
        "fixed",
        "m/s",
        "largest descent rate (protection), vertical speed over ground v_n_z",
        10.0,
        min=0.1,
        max=100.0,
    ),
    FmuVar("w_speed", "parameter", "fixed", "", "state weight on body-x speed error, per (m/s)^2 s", 1.0, min=0.0),
    FmuVar("w_sideslip", "parameter", "fixed", "", "state weight on body-y velocity, per (m/s)^2 s", 4.0, min=0.0),
    FmuVar("w_heave", "parameter", "fixed", "", "state weight on body-z velocity, per (m/s)^2 s", 0.2, min=0.0),
    FmuVar("w_altitude", "parameter", "fixed", "", "state weight on altitude error, per m^2 s", 0.01, min=0.0),
    FmuVar("w_heading", "parameter", "fixed", "", "state weight on heading error, per rad^2 s", 200.0, min=0.0),
    FmuVar("w_attitude", "parameter", "fixed", "", "state weight on roll/pitch error, per rad^2 s", 20.0, min=0.0),
    FmuVar("w_rate", "parameter", "fixed", "", "state weight on body-rate error, per (rad/s)^2 s", 5.0, min=0.0),
    FmuVar("w_input", "parameter", "fixed", "", "weight on inputs normalised by their range, per s", 10.0, min=0.0),
    FmuVar("qp_max_iter", "parameter", "fixed", "", "OSQP iteration limit per sample", 400, "Integer", 10, 100000),
    FmuVar(
        "avoidance_enabled",
        "parameter",
        "fixed",
        "",
        "1: keep-out constraints from the obstacle slots, 0: ignore them",
        1,
        "Integer",
        0,
        1,
    ),
    FmuVar(
        "safety_distance",
        "parameter",
        "fixed",
        "m",
        "horizontal separation to keep from every obstacle surface / aircraft: the keep-out "
        "cylinder's radius beyond the object's (default: DO-365's NMAC radius, 500 ft)",
        152.4,
        min=0.0,
        max=1e4,
    ),
    FmuVar(
        "safety_height",
        "parameter",
        "fixed",
        "m",
        "vertical separation to keep from an aircraft, intruder or sphere obstacle: the keep-out "
        "cylinder's half-height beyond the object's radius (at least 30.48 m, DO-365's NMAC; "
        "default: the horizontal default)",
        152.4,
        min=0.0,
        max=1e4,
    ),
    FmuVar(
        "safety_margin",
        "parameter",
        "fixed",
        "m",
        "extra buffer on the keep-out constraints (they hold at nodes only)",
        15.0,
        min=0.0,
        max=1e4,
    ),
    FmuVar(
        "w_avoid_slack",
        "parameter",
        "fixed",
        "",
        "L1 penalty per metre of keep-out violation (exact penalty)",
        1e3,
        min=1.0,
    ),
    FmuVar(
        "right_of_way_band",
        "parameter",
        "fixed",
        "",
        "near-symmetric encounters (|lateral offset| below this "
        "fraction of the keep-out radius) are resolved by passing right of the obstacle",
        0.3,
        min=0.0,
        max=1.0,
    ),
    FmuVar(
        "daa_enabled",
        "parameter",
        "fixed",
        "",
        "1: remain well clear of moving traffic (the resolution layer above the MPC), 0: the keep-out only",
        1,
        "Integer",
        0,
        1,
    ),
    FmuVar(
        "daa_dmod", "parameter", "fixed", "m", "well clear: horizontal distance threshold DMOD (DO-365)", 1219.2,
        min=0.0, max=1e5,
    ),
    FmuVar(
        "daa_hmd", "parameter", "fixed", "m", "well clear: horizontal miss distance threshold HMD* (DO-365)", 1219.2,
        min=0.0, max=1e5,
    ),
    FmuVar(
        "daa_tau_mod", "parameter", "fixed", "s", "well clear: modified tau threshold (DO-365)", 35.0,
        min=0.0, max=600.0,
    ),
    FmuVar(
        "daa_z_thr", "parameter", "fixed", "m", "well clear: vertical threshold ZTHR (DO-365)", 137.16,
        min=0.0, max=1e4,
    ),
    FmuVar(
        "daa_look_ahead", "parameter", "fixed", "s", "horizon of the conflict test and the manoeuvre bands", 90.0,
        min=1.0, max=600.0,
    ),
]

MISSION: list[FmuVar] = [
    FmuVar(
        "wp_count",
        "parameter",
        "fixed",
        "",
        f"number of waypoints used (at most {MAX_WAYPOINTS})",
        1,
        "Integer",
        0,
        MAX_WAYPOINTS,
    )
]
for _i in range(MAX_WAYPOINTS):
    _first = _i == 0  # the default mission: waypoint 0 due north, the others unused
    MISSION += [
        FmuVar(
            f"wp{_i:02d}_n_x",
            "parameter",
            "fixed",
            "m",
            f"waypoint {_i} north, NED",
            DEFAULT_WAYPOINT_DISTANCE if _first else 0.0,
        ),
        FmuVar(f"wp{_i:02d}_n_y", "parameter", "fixed", "m", f"waypoint {_i} east, NED", 0.0),
        FmuVar(
            f"wp{_i:02d}_n_z",
            "parameter",
            "fixed",
            "m",
            f"waypoint {_i} down, NED (altitude = -z)",
            -DEFAULT_ALTITUDE if _first else 0.0,
        ),
        FmuVar(
            f"wp{_i:02d}_fly_over",
            "parameter",
            "fixed",
            "",
            f"waypoint {_i}: 1 flown over, 0 flown by with turn anticipation (the last waypoint is always flown over)",
            0,
            "Integer",
            0,
            1,
        ),
    ]

#: FMU entry of each slot column (:data:`fmu_src.mpc.slots.SLOT_COLUMNS`): variability, unit,
#: description (``{i}`` is the slot) and type; the Real columns take their range from the layout.
_SLOT_ENTRIES = {
    "active": ("discrete", "", "slot {i} is in use", "Boolean"),
    "kind": ("discrete", "", "slot {i} kind: " + "; ".join(f"{k}: {v}" for k, v in OBSTACLE_KINDS.items()), "Integer"),
    "p_n_x": ("continuous", "m", "slot {i} centre north, NED", "Real"),
    "p_n_y": ("continuous", "m", "slot {i} centre east, NED", "Real"),
    "p_n_z": ("continuous", "m", "slot {i} centre down, NED (unused for a cylinder)", "Real"),
    "v_n_x": ("continuous", "m/s", "slot {i} velocity north, NED", "Real"),
    "v_n_y": ("continuous", "m/s", "slot {i} velocity east, NED", "Real"),
    "v_n_z": ("continuous", "m/s", "slot {i} velocity down, NED", "Real"),
    "radius": ("discrete", "m", "slot {i} radius (0 for an aircraft)", "Real"),
}
assert tuple(_SLOT_ENTRIES) == SLOT_COLUMNS


def _slot_var(i: int, column: str) -> FmuVar:
    """The FMU input of one column of slot ``i``."""
    variability, unit, description, vtype = _SLOT_ENTRIES[column]
    name, text = f"obs{i}_{column}", description.format(i=i)
    if vtype == "Boolean":
        return FmuVar(name, "input", variability, unit, text, False, "Boolean")
    if vtype == "Integer":
        return FmuVar(name, "input", variability, unit, text, 0, "Integer", min(OBSTACLE_KINDS), max(OBSTACLE_KINDS))
    lo, hi = COLUMN_RANGES[column]
    return FmuVar(name, "input", variability, unit, text, 0.0, min=lo, max=hi)


OBSTACLE_INPUTS: list[FmuVar] = [_slot_var(i, c) for i in range(MAX_OBSTACLES) for c in SLOT_COLUMNS]

CONTROLLER_OUTPUTS: list[FmuVar] = _input_vars("output", "discrete") + [
    FmuVar(
        "status",
        "output",
        "discrete",
        "",
        "; ".join(f"{s.value}: {s.description}" for s in Status),
        int(Status.NO_SAMPLE),
        "Integer",
        int(min(Status)),
        int(max(Status)),
    ),
    FmuVar("qp_iterations", "output", "discrete", "", "OSQP iterations of the last sample", 0, "Integer", 0),
    FmuVar("qp_solve_time", "output", "discrete", "s", "OSQP's own solve time of the last sample", 0.0, min=0.0),
    FmuVar("step_time", "output", "discrete", "s", "wall time of the last controller sample", 0.0, min=0.0),
    FmuVar("wp_index", "output", "discrete", "", "index of the active waypoint", 0, "Integer", 0, MAX_WAYPOINTS),
    FmuVar("mission_complete", "output", "discrete", "", "all waypoints reached or passed", False, "Boolean"),
    FmuVar("cross_track_error", "output", "discrete", "m", "signed horizontal distance right of the active leg", 0.0),
    FmuVar("heading_ref", "output", "discrete", "rad", "heading commanded by the guidance", 0.0),
    FmuVar("altitude_ref", "output", "discrete", "m", "altitude commanded by the guidance", 0.0),
    FmuVar(
        "min_predicted_separation",
        "output",
        "discrete",
        "m",
        "smallest predicted distance to an active slot's surface over the horizon (1e9 if none)",
        1e9,
    ),
    FmuVar(
        "critical_slot",
        "output",
        "discrete",
        "",
        "slot of the smallest predicted separation, -1 if none",
        -1,
        "Integer",
        -1,
        MAX_OBSTACLES - 1,
    ),
    FmuVar("avoidance_active", "output", "discrete", "", "a keep-out constraint shapes the plan", False, "Boolean"),
    FmuVar(
        "daa_conflict", "output", "discrete", "", "the mission's path loses well clear within the look-ahead",
        False, "Boolean",
    ),
    FmuVar(
        "daa_time_to_lowc", "output", "discrete", "s",
        "time to the loss of well clear on the mission's path (the look-ahead if none)", 0.0, min=0.0,
    ),
    FmuVar(
        "daa_kind", "output", "discrete", "",
        "resolution flown: " + "; ".join(f"{k.value}: {k.name.lower()}" for k in ResolutionKind),
        0, "Integer", min(ResolutionKind), max(ResolutionKind),
    ),
    FmuVar(
        "encounter_class", "output", "discrete", "",
        "the critical intruder's geometry: " + "; ".join(f"{k.value}: {k.name.lower()}" for k in EncounterClass),
        0, "Integer", min(EncounterClass), max(EncounterClass),
    ),
    FmuVar(
        "ownship_role", "output", "discrete", "",
        "our role under the rules of the air: " + "; ".join(f"{k.value}: {k.name.lower()}" for k in OwnshipRole),
        0, "Integer", min(OwnshipRole), max(OwnshipRole),
    ),
]
for _j in range(PLAN_POINTS):
    CONTROLLER_OUTPUTS += [
        FmuVar(
            f"plan{_j:02d}_n_{a}",
            "output",
            "discrete",
            "m",
            f"predicted position {_j} of the MPC plan, {axis}, NED",
            0.0,
        )
        for a, axis in zip("xyz", ("north", "east", "down"))
    ]

#: The wind the controller is given, NED (the direction the air moves to), m/s: the master feeds
#: the plant's wind (plus a scenario's estimate error); a host without a wind estimate leaves 0.
WIND_INPUTS: list[FmuVar] = [
    FmuVar(f"wind_n_{a}", "input", "continuous", "m/s", f"wind estimate, {d}, NED", 0.0, min=-WIND_MAX, max=WIND_MAX)
    for a, d in zip("xyz", ("north", "east", "down"))
]

CONTROLLER_VARIABLES: tuple[FmuVar, ...] = tuple(
    _airframe_parameters("")
    + CONTROLLER_TUNING
    + MISSION
    + _state_vars("input", "continuous")
    + OBSTACLE_INPUTS
    + WIND_INPUTS
    + CONTROLLER_OUTPUTS
)


#: Unit of a dimensionless Real (FMI 2.0: a unit with all base-unit exponents 0). Integer and
#: Boolean variables have no unit in FMI 2.0 and keep ``""``.
DIMENSIONLESS = "1"

#: Range given to a parameter or input whose table entry leaves a side open, by unit.
#: Weights and penalties (dimensionless) are non-negative.
_DEFAULT_RANGE = {
    "m": (-1e7, 1e7),
    "m/s": (-1e4, 1e4),
    "rad": (-2 * math.pi, 2 * math.pi),
    "rad/s": (-100.0, 100.0),
    "N": (-1e8, 1e8),
    "N.m": (-1e8, 1e8),
    "s": (0.0, 1e6),
    DIMENSIONLESS: (0.0, _WEIGHT_MAX),
    "": (0.0, _WEIGHT_MAX),
}


def _with_ranges(table: tuple[FmuVar, ...]) -> tuple[FmuVar, ...]:
    """Every Real or Integer parameter and input with both ``min`` and ``max`` (FMI ranges), and
    every dimensionless Real with the unit ``"1"``."""
    out = []
    for v in table:
        if v.type == "Real" and v.unit == "":
            v = replace(v, unit=DIMENSIONLESS)
        if v.causality in ("parameter", "input") and v.type != "Boolean" and (v.min is None or v.max is None):
            lo, hi = _DEFAULT_RANGE[v.unit]
            v = replace(v, min=lo if v.min is None else v.min, max=hi if v.max is None else v.max)
        out.append(v)
    return tuple(out)


CONTROLLER_VARIABLES = _with_ranges(CONTROLLER_VARIABLES)
PLANT_VARIABLES = _with_ranges(PLANT_VARIABLES)


def by_causality(table: tuple[FmuVar, ...], causality: str) -> list[FmuVar]:
    """Variables of one causality, in table order."""
    return [v for v in table if v.causality == causality]


def defaults(table: tuple[FmuVar, ...]) -> dict[str, float | int | bool]:
    """Start values of the parameters of a table, by name."""
    return {v.name: v.start for v in table if v.causality == "parameter"}


def value_problem(var: FmuVar, value: object, exact_type: bool = True) -> str | None:
    """What is wrong with one value of a variable, or None: the one check of a value against its table entry.

    Parameters
    ----------
    var : FmuVar
    value : object
        The value (a Python bool, int or float).
    exact_type : bool
        True: an Integer variable takes an ``int`` only (FMU states, the FMI setters). False:
        also an integral ``float`` (a scenario file or the command line gives floats).

    Returns
    -------
    str or None
        What is allowed, as the end of a message (``"outside the allowed range [0.001, 1e+06]"``,
        ``"must be finite, ..."``, ``"must be an Integer"``); the caller names the variable and
        the value. Parameters must be finite and within ``[min, max]``; inputs and outputs only
        of the right type (an input holds whatever the host set, the controller handles a
        non-finite or out-of-envelope one; outputs are recomputed).
    """
    if var.type == "Boolean":
        return None if isinstance(value, bool) else "must be a Boolean (true or false)"
    if isinstance(value, bool) or not isinstance(value, int | float):
        return f"must be {'an Integer' if var.type == 'Integer' else 'a Real'}"
    if var.type == "Integer" and not isinstance(value, int):
        if exact_type:
            return "must be an Integer"
        if math.isfinite(value) and value != int(value):
            return "must be an integer"
    if var.causality != "parameter":
        return None
    lo = "-inf" if var.min is None else f"{var.min:g}"
    hi = "inf" if var.max is None else f"{var.max:g}"
    try:
        finite = math.isfinite(value)
    except OverflowError:  # an int beyond the float range
        finite = False
    if not finite:
        return f"must be finite, allowed range [{lo}, {hi}]"
    if (var.min is not None and value < var.min) or (var.max is not None and value > var.max):
        return f"outside the allowed range [{lo}, {hi}]"
    return None


def value_problems(table: tuple[FmuVar, ...], values: dict, causalities: tuple[str, ...] = ("parameter",)) -> list[str]:
    """Problems of the values of some variables of a table (:func:`value_problem`), one message each.

    The slaves use it for their parameters at initialisation and for every value of a restored
    FMU state.

    Parameters
    ----------
    table : tuple of FmuVar
    values : dict
        Values by variable name; a missing name is a problem.
    causalities : tuple of str
        The variables checked.

    Returns
    -------
    list of str
        One message per bad value, naming the variable, its value and what is allowed.
    """
    problems = []
    for v in table:
        if v.causality not in causalities:
            continue
        if v.name not in values:
            problems.append(f"{v.causality} {v.name}: missing")
            continue
        problem = value_problem(v, values[v.name])
        if problem is not None:
            problems.append(f"{v.causality} {shown_value(v, values[v.name])}: {problem}")
    return problems


def shown_value(var: FmuVar, value: object) -> str:
    """``name = value unit`` for a message; the unit only with a number of a Real variable (not ``"1"``)."""
    number = isinstance(value, int | float) and not isinstance(value, bool)
    unit = f" {var.unit}" if number and var.type == "Real" and var.unit and var.unit != DIMENSIONLESS else ""
    return f"{var.name} = {value!r}{unit}"
