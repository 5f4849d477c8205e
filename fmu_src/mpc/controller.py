"""The SDC-MPC waypoint controller: one sample as a sequence of stages.

Plain Python, no FMI: it is configured with :class:`fmu_src.mpc.settings.ControllerConfig`
(the FMU adapter builds one from its parameters with :func:`fmu_src.fmi.config.controller_config`).

One sample (:meth:`MpcController.step`), stage by stage:

1. **measurement gate** (:mod:`.gate`): a non-finite, out-of-envelope or physically
   unreachable measurement is held (the fallback flies on), a believed jump starts afresh;
2. **disturbance estimator** (:mod:`.estimator`): the one-step prediction error moves the
   input-equivalent disturbance of the offset-free MPC;
3. **guidance** (:mod:`.guidance`): waypoint switching, line-of-sight heading and altitude
   target;
4. **obstacles** (:class:`.avoidance.KeepoutStage`): the obstacle slots, predicted over the grid;
   **remain well clear** (:class:`.daa.DaaStage`): the moving traffic among them to the
   resolution layer (:mod:`.resolution`), whose manoeuvre, while one is flown, replaces the
   guidance's heading, altitude or speed command; then the references over the prediction grid
   (:mod:`.grid`: first step ``Ts``, then geometrically longer steps up to the look-ahead);
5. **prediction model** (:mod:`.prediction`): SDC matrices (or the neural network) at every
   node, along the shifted plan (``prediction_mode = 1``, LTV) or at the current state (0,
   the paper's frozen prediction), and their zero-order hold;
6. **keep-out rows** (:class:`.avoidance.KeepoutStage`) linearised along the same plan;
7. **QP** (:mod:`.qp`, fixed sparsity :mod:`.qp_layout`, value updates, warm start): the
   first move is applied and the plan (:mod:`.plan`) is kept for the next sample; a cold start
   solves twice, the second time along its own first plan;
8. **plan check and fallback** (:mod:`.gate`, :mod:`.fallback`): a plan its own model does not
   reproduce, or a failed solve, gives the shifted previous plan, then the wings-level recovery;
9. **protections** (:mod:`.protection`): the command, solved or not, is limited so that the
   airspeed, bank, pitch and vertical speed stay within the envelope over the next sample (the
   QP's envelope rows, written along the same plan as the keep-out rows, shape the plan; this
   holds the applied command).

Data problems never raise; the status says what was applied.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from fmu_src.mpc.avoidance import Encounter, KeepoutStage
from fmu_src.mpc.daa import DaaStage
from fmu_src.mpc.estimator import DisturbanceEstimator
from fmu_src.mpc.fallback import FallbackPolicy
from fmu_src.mpc.gate import GATE_HOLD_TIME, MeasurementGate, measurement_problem
from fmu_src.mpc.grid import PredictionGrid
from fmu_src.mpc.guidance import TURN_BANK_FRACTION, GuidanceConfig, PathAhead, WaypointGuidance, wrap_angle
from fmu_src.mpc.kernels import Kernels
from fmu_src.mpc.kernels import default as default_kernels
from fmu_src.mpc.nn import NnModel
from fmu_src.mpc.plan import PlanMemory
from fmu_src.mpc.prediction import PredictionModel, qp_pattern
from fmu_src.mpc.protection import (
    SLACK_UNIT,
    SLACK_WEIGHT,
    SOFT_INDEX,
    SOFT_RATE,
    EnvelopeProtection,
    envelope_bounds,
    envelope_quantities,
    recovery_funnel,
)
from fmu_src.mpc.qp import LtvMpcQp, OsqpStatus, QpResult
from fmu_src.mpc.sdc import position_attitude_jacobian
from fmu_src.mpc.settings import PLAN_POINTS, ConfigError, ControllerConfig
from fmu_src.mpc.slots import MAX_OBSTACLES
from fmu_src.mpc.status import Status
from fmu_src.mpc.wind import SPEED_AIR, body_wind, wind_problem
from plant.dynamics import rotation_nb
from plant.state import EUL, I_PHI, I_PSI, I_THETA, I_ZD, N_U, N_X, POS, VEL

__all__ = ["ConfigError", "MpcController", "StepResult"]


@dataclass
class StepResult:
    """What one controller sample produces (the FMU outputs).

    Attributes
    ----------
    u : numpy.ndarray, shape (6,)
        Command ``[F_b (N), M_b (N m)]``, within the airframe limits.
    status : int
        A :class:`fmu_src.mpc.status.Status` code.
    iterations : int
        OSQP iterations.
    solve_time, step_time : float
        OSQP's own solve time and the wall time of the sample, s.
    model_time, update_time : float
        Wall time of the SDC matrices and their ZOH discretisation, and of writing the QP
        values into OSQP, s (summed over the passes of a sample).
    wp_index : int
    mission_complete : bool
    cross_track_error, heading_ref, altitude_ref : float
        m, rad, m.
    messages : list of str
        Warnings for the FMI logger.
    plan : numpy.ndarray, shape (N + 1, 12), optional
        Predicted states, absolute NED positions.
    plan_points : numpy.ndarray, shape (PLAN_POINTS, 3)
        Positions of the plan sampled for the FMU outputs, NED, m.
    min_predicted_separation : float
        Smallest predicted distance to an active slot's surface, m (1e9 if none).
    critical_slot : int
        Slot of that distance, -1 if none.
    avoidance_active : bool
        A keep-out constraint is binding (within 1 m) or violated in the plan.
    protected : tuple of str
        The protections that changed the command (:class:`fmu_src.mpc.protection.EnvelopeProtection`).
    daa_conflict : bool
        The mission's path loses well clear within the look-ahead (:class:`fmu_src.mpc.daa.DaaStage`).
    daa_time_to_lowc : float
        When, s (capped at the look-ahead).
    daa_kind, encounter_class, ownship_role : int
        The resolution flown, the critical intruder's class and our role (:mod:`fmu_src.mpc.resolution`).
    """

    u: np.ndarray
    status: int = Status.SOLVED
    iterations: int = 0
    solve_time: float = 0.0
    step_time: float = 0.0
    model_time: float = 0.0
    update_time: float = 0.0
    wp_index: int = 0
    mission_complete: bool = False
    cross_track_error: float = 0.0
    heading_ref: float = 0.0
    altitude_ref: float = 0.0
    messages: list[str] = field(default_factory=list)
    plan: np.ndarray | None = None
    plan_points: np.ndarray = field(default_factory=lambda: np.zeros((PLAN_POINTS, 3)))
    min_predicted_separation: float = 1e9
    critical_slot: int = -1
    avoidance_active: bool = False
    protected: tuple[str, ...] = ()
    daa_conflict: bool = False
    daa_time_to_lowc: float = 0.0
    daa_kind: int = 0
    encounter_class: int = 0
    ownship_role: int = 0


@dataclass
class _Solution:
    """What the model, keep-out and QP stages give for one sample."""

    qp: QpResult
    Ad: np.ndarray
    Bd: np.ndarray
    e: np.ndarray
    e_aff: np.ndarray
    model_time: float
    update_time: float


class MpcController:
    """SDC-MPC waypoint and collision-avoidance controller.

    Parameters
    ----------
    config : ControllerConfig
        The typed settings.
    nn : NnModel, optional
        The network model, needed when ``config.mpc.prediction_model`` is 1 (a ``"full"``
        network) or 2 (a ``"residual"`` one).
    kernels : Kernels or None or "auto"
        Compiled kernels to use, None for numpy only, or ``"auto"`` for
        :func:`fmu_src.mpc.kernels.default`.

    Raises
    ------
    ConfigError
        The network does not fit the prediction model or the airframe.
    """

    def __init__(
        self, config: ControllerConfig, nn: NnModel | None = None, kernels: Kernels | None | str = "auto"
    ) -> None:
        self.config = c = config
        # Compiled kernels for the SDC matrices, the ZOH and the keep-out rows; numpy if None.
        self.kernels = default_kernels() if isinstance(kernels, str) and kernels == "auto" else kernels
        self.airframe = p = c.airframe
        self.grid = PredictionGrid(c.mpc.sample_period, c.mpc.horizon_steps, c.mpc.lookahead)
        self.mode = c.mpc.prediction_mode
        self.speed_cmd = c.mission.speed_cmd
        self.waypoints = c.mission.waypoint_array()
        self.model = PredictionModel(p, c.mpc, self.grid.dt, nn, self.kernels)
        self.u_trim = self.model.trim(self.speed_cmd)
        self.estimator = DisturbanceEstimator(p, self.Ts, c.mpc.disturbance_gain, self.u_scale)
        self.keepout = KeepoutStage(c.avoidance, self.tau, self.kernels)
        self.daa = DaaStage(c.daa, c.limits, self.speed_cmd, c.mission.speed_mode == SPEED_AIR, p.g)
        self.plan = PlanMemory(self.grid)
        self.fallback = FallbackPolicy(
            p, self.plan, self.u0, self.u_scale, self.u_trim, self.speed_cmd, c.mission.speed_mode
        )
        self.protection = EnvelopeProtection(p, c.limits, self.Ts)
        self.guid_cfg = GuidanceConfig(
            speed_cmd=self.speed_cmd,
            acceptance_radius=c.mission.acceptance_radius,
            los_distance=c.mission.los_distance,
            bank_turn=TURN_BANK_FRACTION * c.limits.bank_max,
            climb_angle_max=c.limits.climb_angle_max,
            g=p.g,
            bank_ref_max=c.limits.bank_max,
        )
        self.fly_over = c.mission.fly_over_flags()
        self.speed_mode = c.mission.speed_mode
        self.qp = self._make_qp()
        self._plan_idx = np.round(np.linspace(0, self.N, PLAN_POINTS)).astype(int)
        self._gate = MeasurementGate(p, min(math.ceil(GATE_HOLD_TIME / self.Ts - 1e-9), self.N - 2))
        # Plan steps flown open loop at most while the gate holds measurements.
        self._m_check = self.grid.node_after((self._gate.max_hold + 1) * self.Ts)
        # The envelope rows' quantities measured this sample (set by step before any bound is written).
        self._envelope_now: np.ndarray | None = None
        self.guidance: WaypointGuidance | None = None
        self.reset_state()

    def _make_qp(self) -> LtvMpcQp:
        """The QP: weights per second of the grid, the airframe's input bounds, the envelope rows.

        The envelope rows (:mod:`fmu_src.mpc.protection`) bound the body-x airspeed, the bank, the
        pitch and the vertical speed at every node, each with its own slack.
        """
        c, p, N = self.config, self.airframe, self.N
        w = c.weights
        q_diag = np.zeros(N_X)
        q_diag[2] = w.altitude
        q_diag[3:6] = [w.speed, w.sideslip, w.heave]
        q_diag[6:8] = w.attitude
        q_diag[8] = w.heading
        q_diag[9:12] = w.rate
        Q = self.dt[:, None] * q_diag[None, :]
        R = self.dt[:, None] * np.full(N_U, w.input)[None, :]
        trim_x = self.model.trim_state(self.speed_cmd)
        ad_mask, bd_mask = qp_pattern()  # every model's structural zeros stay out of the KKT matrix
        qp = LtvMpcQp(
            N_X,
            N_U,
            N,
            Q,
            R,
            (p.u_min - self.u0) / self.u_scale,
            (p.u_max - self.u0) / self.u_scale,
            soft_index=SOFT_INDEX,
            soft_scale=SLACK_UNIT,
            slack_weight=SLACK_WEIGHT,
            soft_rate=SOFT_RATE,
            dt=self.dt,
            n_keepout=MAX_OBSTACLES,
            nominal=self.model.discretise(
                np.tile(trim_x, (N, 1)),
                np.broadcast_to(position_attitude_jacobian(trim_x[None, :]), (N, 3, 3)),
                np.tile(self.u_trim, (N, 1)),
            )[:2],
            keepout_slack_weight=(1.0, w.avoid_slack),
            settings={"max_iter": c.mpc.qp_max_iter},
            ad_mask=ad_mask,
            bd_mask=bd_mask,
        )
        qp.set_soft_bounds(*envelope_bounds(c.limits, N, None))
        return qp

    def _set_speed_bounds(self, wind_b: np.ndarray | None) -> None:
        """The envelope rows' bounds (:func:`fmu_src.mpc.protection.envelope_bounds`) for the body wind ``wind_b``.

        ``wind_b`` (N, 3) is the wind in body axes at the nodes' attitudes, m/s (None: calm air);
        its x component moves the speed bounds so that they bound the airspeed. :meth:`_solve`
        calls this at every pass with the wind at the attitudes of the plan it linearises along
        (:meth:`_set_envelope`), in both speed modes, after (and over) the references' call at
        their own attitudes. Far outside a bound the bounds are the recovery funnel from this
        sample's measurement (:func:`fmu_src.mpc.protection.recovery_funnel`).
        """
        lo, hi = envelope_bounds(self.config.limits, self.N, None if wind_b is None else wind_b[:, 0])
        if self._envelope_now is not None:  # far outside a bound, the bound starts from the aircraft
            lo, hi = recovery_funnel(lo, hi, self._envelope_now, self.tau)
        self.qp.set_soft_bounds(lo, hi)

    def _set_envelope(self, plan: np.ndarray, wind_n: np.ndarray | None) -> np.ndarray | None:
        """The envelope rows along the linearisation plan ``plan`` (N + 1, 12), in the wind ``wind_n`` (3,) or None.

        Returns the wind in body axes at the plan's nodes 1..N, shape (N, 3), m/s (None in calm air).
        """
        wind_b = None if wind_n is None else body_wind(plan[1:, EUL], wind_n)
        self._set_speed_bounds(wind_b)
        return wind_b

    def _air_references(self, ref: np.ndarray, wind_n: np.ndarray | None, wind_b_plan: np.ndarray | None) -> np.ndarray:
        """The references with the air velocity held at the plan's attitudes (airspeed mode), shape (N, 12).

        In airspeed mode the body-frame ground-velocity references are the commanded air velocity
        plus the wind in body axes at the references' own attitudes (:meth:`_references`). Where
        the plan's attitude departs from the references' (the heading of an avoidance turn), that
        wind is not the one the aircraft will meet, and holding the references' ground velocity
        there misses the airspeed by up to the change of the wind's body-x component (measured:
        79.0 m/s, 5.3 % over the command, head-on in a 20 m/s crosswind). So the wind at the
        references' attitudes is replaced by the wind at the plan's (``wind_b_plan``, (N, 3), the
        attitudes the model and the keep-out rows are linearised at): the air velocity the
        references ask for is kept, over the ground the plan will fly.
        """
        if self.speed_mode != SPEED_AIR or wind_n is None or wind_b_plan is None:
            return ref
        out = ref.copy()
        out[:, VEL] += wind_b_plan - body_wind(ref[:, EUL], wind_n)
        return out

    # --- read-only views of the stages -----------------------------------------------------
    @property
    def Ts(self) -> float:
        """Sample period, s."""
        return self.grid.Ts

    @property
    def N(self) -> int:
        """Number of prediction steps."""
        return self.grid.N

    @property
    def dt(self) -> np.ndarray:
        """Step lengths of the prediction grid, shape (N,), s."""
        return self.grid.dt

    @property
    def tau(self) -> np.ndarray:
        """Node times 1..N, shape (N,), s."""
        return self.grid.tau

    @property
    def u0(self) -> np.ndarray:
        """Input offset of the scaled QP inputs, shape (6,), N and N m."""
        return self.model.u0

    @property
    def u_scale(self) -> np.ndarray:
        """Half ranges of the inputs, shape (6,), N and N m."""
        return self.model.u_scale

    @property
    def clearance(self) -> float:
        """Keep-out radius added to an obstacle's radius, m."""
        return self.config.avoidance.clearance

    @property
    def avoid(self) -> bool:
        """The keep-out constraints are used."""
        return self.config.avoidance.enabled

    @property
    def nn(self) -> NnModel | None:
        """The network of the prediction model, or None for the SDC model."""
        return self.model.nn

    @property
    def plan_U(self) -> np.ndarray | None:
        """Scaled inputs of the kept plan, shape (N, 6), or None."""
        return self.plan.U

    # --- life cycle ---------------------------------------------------------------------------
    def reset_state(self) -> None:
        """Forget the plan, the estimator and the mission progress (fresh instance)."""
        self.plan.clear()
        self.estimator.reset()
        self._gate.reset()
        self.guidance = None
        self.daa.reset()
        self.qp.reset_warm_start()

    def trim_output(self) -> StepResult:
        """Output before the first sample: trim level flight at the commanded speed."""
        return StepResult(u=self.fallback.trim_command(), status=Status.NO_SAMPLE)

    def get_state(self) -> dict:
        """All hidden state, JSON-serialisable."""
        return {
            **self.plan.get_state(),
            **self.estimator.get_state(),
            "gate": self._gate.get_state(),
            "guidance": None if self.guidance is None else self.guidance.get_state(),
            "daa": self.daa.get_state(),
            "qp": self.qp.get_memory(),
        }

    def set_state(self, s: dict) -> None:
        """Restore :meth:`get_state`."""
        self.plan.set_state(s)
        self.estimator.set_state(s)
        self._gate.set_state(s["gate"])
        if s["guidance"] is None:
            self.guidance = None
        else:
            self.guidance = WaypointGuidance(self.waypoints, self.guid_cfg, np.zeros(3), 0.0, self.fly_over)
            self.guidance.set_state(s["guidance"])
        self.daa.set_state(s["daa"])
        self.qp.set_memory(s["qp"])

    # --- the sample ---------------------------------------------------------------------------
    def step(
        self, t: float, x: np.ndarray, obstacles: np.ndarray | None = None, wind_n: np.ndarray | None = None
    ) -> StepResult:
        """One controller sample.

        Parameters
        ----------
        t : float
            Time, s.
        x : numpy.ndarray, shape (12,)
            Measured state.
        obstacles : numpy.ndarray, shape (MAX_OBSTACLES, 9), optional
            Slots ``[active, kind, p_n (3), v_n (3), radius]`` (see :mod:`fmu_src.mpc.slots`).
        wind_n : numpy.ndarray, shape (3,), optional
            The wind estimate, NED, m/s; None is calm air. A non-finite or out-of-range one is
            not used (calm air for this sample) and says so in the messages.
        """
        t_start = time.perf_counter()
        x = np.asarray(x, float)
        problem = self._gate_measurement(float(t), x)
        if problem is not None:
            res = self._fallback_result(bad_input=True)
            res.messages.append(f"t = {t:.3f} s: {problem}: {Status(res.status).description}")
            res.step_time = time.perf_counter() - t_start
            return res
        if self.guidance is None:
            self.guidance = WaypointGuidance(self.waypoints, self.guid_cfg, x[POS], float(x[I_PSI]), self.fly_over)
        g = self.guidance
        self.estimator.update(x)
        wind, wind_msgs = self._wind(float(t), wind_n)
        g.update(x[POS], wind)
        R_nb = rotation_nb(*x[EUL])
        v_n = R_nb @ x[VEL]
        self._envelope_now = envelope_quantities(x, v_n)
        psi_cmd, z_target, xtrack = g.commands(x[POS], v_n, float(x[I_PSI]))
        enc = self.keepout.observe(obstacles, x[POS])
        enc.messages.extend(wind_msgs)
        daa = self.daa.step(float(t), v_n, float(x[I_PSI]), psi_cmd, z_target, float(x[I_ZD]), enc.obstacles, wind)
        enc.messages.extend(daa.messages)
        # The path ahead at the ground speed of the wind triangle (airspeed mode), else the measured
        # one; a heading resolution flies straight.
        ahead = None
        if not daa.straight:
            ahead = g.path_ahead(x[POS], v_n, self.tau, wind if self.speed_mode == SPEED_AIR else None)
        # Everything in the QP is relative to the current position (well-scaled numbers).
        x0 = x.copy()
        x0[POS] = 0.0
        ref, u_ref = self._references(x0, daa.psi_cmd, daa.z_target - x[I_ZD], wind, ahead, daa.speed)
        sol = self._solve(x, x0, R_nb, ref, u_ref, enc, wind)
        out = StepResult(
            u=np.zeros(N_U),
            iterations=sol.qp.iterations,
            solve_time=sol.qp.solve_time,
            wp_index=g.index,
            mission_complete=g.complete,
            cross_track_error=xtrack,
            heading_ref=float(wrap_angle(daa.psi_cmd)),
            altitude_ref=-daa.z_target,
            messages=enc.messages,
            daa_conflict=daa.conflict,
            daa_time_to_lowc=daa.time_to_lowc,
            daa_kind=daa.kind,
            encounter_class=daa.encounter_class,
            ownship_role=daa.ownship_role,
        )
        bad_plan = self._plan_problem(sol)
        if sol.qp.ok and bad_plan is None:
            self._apply(out, sol, x, x0, enc, wind)
        else:
            fb = self._fallback_result(bad_input=False, x=x, wind_n=wind)
            out.u, out.status, out.protected = fb.u, fb.status, fb.protected
            why = bad_plan or f"QP {sol.qp.status} after {sol.qp.iterations} iterations"
            out.messages.append(f"t = {t:.3f} s: {why}: {Status(out.status).description}")
        out.step_time = time.perf_counter() - t_start
        out.model_time, out.update_time = sol.model_time, sol.update_time
        return out

    # --- the stages ---------------------------------------------------------------------------
    def _gate_measurement(self, t: float, x: np.ndarray) -> str | None:
        """Stage 1: why the measurement ``x`` is not used this sample, or None."""
        problem = measurement_problem(x)
        if problem is None:
            verdict, why = self._gate.check(t, x)
            if verdict == "reject":
                problem = f"measurement unreachable from the last trusted one: {why}"
            elif verdict == "jump":
                # Believed (no trusted reference, or the hold is over): start afresh, and learn
                # no disturbance from the jump.
                self._cold_start()
        return problem

    def _wind(self, t: float, wind_n: np.ndarray | None) -> tuple[np.ndarray | None, list[str]]:
        """The wind used this sample (None: calm air) and a message if the input was not usable."""
        if wind_n is None:
            return None, []
        w = np.asarray(wind_n, float).reshape(-1)
        problem = wind_problem(w)
        if problem is not None:
            return None, [f"t = {t:.3f} s: {problem}: flown as calm air"]
        return (w if np.any(w) else None), []

    def _references(
        self,
        x0: np.ndarray,
        psi_cmd: float,
        dz_target: float,
        wind_n: np.ndarray | None = None,
        ahead: PathAhead | None = None,
        speed: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Stage 4: state references (N, 12) at nodes 1..N and scaled input references (N, 6).

        ``x0`` is the measured state with zero position, ``dz_target`` the altitude target's
        NED z relative to the aircraft, m; ``ahead`` the path the heading references follow;
        ``speed`` a speed reference other than the command (a speed resolution), m/s.
        In airspeed mode with a wind, the body-frame ground
        velocity references are the commanded air velocity ``[V, 0, 0]`` plus the wind at the
        reference attitude (no sideslip through the air: the aircraft crabs), and the soft
        speed bounds move with the wind's body-x component so that they bound the airspeed.
        """
        ref = self.guidance.references(x0, psi_cmd, dz_target, self.tau, ahead, speed)
        if self.speed_mode == SPEED_AIR:
            wind_b = None if wind_n is None else body_wind(ref[:, EUL], wind_n)
            self._set_speed_bounds(wind_b)
            if wind_b is not None:
                ref[:, VEL] += wind_b
        d_hat = self.estimator.d_hat
        u_ref = np.empty((self.N, N_U))
        u_ref[:] = (self.u_trim - self.u0 - d_hat) / self.u_scale
        # Coordinated-turn load factor on the normal force reference.
        p = self.airframe
        u_ref[:, 2] = (
            -p.mass * p.g * np.cos(ref[:, I_THETA]) / np.cos(ref[:, I_PHI]) - self.u0[2] - d_hat[2]
        ) / self.u_scale[2]
        return ref, u_ref

    def _solve(
        self,
        x: np.ndarray,
        x0: np.ndarray,
        R_nb: np.ndarray,
        ref: np.ndarray,
        u_ref: np.ndarray,
        enc: Encounter,
        wind_n: np.ndarray | None = None,
    ) -> _Solution:
        """Stages 5 to 7: linearise the model and the keep-out rows along a plan, solve the QP.

        Warm-started from the shifted previous plan; a cold start linearises along straight
        flight at the current velocity, solves, then linearises once more along its own plan.
        """
        warm_X, warm_U = self.plan.shifted(x0)
        n_pass = 2 if warm_X is None else 1
        model_time = update_time = 0.0
        d_hat_scaled = self.estimator.d_hat / self.u_scale
        for _ in range(n_pass):
            if warm_X is None:  # straight flight at the current velocity
                plan = np.tile(x0, (self.N + 1, 1))
                plan[:, 0:3] += np.outer(self.grid.tau_all, R_nb @ x[VEL])
            else:
                plan = warm_X
            t_m = time.perf_counter()
            J_plan = self.model.jacobian(plan)  # (N+1, 3, 3): coupling and track directions
            u_plan = self.u0 + (
                np.tile(self.u_trim - self.u0, (self.N, 1)) if warm_U is None else warm_U * self.u_scale
            )
            if self.mode == 1:
                Ad, Bd, e_aff = self.model.discretise(plan[:-1], J_plan[:-1], u_plan, wind_n)
            else:
                lin = np.tile(x0, (self.N, 1))
                Ad, Bd, e_aff = self.model.discretise(
                    lin, np.broadcast_to(J_plan[0], (self.N, 3, 3)), np.tile(u_plan[0], (self.N, 1)), wind_n
                )
            model_time += time.perf_counter() - t_m
            e = Bd @ d_hat_scaled + e_aff
            self.qp.set_keepout(*self.keepout.rows(enc, plan, J_plan))
            ref_pass = self._air_references(ref, wind_n, self._set_envelope(plan, wind_n))
            qp_res = self.qp.solve(Ad, Bd, e, x0, ref_pass, u_ref, warm_U, None if warm_X is None else warm_X[1:])
            update_time += qp_res.update_time
            if qp_res.ok:
                warm_X, warm_U = qp_res.X, qp_res.U
        return _Solution(qp_res, Ad, Bd, e, e_aff, model_time, update_time)

    def _plan_problem(self, sol: _Solution) -> str | None:
        """Stage 8: why a solved plan is not used (its own model does not reproduce it), or None."""
        if not sol.qp.ok:
            return None
        bad_plan = self._gate.plan_violation(sol.Ad, sol.Bd, sol.e, sol.qp.X, sol.qp.U, self._m_check)
        if bad_plan is not None:
            self.qp.forget_duals()
        return bad_plan

    def _apply(
        self, out: StepResult, sol: _Solution, x: np.ndarray, x0: np.ndarray, enc: Encounter, wind_n: np.ndarray | None
    ) -> None:
        """Use a solved plan: its first move (protected), the kept plan, the one-step prediction and the outputs."""
        res = sol.qp
        out.status = Status.SOLVED if res.status_val == OsqpStatus.SOLVED else Status.INACCURATE
        self.plan.store(res.X, res.U, x[POS])
        du = res.U[0] * self.u_scale
        prot = self.protection.command(x, self.u0 + du, wind_n, self.estimator.d_hat)
        out.u, out.protected = prot.u, prot.active
        # The one-step prediction of the command applied (the protected one, within the limits).
        u_applied = (out.u - self.u0) / self.u_scale
        x1 = sol.Ad[0] @ x0 + sol.Bd[0] @ (u_applied + self.estimator.d_hat / self.u_scale) + sol.e_aff[0]
        x1[POS] += x[POS]
        self.estimator.expect(x1)
        out.plan = self.plan.absolute()
        out.plan_points = out.plan[self._plan_idx, 0:3]
        rep = self.keepout.report(enc, res.X)
        out.min_predicted_separation = rep.min_separation
        out.critical_slot = rep.critical_slot
        out.avoidance_active = rep.avoidance_active

    def _cold_start(self) -> None:
        """Forget the plan and the solver's duals: the next solve linearises along straight flight."""
        self.plan.drop()
        self.estimator.forget_prediction()
        self.qp.forget_duals()

    def _fallback_result(
        self, bad_input: bool, x: np.ndarray | None = None, wind_n: np.ndarray | None = None
    ) -> StepResult:
        """The fallback policy's command for this sample, with the guidance outputs.

        With a usable measurement ``x`` the command (the previous plan flown open loop, or the
        wings-level recovery) is protected (:mod:`.protection`); ``wind_n`` (3,) is the wind the
        controller is given this sample (None: calm air).
        """
        if not bad_input:
            self.plan.linearisable = False
        self.estimator.forget_prediction()
        u, status, used_up = self.fallback.command(bad_input, x, wind_n)
        protected: tuple[str, ...] = ()
        if x is not None:
            prot = self.protection.command(x, u, wind_n, self.estimator.d_hat)
            u, protected = prot.u, prot.active
        if used_up:
            self._cold_start()
        g = self.guidance
        return StepResult(
            u=u,
            status=status,
            protected=protected,
            wp_index=0 if g is None else g.index,
            mission_complete=False if g is None else g.complete,
        )
