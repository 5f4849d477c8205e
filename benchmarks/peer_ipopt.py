"""The peer: the same optimal control problem as a nonlinear program, CasADi + IPOPT.

What is the same as the SDC-MPC controller (:class:`fmu_src.mpc.controller.MpcController`):

* the model: the 12-state Euler-angle rigid body with the plant's quadratic drag
  (:func:`plant.dynamics.f` with zero wind), inputs ``u = u0 + u_scale v`` with ``v`` the
  scaled deviation the QP also optimises, hard input bounds at the airframe limits;
* the horizon: the controller's own ``time_grid`` (N steps, geometric, first step ``Ts``),
  read from a controller built from the same parameters;
* the references: the same :class:`fmu_src.mpc.guidance.WaypointGuidance` (LOS heading,
  altitude target, closed-form rate-limited references), the same input reference (trim
  thrust and the coordinated-turn normal force), the same frame (positions relative to
  the aircraft);
* the cost, term by term as the QP's ``1/2 z' P z + q' z``:
  ``sum_j 1/2 (x_j - r_j)' Q_j (x_j - r_j)`` with ``Q_j = dt_j diag(w_*)`` (terminal node
  included), ``sum_j 1/2 (v_j - vr_j)' R_j (v_j - vr_j)`` with ``R_j = dt_j w_input`` on the
  scaled inputs, and the two slacks per node with the QP's quadratic and linear penalties;
* the soft state bounds (speed, bank, pitch) with one shared slack per node and the same
  slack scales;
* the keep-out constraints, one per node and active slot, softened by one shared slack per
  node with the same exact (L1) penalty; but here **the exact nonlinear distance**
  ``|p_j - o_ij| + a_j >= r_i + d_safe + margin`` (horizontal for a cylinder), not the
  linearised half-space.

What differs by construction: multiple shooting with RK4 (``rk4_substeps`` per interval)
instead of the ZOH of the SDC model along the previous plan, no right-of-way tie-break (the
exact constraint picks its side from the warm start), and no offset-free estimator (the
peer's model is the plant itself; B1 has no wind).

Warm start: the previous solution shifted by one sample on the non-uniform grid (states
interpolated, inputs held, slacks and multipliers carried stage-wise), with IPOPT's
``warm_start_init_point``. A failed solve (not ``Solve_Succeeded`` nor
``Solved_To_Acceptable_Level``) applies the shifted previous plan, as the QP controller does.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from inspect import signature
from pathlib import Path

import casadi as ca
import numpy as np

from fmu_src.fmi.config import build_controller
from fmu_src.fmi.variables import MAX_OBSTACLES
from fmu_src.mpc.guidance import WaypointGuidance
from fmu_src.mpc.qp import LtvMpcQp
from plant.state import EUL, I_PHI, I_PSI, I_THETA, N_U, N_X, POS, VEL

#: IPOPT return statuses that count as a solved NLP.
SOLVED_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


@dataclass
class PeerOptions:
    """Set-up of the IPOPT peer; the defaults are the kept (fastest robust) setting.

    Attributes
    ----------
    linear_solver : str
        IPOPT linear solver (``"mumps"`` or ``"spral"``; the HSL solvers are not shipped).
    hessian_approximation : str
        ``"exact"`` (CasADi's exact Lagrangian Hessian) or ``"limited-memory"``.
    tol : float
        IPOPT ``tol``; ``acceptable_tol`` is ten times it.
    mu_init : float
        Initial barrier parameter (small when warm-started).
    warm_start : bool
        Shifted previous primal and dual solution with ``warm_start_init_point``.
    max_iter : int
        IPOPT iteration limit per solve.
    rk4_substeps : int
        RK4 steps per shooting interval.
    scaling : str
        ``"gradient-based"`` (IPOPT's default NLP scaling), ``"none"`` or ``"manual"``:
        the decision variables are the states divided by a nominal magnitude per component.
    compile : str
        ``"none"``: CasADi's virtual machine evaluates the NLP functions; ``"jit"``: CasADi's
        JIT (``jit=True``, shell compiler); ``"codegen"``: C code of all NLP functions
        (``generate_dependencies``), compiled once with the system C compiler into a shared
        library that IPOPT then calls (cached by a hash of the source).
    cflags : tuple of str
        C compiler flags for ``"jit"`` and ``"codegen"``.
    cache_dir : str, optional
        Where compiled libraries are kept (default: a folder in the system temp directory).
    graph : str
        ``"map"``: an MX graph that calls one SX stage function N times (its derivatives
        are built once per stage); ``"flat"``: one SX expression graph of the whole NLP.
    extra : dict
        More IPOPT options, by name without the ``ipopt.`` prefix.
    """

    linear_solver: str = "mumps"
    hessian_approximation: str = "exact"
    tol: float = 1e-4
    mu_init: float = 1e-5
    warm_start: bool = True
    max_iter: int = 200
    rk4_substeps: int = 1
    scaling: str = "none"
    compile: str = "codegen"
    cflags: tuple[str, ...] = ("-O1",)
    cache_dir: str | None = None
    graph: str = "flat"
    extra: dict = field(default_factory=dict)

    def ipopt_options(self) -> dict:
        """The ``nlpsol`` options dict."""
        o = {
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "print_time": False,
            "ipopt.linear_solver": self.linear_solver,
            "ipopt.hessian_approximation": self.hessian_approximation,
            "ipopt.tol": self.tol,
            "ipopt.acceptable_tol": 10 * self.tol,
            "ipopt.acceptable_iter": 5,
            "ipopt.max_iter": self.max_iter,
            "ipopt.mu_init": self.mu_init,
            "ipopt.nlp_scaling_method": "none" if self.scaling in ("none", "manual") else "gradient-based",
        }
        if self.warm_start:
            o.update(
                {
                    "ipopt.warm_start_init_point": "yes",
                    "ipopt.warm_start_bound_push": 1e-6,
                    "ipopt.warm_start_slack_bound_push": 1e-6,
                    "ipopt.warm_start_mult_bound_push": 1e-6,
                    "ipopt.mu_strategy": "monotone",
                }
            )
        else:
            o["ipopt.mu_strategy"] = "adaptive"
        if self.compile == "jit":
            o.update({"jit": True, "compiler": "shell", "jit_options": {"flags": list(self.cflags), "verbose": False}})
        o.update({f"ipopt.{k}": v for k, v in self.extra.items()})
        return o


@dataclass
class PeerResult:
    """One sample of the peer.

    Attributes
    ----------
    u : numpy.ndarray, shape (6,)
        Command, N and N m, within the airframe limits.
    success : bool
        IPOPT solved (or solved to the acceptable level).
    return_status : str
    iterations : int
    solve_time : float
        IPOPT's own wall time (``t_wall_total`` of the solver statistics), s.
    call_time : float
        Wall time of the solver call from Python, s.
    step_time : float
        Wall time of the whole sample (guidance, parameters, warm start, solve), s.
    plan : numpy.ndarray, shape (N + 1, 12)
        Predicted states, absolute positions.
    """

    u: np.ndarray
    success: bool
    return_status: str
    iterations: int
    solve_time: float
    call_time: float
    step_time: float
    plan: np.ndarray | None = None


def dynamics(x: ca.SX, u: ca.SX, p) -> ca.SX:
    """``x' = f(x, u)``: 12-state Euler rigid body with quadratic drag (zero wind), symbolic.

    The same equations as :func:`plant.dynamics.f` (checked numerically in the smoke test).

    Parameters
    ----------
    x : casadi.SX, shape (12,)
    u : casadi.SX, shape (6,)
        ``[F_b, M_b]``, N and N m.
    p : AirframeParams
    """
    vx, vy, vz = x[3], x[4], x[5]
    phi, theta, psi = x[6], x[7], x[8]
    pr, qr, rr = x[9], x[10], x[11]
    cf, sf = ca.cos(phi), ca.sin(phi)
    ct, st = ca.cos(theta), ca.sin(theta)
    cp, sp = ca.cos(psi), ca.sin(psi)
    R = ca.vertcat(
        ca.horzcat(ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp),
        ca.horzcat(ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp),
        ca.horzcat(-st, sf * ct, cf * ct),
    )
    v = ca.vertcat(vx, vy, vz)
    k = -0.5 * p.rho * ca.sqrt(vx * vx + vy * vy + vz * vz)
    fx = u[0] + k * p.CdA_x * vx
    fy = u[1] + k * p.CdA_y * vy
    fz = u[2] + k * p.CdA_z * vz
    m, g = p.mass, p.g
    jx, jy, jz = p.J_xx, p.J_yy, p.J_zz
    v_dot = ca.vertcat(
        fx / m + g * R[2, 0] - (qr * vz - rr * vy),
        fy / m + g * R[2, 1] - (rr * vx - pr * vz),
        fz / m + g * R[2, 2] - (pr * vy - qr * vx),
    )
    tt = st / ct
    eul_dot = ca.vertcat(pr + sf * tt * qr + cf * tt * rr, cf * qr - sf * rr, (sf * qr + cf * rr) / ct)
    w_dot = ca.vertcat(
        (u[3] - (jz - jy) * qr * rr) / jx,
        (u[4] - (jx - jz) * rr * pr) / jy,
        (u[5] - (jy - jx) * pr * qr) / jz,
    )
    return ca.vertcat(ca.mtimes(R, v), v_dot, eul_dot, w_dot)


#: Nominal magnitude of each state for the manual variable scaling (m, m/s, rad, rad/s).
STATE_NOMINAL = np.array([1000.0, 1000.0, 1000.0, 75.0, 5.0, 5.0, 0.5, 0.1, 1.0, 0.2, 0.1, 0.1])


class IpoptPeer:
    """NMPC with the controller's problem data, solved by IPOPT.

    Parameters
    ----------
    values : dict
        Controller FMU parameters (as for :func:`fmu_src.fmi.config.build_controller`).
    options : PeerOptions, optional
    build : bool
        Build the NLP (False: only the problem data, for another solver front end).
    """

    def __init__(self, values: dict, options: PeerOptions | None = None, build: bool = True) -> None:
        self.opt = options or PeerOptions()
        ref = build_controller(values)  # the problem data, exactly as the controller has it
        self.ref_ctrl = ref
        w, lim = ref.config.weights, ref.config.limits
        self.airframe = p = ref.airframe
        self.N, self.Ts = ref.N, ref.Ts
        self.dt, self.tau = ref.dt.copy(), ref.tau.copy()
        self.tau_all = np.concatenate([[0.0], self.tau])
        self.u0, self.u_scale, self.u_trim = ref.u0.copy(), ref.u_scale.copy(), ref.u_trim.copy()
        self.clearance = ref.clearance
        self.avoid = ref.avoid
        self.waypoints, self.guid_cfg, self.fly_over = ref.waypoints, ref.guid_cfg, ref.fly_over
        self.v_lo = (p.u_min - self.u0) / self.u_scale
        self.v_hi = (p.u_max - self.u0) / self.u_scale
        q_diag = np.zeros(N_X)
        q_diag[2] = w.altitude
        q_diag[3:6] = [w.speed, w.sideslip, w.heave]
        q_diag[6:8] = w.attitude
        q_diag[8] = w.heading
        q_diag[9:12] = w.rate
        self.q_diag, self.w_input = q_diag, w.input
        # Slack penalties as in the QP: state-bound slacks the controller's envelope weights
        # (protection.SLACK_WEIGHT, equal to LtvMpcQp's default), keep-out slacks the
        # controller's (1, w_avoid_slack). The peer keeps the speed, bank and pitch bounds at the
        # limits with one slack per stage, as the QP had them before the protections; it does not
        # mirror the QP's vertical-speed rows, per-component slacks and plan margins, nor the
        # command layer (fmu_src/mpc/protection.py) of the controller it is compared with.
        self.slack_w = tuple(signature(LtvMpcQp.__init__).parameters["slack_weight"].default)
        self.ko_w = (1.0, w.avoid_slack)
        self.soft_index = np.asarray(ref.qp.soft_index, int)[:3]
        self.soft_scale = np.asarray(ref.qp.soft_scale, float)[:3]
        self.soft_lo = np.array([lim.speed_min, -lim.bank_max, -lim.pitch_max])
        self.soft_hi = np.array([lim.speed_max, lim.bank_max, lim.pitch_max])
        assert list(self.soft_index) == [3, I_PHI, I_THETA]
        # Shift of the plan by one sample on the non-uniform grid (as the controller does).
        t_new = np.minimum(self.tau_all + self.Ts, self.tau_all[-1])
        self._sh_i = np.clip(np.searchsorted(self.tau_all, t_new, side="right") - 1, 0, self.N - 1)
        span = self.tau_all[self._sh_i + 1] - self.tau_all[self._sh_i]
        self._sh_w = np.clip((t_new - self.tau_all[self._sh_i]) / span, 0.0, 1.0)
        self._sh_u = np.clip(np.searchsorted(self.tau_all, t_new[:-1] + 1e-12, side="right") - 1, 0, self.N - 1)
        self._sh_node = np.clip(
            np.round(np.interp(t_new[1:], self.tau_all, np.arange(self.N + 1))).astype(int), 1, self.N
        )
        t0 = time.perf_counter()
        self.compile_time, self.compiled_from_cache = 0.0, False
        self._nom = STATE_NOMINAL if self.opt.scaling == "manual" else np.ones(N_X)
        if build:
            self._build()
        self.build_time = time.perf_counter() - t0
        self.reset()

    # --- the NLP --------------------------------------------------------------------------
    def _stage_function(self) -> ca.Function:
        """One shooting interval: constraints ``[dyn (12), soft (6), keep-out (K)]`` and its cost."""
        K, p = MAX_OBSTACLES, self.airframe
        nom = ca.DM(self._nom)
        x_prev = ca.SX.sym("x_prev", N_X)  # physical units
        v = ca.SX.sym("v", N_U)
        xs = ca.SX.sym("xs", N_X)  # scaled decision
        s_ = ca.SX.sym("s")
        a_ = ca.SX.sym("a")
        ref = ca.SX.sym("ref", N_X)
        uref = ca.SX.sym("uref", N_U)
        obs = ca.SX.sym("obs", 3 * K)
        zmask = ca.SX.sym("zmask", K)
        dt = ca.SX.sym("dt")
        u_phys = ca.DM(self.u0) + ca.DM(self.u_scale) * v
        xn = x_prev
        h = dt / self.opt.rk4_substeps
        for _ in range(self.opt.rk4_substeps):
            k1 = dynamics(xn, u_phys, p)
            k2 = dynamics(xn + 0.5 * h * k1, u_phys, p)
            k3 = dynamics(xn + 0.5 * h * k2, u_phys, p)
            k4 = dynamics(xn + h * k3, u_phys, p)
            xn = xn + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        x = xs * nom
        g = [(x - xn) / nom]
        for idx, sc in zip(self.soft_index, self.soft_scale):
            g += [x[int(idx)] - sc * s_, x[int(idx)] + sc * s_]  # <= hi, >= lo
        for i in range(K):
            d = x[0:3] - obs[3 * i : 3 * i + 3]
            g.append(ca.sqrt(d[0] ** 2 + d[1] ** 2 + zmask[i] * d[2] ** 2 + 1e-2) + a_)
        e = x - ref
        du = v - uref
        J = dt * (0.5 * ca.sum1(ca.DM(self.q_diag) * e**2) + 0.5 * self.w_input * ca.sum1(du**2))
        J += 0.5 * self.slack_w[0] * s_**2 + self.slack_w[1] * s_ + 0.5 * self.ko_w[0] * a_**2 + self.ko_w[1] * a_
        return ca.Function("stage", [x_prev, v, xs, s_, a_, ref, uref, obs, zmask, dt], [ca.vertcat(*g), J])

    def _build(self) -> None:
        N, K = self.N, MAX_OBSTACLES
        self._nom = STATE_NOMINAL if self.opt.scaling == "manual" else np.ones(N_X)
        stage = self._stage_function()
        n_stage = N_U + N_X + 2  # decision vector per stage: [v_j, x_{j+1} (scaled), s_{j+1}, a_{j+1}]
        self._n_stage = n_stage
        n_s = len(self.soft_index)
        self._n_gs = n_gs = N_X + 2 * n_s + K
        n_par = N_X + N * (N_X + N_U + 3 * K) + K
        if self.opt.graph == "map":  # MX graph calling the stage function N times (compact derivatives)
            w = ca.MX.sym("w", n_stage * N)
            par = ca.MX.sym("p", n_par)
        else:  # one flat SX graph (every stage inlined)
            w = ca.SX.sym("w", n_stage * N)
            par = ca.SX.sym("p", n_par)
        W = ca.reshape(w, n_stage, N)
        x0 = par[0:N_X]
        o = N_X
        REF = ca.reshape(par[o : o + N * N_X], N_X, N)
        o += N * N_X
        UREF = ca.reshape(par[o : o + N * N_U], N_U, N)
        o += N * N_U
        OBS = ca.reshape(par[o : o + N * 3 * K], 3 * K, N)
        o += N * 3 * K
        ZM = ca.repmat(par[o : o + K], 1, N)
        V = W[0:N_U, :]
        XS = W[N_U : N_U + N_X, :]
        S = W[N_U + N_X, :]
        A = W[N_U + N_X + 1, :]
        X = XS * ca.repmat(ca.DM(self._nom), 1, N)
        XP = ca.horzcat(x0, X[:, : N - 1])
        DT = ca.DM(self.dt).T
        if self.opt.graph == "map":
            G, Jv = stage.map(N, "serial")(XP, V, XS, S, A, REF, UREF, OBS, ZM, DT)
        else:
            outs = [
                stage(XP[:, j], V[:, j], XS[:, j], S[j], A[j], REF[:, j], UREF[:, j], OBS[:, j], ZM[:, j], DT[j])
                for j in range(N)
            ]
            G = ca.horzcat(*[q[0] for q in outs])
            Jv = ca.horzcat(*[q[1] for q in outs])
        nlp = {"x": w, "p": par, "f": ca.sum2(Jv), "g": ca.vec(G)}
        self.solver = ca.nlpsol("peer", "ipopt", nlp, self.opt.ipopt_options())
        self.compile_time = 0.0
        self.compiled_from_cache = False
        if self.opt.compile == "codegen":
            self.solver = self._codegen(self.solver)
        self.n_w, self.n_g = n_stage * N, n_gs * N

        # Fixed bounds, stage-major as the decision and constraint vectors.
        lbw = np.full((N, n_stage), -np.inf)
        ubw = np.full((N, n_stage), np.inf)
        lbw[:, :N_U], ubw[:, :N_U] = self.v_lo, self.v_hi
        lbw[:, N_U + N_X :] = 0.0
        self._lbw, self._ubw = lbw.ravel(), ubw.ravel()
        lbg = np.full((N, n_gs), -np.inf)
        ubg = np.full((N, n_gs), np.inf)
        lbg[:, :N_X] = ubg[:, :N_X] = 0.0
        ubg[:, N_X : N_X + 2 * n_s : 2] = self.soft_hi
        lbg[:, N_X + 1 : N_X + 2 * n_s : 2] = self.soft_lo
        self._lbg, self._ubg = lbg, ubg.ravel()
        self._ko = slice(N_X + 2 * n_s, n_gs)

    def _codegen(self, solver: ca.Function) -> ca.Function:
        """C code of the NLP functions, compiled (or found in the cache), loaded back into IPOPT."""
        cache = Path(self.opt.cache_dir or Path(tempfile.gettempdir()) / "uavmpc-peer-cache")
        cache.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory() as tmp:
            cwd = os.getcwd()
            try:
                os.chdir(tmp)
                solver.generate_dependencies("peer_nlp.c")
            finally:
                os.chdir(cwd)
            src = Path(tmp, "peer_nlp.c").read_bytes()
            key = hashlib.sha256(src + " ".join(self.opt.cflags).encode() + ca.__version__.encode()).hexdigest()[:16]
            lib = cache / f"peer_nlp_{key}.so"
            if lib.exists():
                self.compiled_from_cache = True
            else:
                t0 = time.perf_counter()
                cc = os.environ.get("CC", "cc")
                part = lib.with_suffix(f".{os.getpid()}.part")
                subprocess.run(
                    [cc, *self.opt.cflags, "-fPIC", "-shared", str(Path(tmp, "peer_nlp.c")), "-o", str(part), "-lm"],
                    check=True,
                    capture_output=True,
                )
                part.replace(lib)
                self.compile_time = time.perf_counter() - t0
        return ca.nlpsol("peer", "ipopt", str(lib), self.opt.ipopt_options())

    # --- state ----------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the plan, the multipliers and the mission progress."""
        self.guidance: WaypointGuidance | None = None
        self.plan_X: np.ndarray | None = None  # (N+1, 12) relative positions
        self.plan_V: np.ndarray | None = None  # (N, 6)
        self.plan_S: np.ndarray | None = None  # (N, 2) slacks
        self.lam_g: np.ndarray | None = None
        self.lam_x: np.ndarray | None = None
        self.plan_age = 0

    def _shift(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        i, w = self._sh_i, self._sh_w[:, None]
        X = (1.0 - w) * self.plan_X[i] + w * self.plan_X[i + 1]
        V = self.plan_V[self._sh_u]
        S = self.plan_S[self._sh_node - 1]
        X[:, POS] -= X[0, POS]
        X[:, I_PSI] += 2 * np.pi * np.round((x0[I_PSI] - X[0, I_PSI]) / (2 * np.pi))
        X[0] = x0
        return X, V, S

    # --- the sample -----------------------------------------------------------------------
    def problem(self, x: np.ndarray, obstacles: np.ndarray | None):
        """The data of one sample, in the frame of the current position.

        Runs the guidance (which keeps the mission progress).

        Returns
        -------
        x0 : numpy.ndarray, shape (12,)
            The state with zero position.
        ref : numpy.ndarray, shape (N, 12)
            State references at nodes 1..N (relative altitude; north/east not weighted).
        uref : numpy.ndarray, shape (N, 6)
            Scaled input references at nodes 0..N-1.
        obs : numpy.ndarray, shape (N, 8, 3)
            Predicted obstacle centres at nodes 1..N, relative; far away for inactive slots.
        zmask : numpy.ndarray, shape (8,)
            0 for a cylinder (horizontal distance), else 1.
        keep : numpy.ndarray, shape (N, 8)
            Keep-out radius (object radius + safety distance + margin), ``-inf`` if inactive.
        v_n : numpy.ndarray, shape (3,)
            NED velocity (for a cold-start guess).
        """
        from plant.dynamics import rotation_nb

        N, K = self.N, MAX_OBSTACLES
        if self.guidance is None:
            self.guidance = WaypointGuidance(self.waypoints, self.guid_cfg, x[POS], float(x[I_PSI]), self.fly_over)
        gd = self.guidance
        gd.update(x[POS])
        v_n = rotation_nb(*x[EUL]) @ x[VEL]
        psi_cmd, z_target, _ = gd.commands(x[POS], v_n, float(x[I_PSI]))
        # Everything relative to the current position; the references are computed in the
        # absolute frame (the guidance's algebra is frame-free) and shifted. (Calm air: the
        # benchmark flies no wind.)
        ref = gd.references(x, psi_cmd, z_target, self.tau, gd.path_ahead(x[POS], v_n, self.tau))
        ref[:, POS] -= x[POS]
        ref[:, 0:2] = 0.0
        x0 = x.copy()
        x0[POS] = 0.0
        uref = np.tile((self.u_trim - self.u0) / self.u_scale, (N, 1))
        a = self.airframe
        uref[:, 2] = (-a.mass * a.g * np.cos(ref[:, I_THETA]) / np.cos(ref[:, I_PHI]) - self.u0[2]) / self.u_scale[2]
        o_full = np.zeros((N, K, 3))
        o_full[:, :, 2] = 1e6  # far away for inactive slots (their rows are off anyway)
        zmask = np.ones(K)
        keep = np.full((N, K), -np.inf)
        if obstacles is not None and self.avoid:
            raw = np.asarray(obstacles, float).reshape(K, 9)
            on = (raw[:, 0] > 0.5) & np.all(np.isfinite(raw), axis=1) & (raw[:, 8] >= 0.0)
            # Centres relative to the aircraft, predicted at constant velocity to nodes 1..N.
            rel = raw[on, 2:5] - x[POS]
            o_full[:, on] = rel[None, :, :] + self.tau[:, None, None] * raw[on, 5:8][None, :, :]
            zmask[on] = np.where(raw[on, 1].astype(int) == 1, 0.0, 1.0)
            keep[:, on] = (raw[on, 8] + self.clearance)[None, :]
        return x0, ref, uref, o_full, zmask, keep, v_n

    def step(self, t: float, x: np.ndarray, obstacles: np.ndarray | None = None) -> PeerResult:
        """One NMPC sample: guidance, references, warm start, IPOPT, first move.

        Parameters
        ----------
        t : float
            Time, s.
        x : numpy.ndarray, shape (12,)
            Measured state.
        obstacles : numpy.ndarray, shape (8, 9), optional
            Obstacle slots as for the controller.
        """
        t_start = time.perf_counter()
        x = np.asarray(x, float)
        N = self.N
        x0, ref, uref, o_full, zmask, ko_lb, v_n = self.problem(x, obstacles)
        a = self.airframe
        lbg = self._lbg.copy()
        lbg[:, self._ko] = ko_lb
        params = np.concatenate([x0, ref.ravel(), uref.ravel(), o_full.ravel(), zmask])

        warm = self.plan_X is not None and self.plan_age == 0
        if warm:
            X, V, S = self._shift(x0)
        else:  # straight flight at the current velocity, inputs at their reference
            X = np.tile(x0, (N + 1, 1))
            X[:, 0:3] += np.outer(self.tau_all, v_n)
            V = uref.copy()
            S = np.zeros((N, 2))
        w0 = np.concatenate([V, X[1:] / self._nom, S], axis=1).ravel()
        args = {"x0": w0, "p": params, "lbx": self._lbw, "ubx": self._ubw, "lbg": lbg.ravel(), "ubg": self._ubg}
        if warm and self.opt.warm_start and self.lam_g is not None:
            lam_g = self.lam_g.reshape(N, self._n_gs)[self._sh_node - 1].ravel()
            lam_x = self.lam_x.reshape(N, self._n_stage)[self._sh_node - 1].ravel()
            args.update(lam_g0=lam_g, lam_x0=lam_x)
        t_call = time.perf_counter()
        sol = self.solver(**args)
        call_time = time.perf_counter() - t_call
        stats = self.solver.stats()
        status = str(stats.get("return_status", "?"))
        z = np.asarray(sol["x"]).ravel()
        ok = status in SOLVED_STATUSES and bool(np.all(np.isfinite(z)))
        W = z.reshape(N, self._n_stage)
        out = PeerResult(
            u=np.clip(self.u_trim, a.u_min, a.u_max),
            success=ok,
            return_status=status,
            iterations=int(stats.get("iter_count", 0)),
            solve_time=float(stats.get("t_wall_total", call_time)),
            call_time=call_time,
            step_time=0.0,
        )
        if ok:
            Xs = np.empty((N + 1, N_X))
            Xs[0] = x0
            Xs[1:] = W[:, N_U : N_U + N_X] * self._nom
            self.plan_X, self.plan_V, self.plan_S = Xs, W[:, :N_U].copy(), W[:, N_U + N_X :].copy()
            self.lam_g = np.asarray(sol["lam_g"]).ravel()
            self.lam_x = np.asarray(sol["lam_x"]).ravel()
            self.plan_age = 0
            out.u = np.clip(self.u0 + self.u_scale * self.plan_V[0], a.u_min, a.u_max)
            plan = Xs.copy()
            plan[:, POS] += x[POS]
            out.plan = plan
        elif self.plan_V is not None and self.plan_age + 1 < N:
            # The shifted previous plan, as the QP controller's fallback.
            self.plan_age += 1
            k = int(np.searchsorted(self.tau_all, self.plan_age * self.Ts + 1e-9, side="right") - 1)
            out.u = np.clip(self.u0 + self.u_scale * self.plan_V[min(k, N - 1)], a.u_min, a.u_max)
        else:
            self.plan_X = self.plan_V = self.plan_S = None
            self.lam_g = self.lam_x = None
        out.step_time = time.perf_counter() - t_start
        return out


def check_dynamics(n: int = 20, seed: int = 0) -> float:
    """Largest relative difference between :func:`dynamics` and :func:`plant.dynamics.f` at random states."""
    from plant.dynamics import f as plant_f
    from plant.params import AirframeParams

    p = AirframeParams()
    xs, us = ca.SX.sym("x", N_X), ca.SX.sym("u", N_U)
    fn = ca.Function("f", [xs, us], [dynamics(xs, us, p)])
    rng = np.random.default_rng(seed)
    worst = 0.0
    for _ in range(n):
        x = rng.normal(size=N_X) * np.array([100, 100, 100, 10, 3, 3, 0.5, 0.3, 2, 0.3, 0.3, 0.3])
        x[3] += 75.0
        u = rng.normal(size=N_U) * 100.0
        a = np.asarray(fn(x, u)).ravel()
        b = plant_f(x, u, p)
        worst = max(worst, float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b))))))
    return worst
