"""Seeded glitch fuzzing of the controller in closed loop, and its long form as a script.

The aircraft (the Python plant, :class:`plant.integrators.RigidBodyPlant`) flies a long
mission under the controller, either the library (:class:`fmu_src.mpc.controller.MpcController`)
or the controller FMU through the fmpy master's :class:`orchestrator.master.FmuComponent`.
Every so often the controller's inputs are corrupted for a burst of 1 to 10 samples (up to
1 s at the default 0.1 s): non-finite or huge values, out-of-range and extreme in-range
states (phi = pi, theta = +-pi/2, a 10 rad/s roll rate, jumps of position and velocity), and
broken obstacle slots (a radius of 1e7 m around the aircraft, NaN or 1e300 fields, unknown
kinds). Meanwhile intruders come head-on, so that the avoidance is busy too. After each
burst the inputs are clean again, and the number of clean samples until the controller
reports status 0 ("solved") is the recovery time.

``tests/test_recovery_fuzz.py`` runs the short form; the long form is::

    python tests/glitch_fuzz.py --steps 100000 [--seed 1] [--fmu PATH [--fmu-steps N] [--no-library]]

which flies the library controller, and with ``--fmu`` the controller FMU (pythonfmu or native)
through fmpy, and prints the counts and the recovery-time distributions as one table.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

if __package__ in (None, "") and str(Path(__file__).resolve().parent.parent) not in sys.path:
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fmu_src.fmi.config import build_controller, controller_config  # noqa: E402
from fmu_src.fmi.variables import CONTROLLER_VARIABLES, MAX_OBSTACLES, by_causality  # noqa: E402
from fmu_src.mpc.avoidance import N_OBS_FIELDS  # noqa: E402
from fmu_src.mpc.gate import measurement_problem  # noqa: E402
from fmu_src.mpc.slots import COLUMN_RANGES, OBSTACLE_KINDS  # noqa: E402
from fmu_src.mpc.status import Status, status_label  # noqa: E402
from plant.dynamics import rotation_nb  # noqa: E402
from plant.integrators import RigidBodyPlant  # noqa: E402
from plant.params import AirframeParams  # noqa: E402
from plant.state import EUL, INPUT_NAMES, N_X, POS, STATE_NAMES, STATES, VEL  # noqa: E402

TS = 0.1  #: s, sample period and communication step
ALT = 1000.0  #: m
SPEED = 75.0  #: m/s
#: An 8 km square; after it the aircraft flies on along the last leg.
SQUARE = [(8000.0, 0.0), (8000.0, 8000.0), (0.0, 8000.0), (0.0, 0.0)]
MAX_BURST = 10  #: samples (1 s)
RECOVERY_LIMIT = 10  #: clean samples (1 s) within which status 0 must be back
#: After a plausible burst (a phantom obstacle, reachable states) the aircraft may really have
#: manoeuvred hard: it is back in its envelope within this many clean samples (its last entry, if it
#: left the envelope again), and from then on status 0 is back within RECOVERY_LIMIT. 5 s: up to 1 s
#: of wrong commands at full authority, then the recovery funnel's slowest rates (0.2 rad/s in bank,
#: 0.1 rad/s in pitch) close a 45 deg bank or 23 deg pitch excursion in 4 s; measured at most 1.8 s
#: on 27 library seeds (README, Reliability).
PLAUSIBLE_ENVELOPE_LIMIT = 50
#: Clean samples waited for a recovery before the burst is counted as not recovered (30 s).
WAIT_LIMIT = 300
INTRUDER_PERIOD = 60.0  #: s between head-on intruders
INTRUDER_RANGE = 7000.0  #: m, where an intruder starts, ahead on the current heading
SAFETY = 150.0  #: m

_OBS_COLUMNS = ("active", "kind", "p_n_x", "p_n_y", "p_n_z", "v_n_x", "v_n_y", "v_n_z", "radius")
_OBS_NAMES = [f"obs{i}_{c}" for i in range(MAX_OBSTACLES) for c in _OBS_COLUMNS]


def mission_parameters(origin: np.ndarray) -> dict:
    """Controller parameters of the square mission starting at ``origin`` (NED, m)."""
    v: dict = {"wp_count": len(SQUARE)}
    for i, (n, e) in enumerate(SQUARE):
        v[f"wp{i:02d}_n_x"] = float(origin[0] + n)
        v[f"wp{i:02d}_n_y"] = float(origin[1] + e)
        v[f"wp{i:02d}_n_z"] = -ALT
    return v


# --- glitches ---------------------------------------------------------------------------------

_BAD_VALUES = (math.nan, math.inf, -math.inf, 1e300, -1e300)


def draw_glitch(rng: np.random.Generator) -> Callable[[np.ndarray, np.ndarray], str]:
    """A corruption of one sample: a function ``(x (12,), obs (8, 9)) -> description`` that edits in place.

    Its attribute ``phantom`` is True for plausible but false obstacle data (an intruder that
    appears 50 m away, a no-fly sphere of 1 to 10,000 km around the aircraft), which the
    controller must avoid like the real thing; all others are corrupt or out-of-envelope data.
    """
    kind = int(rng.integers(0, 9))
    i = int(rng.integers(0, N_X))
    if kind == 0:  # non-finite or huge state component
        val = float(rng.choice(_BAD_VALUES))

        def g(x, obs):
            x[i] = val
            return f"{STATE_NAMES[i]}={val:g}"
    elif kind == 1:  # beyond the declared range
        s = STATES[i]
        val = float(s.max + (1.0 + abs(s.max)) * rng.uniform(0.01, 10.0)) * float(rng.choice([-1.0, 1.0]))

        def g(x, obs):
            x[i] = val
            return f"{STATE_NAMES[i]}={val:g}"
    elif kind == 2:  # extreme values inside the declared range
        name, val = [
            ("phi", math.pi),
            ("phi", -math.pi),
            ("theta", math.pi / 2),
            ("theta", -math.pi / 2),
            ("omega_b_x", 10.0),
            ("omega_b_y", -10.0),
            ("omega_b_z", 10.0),
            ("omega_b_x", 100.0),
            ("v_b_x", 0.0),
            ("v_b_x", 400.0),
            ("v_b_z", -200.0),
            ("psi", 2 * math.pi - 0.1),
        ][int(rng.integers(0, 12))]
        j = STATE_NAMES.index(name)

        def g(x, obs):
            x[j] = val
            return f"{name}={val:g}"
    elif kind == 3:  # uniform anywhere in the declared range, several components
        idx = rng.choice(N_X, size=int(rng.integers(1, 5)), replace=False)
        lo = np.array([STATES[k].min for k in idx])
        hi = np.array([STATES[k].max for k in idx])
        vals = rng.uniform(lo, hi)

        def g(x, obs):
            x[idx] = vals
            return "uniform " + ",".join(STATE_NAMES[k] for k in idx)
    elif kind == 4:  # a position or velocity jump
        d = rng.normal(size=3)
        d *= float(10.0 ** rng.uniform(2, 5)) / np.linalg.norm(d)
        sl = POS if rng.random() < 0.5 else VEL
        if sl == VEL:
            d *= 1e-2

        def g(x, obs):
            x[sl] += d
            return f"jump {'p' if sl == POS else 'v'} {np.linalg.norm(d):.3g}"
    elif kind == 5:  # a huge sphere around the aircraft in a free slot
        slot = int(rng.integers(0, MAX_OBSTACLES))
        radius = float(10.0 ** rng.uniform(3, 7))

        def g(x, obs):
            obs[slot] = [1, 0, x[0], x[1], x[2], 0, 0, 0, radius]
            return f"slot {slot} radius {radius:.3g}"
    elif kind == 6:  # corrupt fields of a slot
        slot = int(rng.integers(0, MAX_OBSTACLES))
        col = int(rng.integers(1, N_OBS_FIELDS))
        val = float(rng.choice(_BAD_VALUES + (7.0, -3.0)))

        def g(x, obs):
            obs[slot, 0] = 1.0
            obs[slot, col] = val
            return f"slot {slot} {_OBS_COLUMNS[col]}={val:g}"
    elif kind == 7:  # an intruder appears right next to the aircraft at a wild velocity
        slot = int(rng.integers(0, MAX_OBSTACLES))
        v = rng.normal(size=3) * float(10.0 ** rng.uniform(1, 4))

        def g(x, obs):
            obs[slot] = [1, 0, x[0] + 50.0, x[1], x[2], *v, 0.0]
            return f"slot {slot} close intruder v {np.linalg.norm(v):.3g}"
    else:  # everything at once

        def g(x, obs):
            x[:] = math.nan
            obs[:, :] = math.nan
            return "all NaN"

    g.phantom = kind in (5, 7)
    return g


# --- drivers -------------------------------------------------------------------------------------


class LibraryDriver:
    """The controller library, called directly."""

    name = "library"

    def __init__(self, params: dict) -> None:
        self.ctrl = build_controller(params)
        self.u_trim = self.ctrl.trim_output().u

    def step(self, t: float, x: np.ndarray, obs: np.ndarray) -> tuple[np.ndarray, int, dict]:
        r = self.ctrl.step(t, x, obs)
        return r.u, r.status, {"min_predicted_separation": r.min_predicted_separation}

    def close(self) -> None:
        pass


class FmuDriver:
    """The controller FMU, through the fmpy master's component wrapper."""

    name = "fmu"

    def __init__(self, fmu_path: Path, params: dict, instance: str = "fuzz") -> None:
        from orchestrator.master import FmuComponent

        self.comp = FmuComponent(Path(fmu_path), instance, params, CONTROLLER_VARIABLES)
        self.inputs = list(STATE_NAMES) + _OBS_NAMES
        self.outputs = self.comp.outputs
        self._i_u = [self.outputs.index(n) for n in INPUT_NAMES]
        self._i_status = self.outputs.index("status")
        out = self.comp.get_outputs(0.0)
        self.u_trim = out[self._i_u]
        self.initial_status = int(out[self._i_status])

    def step(self, t: float, x: np.ndarray, obs: np.ndarray) -> tuple[np.ndarray, int, dict]:
        obs = obs.copy()
        # FMI Integer and Boolean inputs cannot carry NaN or inf: the nearest a host can send.
        kind = obs[:, 1]
        obs[:, 1] = np.where(np.isfinite(kind), np.clip(kind, -(2**31), 2**31 - 1), -(2**31))
        obs[:, 0] = np.where(np.isnan(obs[:, 0]), 1.0, obs[:, 0])
        self.comp.set_inputs(self.inputs, np.concatenate([x, obs.ravel()]), t)
        self.comp.do_step(t, TS)
        out = self.comp.get_outputs(t + TS)
        return out[self._i_u], int(out[self._i_status]), dict(zip(self.outputs, out.tolist()))

    def close(self) -> None:
        self.comp.close()


# --- the fuzzed flight ---------------------------------------------------------------------------------


@dataclass
class FuzzReport:
    """What a fuzzed flight measured.

    Every burst is one of two classes (:func:`burst_class`):

    * **named** (the bursts issue 11 names): at least one sample non-finite, outside the declared
      ranges (state or slot), or in range but unreachable from the sample before it with the
      airframe's own authority (:func:`reachable`); and no phantom obstacle;
    * **plausible**: a phantom obstacle (an intruder 50 m away, a no-fly sphere around the
      aircraft: valid slot data no gate can tell from the real thing), or state values the
      airframe could have reached (into and out of the burst).

    Attributes
    ----------
    steps : int
        Controller samples flown.
    bursts : int
        Glitch bursts injected.
    glitched_samples : int
        Samples with corrupted inputs.
    recovery : list of int
        For each named burst, clean samples until status 0 (``WAIT_LIMIT + 1`` if not within it).
    usable : list of int
        For the same bursts, clean samples until a usable solve (status 0 or 1).
    reasons : dict
        Named bursts by their first reason: ``"non-finite or out of range"``, ``"corrupt slot"``,
        ``"unreachable"``.
    plausible : list of tuple of int
        For each plausible burst, clean samples until: a usable solve, status 0, the true aircraft
        back in the envelope (:func:`in_envelope`; its last entry before status 0 there, if it left
        the envelope again), and status 0 counted from then, that sample being 1
        (``WAIT_LIMIT + 1`` for what did not happen).
    status_counts : dict
        Status -> samples.
    bad_outputs : list of str
        Outputs that were non-finite or outside their declared range (should stay empty).
    min_separation : float
        Smallest true distance to an intruder, m.
    speed_range : tuple of float
        Smallest and largest true ground speed, m/s.
    max_altitude_error : float
        Largest |altitude - 1000 m|, m.
    seconds : float
        Wall time.
    examples : list of str
        Descriptions of the bursts that broke their class's bound (at most 20).
    seeds : str
        The seeds flown, as text (set by :func:`fuzz_steps`).
    """

    steps: int = 0
    bursts: int = 0
    glitched_samples: int = 0
    recovery: list[int] = field(default_factory=list)
    usable: list[int] = field(default_factory=list)
    reasons: dict = field(default_factory=dict)
    plausible: list[tuple[int, int, int, int]] = field(default_factory=list)
    status_counts: dict = field(default_factory=dict)
    bad_outputs: list[str] = field(default_factory=list)
    min_separation: float = math.inf
    speed_range: tuple[float, float] = (math.inf, -math.inf)
    max_altitude_error: float = 0.0
    seconds: float = 0.0
    examples: list[str] = field(default_factory=list)
    seeds: str = ""

    def merge(self, other: FuzzReport) -> None:
        """Add another flight's counts to this one."""
        self.steps += other.steps
        self.bursts += other.bursts
        self.glitched_samples += other.glitched_samples
        self.recovery += other.recovery
        self.usable += other.usable
        for k, n in other.reasons.items():
            self.reasons[k] = self.reasons.get(k, 0) + n
        self.plausible += other.plausible
        for k, n in other.status_counts.items():
            self.status_counts[k] = self.status_counts.get(k, 0) + n
        self.bad_outputs += other.bad_outputs
        self.min_separation = min(self.min_separation, other.min_separation)
        lo, hi = self.speed_range
        self.speed_range = (min(lo, other.speed_range[0]), max(hi, other.speed_range[1]))
        self.max_altitude_error = max(self.max_altitude_error, other.max_altitude_error)
        self.seconds += other.seconds
        self.examples += other.examples[: max(0, 20 - len(self.examples))]


def _output_ranges() -> dict[str, tuple[float, float]]:
    """Declared (min, max) of the controller outputs, by name (open sides are infinite)."""
    out = {}
    for v in by_causality(CONTROLLER_VARIABLES, "output"):
        lo = -math.inf if v.min is None else float(v.min)
        hi = math.inf if v.max is None else float(v.max)
        out[v.name] = (lo, hi)
    return out


# --- the classes of bursts ------------------------------------------------------------------------


def reachable(prev: np.ndarray, x: np.ndarray, dt: float, airframe: AirframeParams) -> bool:
    """Whether the state ``x`` (12,) can follow ``prev`` (12,) after ``dt`` s with the airframe's own authority.

    Written here from the rigid-body equations, apart from the controller's gate (which allows
    twice the authority and floors for noise, :mod:`fmu_src.mpc.gate`): with the largest force
    ``F`` of the limits, the drag ``D`` at the speed reachable and gravity, ``|dv_n| <= a dt`` and
    ``|p - p_prev - v_n,prev dt| <= a dt^2 / 2`` with ``a = (F + D) / m + g``; per body axis
    ``|d omega_i| <= (M_i + |J_j - J_k| w^2) / J_i dt`` with ``w`` the largest reachable rate; the
    rotation angle between the attitudes at most ``max(|omega_prev|, |omega|) dt + alpha dt^2 / 2``.
    """
    a = airframe
    f_max = float(np.max(np.abs(np.concatenate([a.u_min[:3], a.u_max[:3]]))))
    J = np.array([a.J_xx, a.J_yy, a.J_zz])
    m_max = np.maximum(np.abs(a.u_min[3:]), np.abs(a.u_max[3:]))
    R0, R1 = rotation_nb(*prev[EUL]), rotation_nb(*x[EUL])
    v0, v1 = R0 @ prev[VEL], R1 @ x[VEL]
    a0 = f_max / a.mass + a.g
    speed = float(np.linalg.norm(v0)) + a0 * dt
    acc = (f_max + 0.5 * a.rho * max(a.CdA_x, a.CdA_y, a.CdA_z) * speed**2) / a.mass + a.g
    if np.linalg.norm(v1 - v0) > acc * dt or np.linalg.norm(x[POS] - prev[POS] - v0 * dt) > 0.5 * acc * dt**2:
        return False
    w = float(np.linalg.norm(prev[9:12])) + float(np.max(m_max / J)) * dt
    alpha = (m_max + np.abs(J[[1, 2, 0]] - J[[2, 0, 1]]) * w * w) / J
    if np.any(np.abs(x[9:12] - prev[9:12]) > alpha * dt):
        return False
    angle = math.acos(min(1.0, max(-1.0, 0.5 * (float(np.trace(R0.T @ R1)) - 1.0))))
    w_ends = max(float(np.linalg.norm(prev[9:12])), float(np.linalg.norm(x[9:12])))
    return angle <= w_ends * dt + 0.5 * float(np.linalg.norm(alpha)) * dt**2


def _slot_valid(row: np.ndarray) -> bool:
    """Whether an obstacle slot row (9,) is within its declared values (active 0/1, a known kind, ranges)."""
    if not np.all(np.isfinite(row)) or row[0] not in (0.0, 1.0) or int(row[1]) != row[1]:
        return False
    if int(row[1]) not in OBSTACLE_KINDS:
        return False
    return all(lo <= row[2 + i] <= hi for i, (lo, hi) in enumerate(COLUMN_RANGES.values()))


def sample_class(
    x_true: np.ndarray,
    x_meas: np.ndarray,
    obs_true: np.ndarray,
    obs: np.ndarray,
    last: tuple[float, np.ndarray] | None,
    t: float,
    airframe: AirframeParams,
) -> str:
    """The class of one glitched sample: ``"non-finite or out of range"``, ``"unreachable"`` (from the
    last usable measurement ``last = (t, x)``), ``"corrupt slot"``, ``"phantom"`` or ``"plausible"``."""
    with np.errstate(invalid="ignore"):
        state_changed = not np.array_equal(x_true, x_meas)
    reason = "plausible"
    if state_changed:
        if measurement_problem(x_meas) is not None:
            return "non-finite or out of range"
        if last is not None and not reachable(last[1], x_meas, t - last[0], airframe):
            return "unreachable"
    for i in range(obs.shape[0]):
        if not np.array_equal(obs[i], obs_true[i], equal_nan=True):
            if not _slot_valid(obs[i]):
                return "corrupt slot"
            reason = "phantom"
    return reason


def burst_class(sample_classes: list[str]) -> str:
    """``"plausible"`` if the burst holds a phantom obstacle or only plausible samples, else its first named reason."""
    if "phantom" in sample_classes or all(c == "plausible" for c in sample_classes):
        return "plausible"
    return next(c for c in sample_classes if c not in ("phantom", "plausible"))


def in_envelope(x: np.ndarray, limits) -> bool:
    """Whether the true state ``x`` (12,) is within the protections' envelope (``fmu_src.mpc.settings.Limits``):
    body-x speed (the airspeed in calm air), bank, pitch and vertical speed."""
    v_n = rotation_nb(*x[EUL]) @ x[VEL]
    return bool(
        limits.speed_min <= x[3] <= limits.speed_max
        and abs(x[6]) <= limits.bank_max
        and abs(x[7]) <= limits.pitch_max
        and -limits.vs_climb_max <= -v_n[2] <= limits.vs_descent_max
    )


def fly(
    make_driver: Callable[[dict], LibraryDriver | FmuDriver],
    n_bursts: int,
    seed: int,
    progress: Callable[[int], None] | None = None,
) -> FuzzReport:
    """Fly the square mission with ``n_bursts`` glitch bursts; seeded and deterministic.

    A burst starts only in normal operation (status 0 on the last sample and the aircraft in its
    envelope), a few samples after the previous one was over: a burst that hit a controller still
    recovering from the last one would be a longer burst than the issue's.

    Parameters
    ----------
    make_driver : callable
        ``params -> driver`` (see :class:`LibraryDriver`, :class:`FmuDriver`).
    n_bursts : int
    seed : int
    progress : callable, optional
        Called with the number of bursts done.
    """
    rng = np.random.default_rng(seed)
    airframe = AirframeParams()
    x0 = np.zeros(N_X)
    x0[2], x0[3] = -ALT, SPEED
    x0[8] = float(rng.uniform(-math.pi, math.pi))
    plant = RigidBodyPlant(airframe, x0)
    params = mission_parameters(np.zeros(3))
    limits = controller_config(params).limits
    driver = make_driver(params)
    ranges = _output_ranges()
    rep = FuzzReport()
    t0 = time.perf_counter()
    intruder_p = intruder_v = None
    next_intruder = float(rng.uniform(5.0, 20.0))
    k = 0
    speeds = []
    # Warm up with clean samples, then alternate: burst, clean until recovered, a gap.
    clean_until = int(rng.integers(20, 40))
    burst: list[Callable] = []
    classes: list[str] = []
    since_burst = None  # clean samples since the last burst, None when not waiting
    last_usable = None  # (t, x) of the last measurement the controller could use
    normal = False  # status 0 on the last sample, with the aircraft in its envelope
    try:
        while rep.bursts < n_bursts or burst or since_burst is not None:
            t = k * TS
            x_true = plant.x
            if t >= next_intruder:  # a head-on intruder 7 km ahead, slightly offset
                psi = float(x_true[EUL][2])
                ahead = np.array([math.cos(psi), math.sin(psi), 0.0])
                side = np.array([-ahead[1], ahead[0], 0.0])
                intruder_p = x_true[POS] + INTRUDER_RANGE * ahead + float(rng.uniform(-100, 100)) * side
                intruder_v = -SPEED * ahead
                next_intruder = t + INTRUDER_PERIOD
            obs = np.zeros((MAX_OBSTACLES, N_OBS_FIELDS))
            if intruder_p is not None:
                p_i = intruder_p + (t - (next_intruder - INTRUDER_PERIOD)) * intruder_v
                rep.min_separation = min(rep.min_separation, float(np.linalg.norm(p_i - x_true[POS])))
                obs[0] = [1, 0, *p_i, *intruder_v, 0.0]
            x_meas = x_true.copy()
            what = ""
            start = not burst and since_burst is None and k >= clean_until and rep.bursts < n_bursts
            if start and normal:
                length = 1 if rng.random() < 0.4 else int(rng.integers(2, MAX_BURST + 1))
                stuck = rng.random() < 0.5
                g = draw_glitch(rng)
                burst = [g] * length if stuck else [g] + [draw_glitch(rng) for _ in range(length - 1)]
                classes, usable, solved, back, was_env = [], None, None, None, False
                rep.bursts += 1
            if burst:
                obs_true = obs.copy()
                what = burst.pop(0)(x_meas, obs)
                classes.append(sample_class(x_true, x_meas, obs_true, obs, last_usable, t, airframe))
                rep.glitched_samples += 1
                if not burst:
                    since_burst = 0
                    last_burst = what
            elif since_burst == 0 and classes and all(c == "plausible" for c in classes) and last_usable is not None:
                # the way back to the truth is part of the burst
                if not reachable(last_usable[1], x_meas, t - last_usable[0], airframe):
                    classes.append("unreachable")
            if measurement_problem(x_meas) is None:
                last_usable = (t, x_meas.copy())
            u, status, outs = driver.step(t, x_meas, obs)
            rep.steps += 1
            rep.status_counts[status] = rep.status_counts.get(status, 0) + 1
            if status not in set(Status):
                rep.bad_outputs.append(f"t = {t:.1f} s: status {status} is not a declared code")
            if not (np.all(np.isfinite(u)) and np.all(u >= airframe.u_min) and np.all(u <= airframe.u_max)):
                rep.bad_outputs.append(f"t = {t:.1f} s: command {u.tolist()} outside the airframe limits ({what})")
            for name, value in outs.items():
                lo, hi = ranges.get(name, (-math.inf, math.inf))
                if not (math.isfinite(value) and lo <= value <= hi):
                    rep.bad_outputs.append(f"t = {t:.1f} s: {name} = {value!r} outside [{lo}, {hi}] ({what})")
            env = in_envelope(x_true, limits)
            normal = status == 0 and env
            if since_burst is not None and not what:
                since_burst += 1
                cls = burst_class(classes)
                if usable is None and status in (0, 1):
                    usable = since_burst
                if solved is None and status == 0:
                    solved = since_burst
                if env and (back is None or not was_env):  # (back) into the envelope: the latest entry counts
                    back = since_burst
                was_env = env
                after = solved if cls != "plausible" else (None if back is None or not normal else since_burst)
                if after is not None or since_burst > WAIT_LIMIT:
                    miss = WAIT_LIMIT + 1
                    if cls == "plausible":
                        then = miss if after is None else after - back + 1
                        rec = (usable or miss, solved or miss, back or miss, then)
                        rep.plausible.append(rec)
                        failed = rec[2] > PLAUSIBLE_ENVELOPE_LIMIT or rec[3] > RECOVERY_LIMIT
                    else:
                        rep.recovery.append(solved or miss)
                        rep.usable.append(usable or miss)
                        rep.reasons[cls] = rep.reasons.get(cls, 0) + 1
                        failed = (solved or miss) > RECOVERY_LIMIT
                    if failed and len(rep.examples) < 20:
                        rep.examples.append(
                            f"seed {seed}, t = {t:.1f} s, {cls} burst ending with {last_burst}: status {status}"
                        )
                    since_burst = None
                    clean_until = k + 1 + int(rng.integers(3, 15))
                    if progress is not None:
                        progress(len(rep.recovery) + len(rep.plausible))
            plant.step(u, TS)
            xt = plant.x
            speed = float(np.linalg.norm(rotation_nb(*xt[EUL]) @ xt[VEL]))
            speeds.append(speed)
            rep.max_altitude_error = max(rep.max_altitude_error, abs(-xt[2] - ALT))
            k += 1
    finally:
        driver.close()
    rep.speed_range = (min(speeds), max(speeds))
    rep.seconds = time.perf_counter() - t0
    return rep


def _pct(a: np.ndarray) -> str:
    """p50 / p90 / p99 / max of integer samples, as text."""
    return " / ".join(f"{np.percentile(a, q):.0f}" for q in (50, 90, 99)) + f" / {a.max()}" if a.size else "-"


def recovery_table(reports: list[tuple[str, FuzzReport]]) -> str:
    """Markdown table of the counts and the recovery-time distributions, one column per ``(label, report)``."""

    def row(name: str, cell: Callable[[FuzzReport], str]) -> str:
        return f"| {name} | " + " | ".join(cell(rep) for _, rep in reports) + " |"

    def named(rep: FuzzReport) -> np.ndarray:
        return np.array(rep.recovery, int)

    def ph(rep: FuzzReport) -> np.ndarray:
        return np.array(rep.plausible, int).reshape(-1, 4)

    def within(a: np.ndarray, limit: int) -> str:
        return f"{int(np.sum(a <= limit))} of {a.size}"

    lim, env = RECOVERY_LIMIT, PLAUSIBLE_ENVELOPE_LIMIT
    lines = [
        "| quantity | " + " | ".join(label for label, _ in reports) + " |",
        "|---" * (len(reports) + 1) + "|",
        row("controller samples (0.1 s)", lambda r: f"{r.steps:,}"),
        row("seeds", lambda r: r.seeds),
        row(
            f"glitch bursts (1-{MAX_BURST} samples) / glitched samples",
            lambda r: f"{r.bursts:,} / {r.glitched_samples:,}",
        ),
        row(
            "named bursts (" + "; ".join(sorted({k for _, r in reports for k in r.reasons})) + ")",
            lambda r: f"{named(r).size:,} (" + "; ".join(f"{n:,}" for _, n in sorted(r.reasons.items())) + ")",
        ),
        row(f"named: back to status 0 within {lim * TS:g} s of clean input", lambda r: within(named(r), lim)),
        row(
            f"named: a usable solve (status 0 or 1) within {lim * TS:g} s",
            lambda r: within(np.array(r.usable, int), lim),
        ),
        row("named: clean samples to status 0, p50 / p90 / p99 / max", lambda r: _pct(named(r))),
        row("plausible bursts (phantom obstacles, reachable states)", lambda r: f"{len(ph(r)):,}"),
        row(f"plausible: aircraft back in its envelope within {env * TS:g} s", lambda r: within(ph(r)[:, 2], env)),
        row(f"plausible: then status 0 within {lim * TS:g} s", lambda r: within(ph(r)[:, 3], lim)),
        row("plausible: clean samples to back in the envelope, p50 / p90 / p99 / max", lambda r: _pct(ph(r)[:, 2])),
        row("plausible: from then to status 0, p50 / p90 / p99 / max", lambda r: _pct(ph(r)[:, 3])),
        row("plausible: clean samples to status 0, p50 / p90 / p99 / max", lambda r: _pct(ph(r)[:, 1])),
        row("outputs non-finite or outside their declared range", lambda r: str(len(r.bad_outputs))),
        row("smallest true separation from the head-on intruders", lambda r: f"{r.min_separation:.1f} m"),
        row("true ground speed, min / max", lambda r: f"{r.speed_range[0]:.1f} / {r.speed_range[1]:.1f} m/s"),
        row("largest altitude deviation", lambda r: f"{r.max_altitude_error:.1f} m"),
        row("wall time", lambda r: f"{r.seconds:.0f} s ({1e3 * r.seconds / max(r.steps, 1):.2f} ms per sample)"),
        row("statuses of all samples", lambda r: "; ".join(f"{k}: {n:,}" for k, n in sorted(r.status_counts.items()))),
        "",
        "| clean samples to status 0 after a named burst | " + " | ".join(str(i) for i in range(1, lim + 1)) + " |",
        "|---" * (lim + 1) + "|",
    ]
    for label, rep in reports:
        r = named(rep)
        hist = np.bincount(r[r <= lim], minlength=lim + 1)[1:]
        lines.append(f"| {label} | " + " | ".join(f"{int(n):,}" for n in hist) + " |")
    codes = sorted({k for _, r in reports for k in r.status_counts})
    lines += ["", "Statuses: " + ", ".join(f"{k} = {status_label(k)}" for k in codes)]
    return "\n".join(lines)


def fuzz_steps(make: Callable[[dict], LibraryDriver | FmuDriver], steps: int, seed: int, label: str) -> FuzzReport:
    """Flights of 500 bursts each (about 7,000 samples) from ``seed`` on, until ``steps`` samples."""
    total = FuzzReport()
    first = seed
    while total.steps < steps:
        rep = fly(make, 500, seed)
        total.merge(rep)
        print(
            f"{label}, seed {seed}: {rep.steps} samples, {rep.bursts} bursts, {rep.seconds:.0f} s; total {total.steps}",
            file=sys.stderr,
            flush=True,
        )
        seed += 1
    total.seeds = f"{first}-{seed - 1}"
    return total


def main(argv: list[str] | None = None) -> int:
    """The long form: fuzz the library for ``--steps`` samples, and the FMU given for ``--fmu-steps``;
    print the table; exit 1 if any burst broke its bound or any output was bad."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--steps", type=int, default=100_000, help="controller samples through the library (default 100000)"
    )
    ap.add_argument("--seed", type=int, default=1, help="first seed; each 500-burst flight takes the next (default 1)")
    ap.add_argument(
        "--fmu", type=Path, default=None, help="also fuzz this controller FMU (pythonfmu or native) through fmpy"
    )
    ap.add_argument("--fmu-steps", type=int, default=None, help="samples through the FMU (default: --steps)")
    ap.add_argument("--fmu-seed", type=int, default=101, help="first seed of the FMU's flights (default 101)")
    ap.add_argument("--no-library", action="store_true", help="fuzz only the FMU")
    args = ap.parse_args(argv)
    if args.steps < 1 and not args.no_library:
        ap.error(f"--steps {args.steps}: must be at least 1")
    if args.fmu is not None and not args.fmu.is_file():
        ap.error(f"--fmu {args.fmu}: no such file")
    if args.no_library and args.fmu is None:
        ap.error("--no-library needs --fmu PATH")
    fmu_steps = args.steps if args.fmu_steps is None else args.fmu_steps
    if args.fmu is not None and fmu_steps < 1:
        ap.error(f"--fmu-steps {fmu_steps}: must be at least 1")
    reports = []
    if not args.no_library:
        reports.append(("library controller", fuzz_steps(LibraryDriver, args.steps, args.seed, "library")))
    if args.fmu is not None:
        n = [0]

        def make(params):
            n[0] += 1
            return FmuDriver(args.fmu, params, f"fuzz{n[0]}")

        reports.append((f"FMU {args.fmu.name}", fuzz_steps(make, fmu_steps, args.fmu_seed, "FMU")))
    print(f"Glitch fuzz: {', '.join(f'{label} ({rep.seeds})' for label, rep in reports)}")
    if args.fmu is not None:
        print(f"FMU: {args.fmu}")
    print()
    print(recovery_table(reports))
    failed = False
    for label, rep in reports:
        for e in rep.examples + rep.bad_outputs[:20]:
            print(f"  {label}: {e}")
        failed = failed or bool(rep.bad_outputs) or bool(rep.examples)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
