"""Sparse LTV-MPC quadratic program on OSQP: set up once, then value updates only.

Decision vector ``z = [x_1 .. x_N, u_0 .. u_{N-1}, s_1 .. s_N, a_1 .. a_N]`` with
``u`` the (scaled) input deviation the MPC solves for, ``s_j >= 0`` the slacks of node j
that soften its state bounds (one per softened component ``k``, so that no component's
violation buys another's) and ``a_j >= 0`` one slack per node that softens the keep-out
constraints of that node. The problem::

    min  sum_j (x_j - r_j)' Q_j (x_j - r_j) + (x_N - r_N)' P_N (x_N - r_N)
         + sum_j (u_j - ur_j)' R_j (u_j - ur_j) + sum_jk (w_s,k s_jk^2 + l_s,k s_jk)
         + sum_j (w_a a_j^2 + l_a a_j)
    s.t. x_{j+1} = Ad_j x_j + Bd_j u_j + e_j                (x_0 given)
         u_lo <= u_j <= u_hi
         lo_jk - sc_k s_jk <= y_jk <= hi_jk + sc_k s_jk     (soft state bounds)
         n_ij' x_j[pos] + a_j >= b_ij                        (keep-out, i = 1..K)
         s_jk >= 0, a_j >= 0

where ``y_jk`` is the state ``x_j[i_k]`` or, for a rate component, its mean rate over the step
``(x_j[i_k] - x_{j-1}[i_k]) / dt_{j-1}`` (:class:`fmu_src.mpc.qp_layout.QpLayout`).

The sparsity pattern of every matrix is fixed at construction; a solve only
writes values (``Ad``, ``Bd``, references, bounds) into preallocated arrays through
precomputed index maps, then calls OSQP ``update`` and ``solve`` with the shifted
previous solution as warm start.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
import osqp
import scipy.sparse as sp

from fmu_src.mpc.qp_layout import QpLayout

_OSQP_INF = 1e30
#: Largest magnitude accepted in the values of one sample (matrices, vectors, references). The
#: QP works in metres, m/s and radians relative to the aircraft; anything larger is corrupt data,
#: and it is rejected before it reaches OSQP (whose own check accepts NaN in ``q`` and ``A``).
DATA_MAX = 1e9
#: Largest dual (in the equilibrated problem) kept as the next warm start. In normal flight the
#: largest is about 1.5e3 (the exact penalties of the soft constraints); a glitched sample can
#: leave duals of 1e10 that then make every later solve hit the iteration cap.
DUAL_MAX = 1e6
#: Range of step sizes kept for the next solve; outside it the set-up value is restored.
RHO_RANGE = (1e-6, 1e6)
#: ``status_val`` of a sample whose values were rejected before or by OSQP (not an OSQP code).
STATUS_INVALID_DATA = -100


class OsqpStatus(IntEnum):
    """OSQP's solver status codes (``info.status_val``; ``osqp.SolverStatus`` in osqp >= 1.0)."""

    SOLVED = 1
    SOLVED_INACCURATE = 2
    PRIMAL_INFEASIBLE = 3
    PRIMAL_INFEASIBLE_INACCURATE = 4
    DUAL_INFEASIBLE = 5
    DUAL_INFEASIBLE_INACCURATE = 6
    MAX_ITER_REACHED = 7
    TIME_LIMIT_REACHED = 8
    NON_CVX = 9
    SIGINT = 10
    UNSOLVED = 11


#: Statuses whose primal is used: converged, or stopped early (then only if it meets the dynamics).
USABLE = frozenset(
    {OsqpStatus.SOLVED, OsqpStatus.SOLVED_INACCURATE, OsqpStatus.MAX_ITER_REACHED, OsqpStatus.TIME_LIMIT_REACHED}
)
#: Statuses of an unconverged iterate, used only if it satisfies the dynamics.
UNCONVERGED = frozenset({OsqpStatus.MAX_ITER_REACHED, OsqpStatus.TIME_LIMIT_REACHED})


#: OSQP settings of every solve (``settings`` of :class:`LtvMpcQp` override them).
OSQP_SETTINGS: dict = dict(
    verbose=False,
    warm_starting=True,
    polishing=False,
    # Tolerances of the equilibrated problem. 2e-3 against OSQP's default 1e-3: on B1 the
    # median solve takes 10 iterations instead of 20 (0.51 against 0.95 ms) and the closed
    # loops do not change (B1 minimum separation 164.8 against 164.9 m; the 15 encounter
    # scenarios pass with 164.3-165.0 m against 164.4-165.0 m, the same waypoints and
    # speed deviations within 0.1 percentage points). The first input is re-solved every
    # sample, so the slack in a single solve does not accumulate.
    eps_abs=2e-3,
    eps_rel=2e-3,
    max_iter=400,
    adaptive_rho=True,
    # A fixed adaptation interval: the default (0) times the iterations, which makes
    # the iterates depend on the machine's load and a restored state irreproducible.
    adaptive_rho_interval=25,
    scaling=0,  # see LtvMpcQp._equilibrate
    # Warm-started solves converge in 10-20 iterations: checking every 5th (measured on
    # B1: 15 instead of 20 at the median, 0.15 ms less per sample) costs less than it saves.
    check_termination=5,
)


@dataclass
class QpResult:
    """Outcome of one QP solve.

    Attributes
    ----------
    status : str
        OSQP status text, or why the sample's values were rejected.
    status_val : int
        OSQP status code (:class:`OsqpStatus`), or
        :data:`STATUS_INVALID_DATA` when the values were rejected and nothing was solved.
    ok : bool
        A usable solution (solved, or solved inaccurately / max-iter with a finite
        primal that satisfies the dynamics).
    X : numpy.ndarray, shape (N + 1, n_x)
        Predicted states including ``x_0``.
    U : numpy.ndarray, shape (N, n_u)
        Decision inputs.
    slack : numpy.ndarray, shape (N, n_soft)
        State-bound slacks, in slack units (``soft_scale``), per node and softened component.
    keepout_slack : numpy.ndarray, shape (N,)
        Keep-out slacks, m.
    iterations : int
    solve_time : float
        OSQP's own solve time, s.
    update_time : float
        Wall time of writing the values into OSQP (including its refactorisation), s.
    """

    status: str
    status_val: int
    ok: bool
    X: np.ndarray
    U: np.ndarray
    slack: np.ndarray
    keepout_slack: np.ndarray
    iterations: int
    solve_time: float
    update_time: float = 0.0


class LtvMpcQp:
    """Condensing-free LTV-MPC QP with a fixed sparsity pattern.

    Parameters
    ----------
    n_x, n_u, N : int
        State and input sizes, horizon steps.
    Q : numpy.ndarray, shape (N, n_x)
        Diagonal state weights of nodes 1..N.
    R : numpy.ndarray, shape (N, n_u)
        Diagonal input weights of nodes 0..N-1.
    u_lo, u_hi : numpy.ndarray, shape (n_u,)
        Input bounds (``-inf``/``inf`` allowed).
    P_N : numpy.ndarray, shape (n_x, n_x), optional
        Full terminal weight replacing ``diag(Q[N-1])``.
    soft_index : sequence of int
        The state of each softened component (may be empty).
    soft_scale : numpy.ndarray, shape (len(soft_index),)
        Units of one slack unit for each softened component.
    slack_weight : tuple of (float or numpy.ndarray of shape (len(soft_index),))
        ``(quadratic, linear)`` penalty of one slack unit of the state bounds, for every
        component or per component.
    soft_rate : sequence of bool, optional
        Per softened component: it bounds the state's mean rate over each step (True) instead
        of the state (:class:`fmu_src.mpc.qp_layout.QpLayout`).
    dt : numpy.ndarray, shape (N,), optional
        Step lengths, s; needed with a rate component.
    n_keepout : int
        Keep-out rows per node (``K``); 0 for none. Rows with ``b = -inf`` are inactive.
    keepout_slack_weight : tuple of float
        ``(quadratic, linear)`` penalty of the keep-out slacks; the linear (exact) part
        must exceed the constraint multipliers for the constraints to give way only when
        they cannot be met.
    pos_index : tuple of int
        The three state components the keep-out normals multiply (position).
    nominal : tuple of numpy.ndarray, optional
        Typical ``(Ad, Bd)``, shapes (N, n_x, n_x) and (N, n_x, n_u), from which the fixed
        problem scaling is computed (identity dynamics blocks if omitted).
    settings : dict
        Extra OSQP settings.
    ad_mask, bd_mask : numpy.ndarray of bool, shapes (n_x, n_x) and (n_x, n_u), optional
        The entries of ``Ad_j`` and ``Bd_j`` in the pattern (all by default); a sample with a
        non-zero elsewhere is rejected (:class:`fmu_src.mpc.qp_layout.QpLayout`).
    """

    def __init__(
        self,
        n_x: int,
        n_u: int,
        N: int,
        Q: np.ndarray,
        R: np.ndarray,
        u_lo: np.ndarray,
        u_hi: np.ndarray,
        P_N: np.ndarray | None = None,
        soft_index: tuple[int, ...] = (),
        soft_scale: np.ndarray | None = None,
        slack_weight: tuple[float, float] = (1e4, 1e3),
        n_keepout: int = 0,
        keepout_slack_weight: tuple[float, float] = (1.0, 1e4),
        pos_index: tuple[int, int, int] = (0, 1, 2),
        settings: dict | None = None,
        nominal: tuple[np.ndarray, np.ndarray] | None = None,
        soft_rate: tuple[bool, ...] | None = None,
        dt: np.ndarray | None = None,
        ad_mask: np.ndarray | None = None,
        bd_mask: np.ndarray | None = None,
    ) -> None:
        self.n_x, self.n_u, self.N = n_x, n_u, N
        self.soft_index = np.asarray(soft_index, int)
        self.soft_scale = np.ones(len(self.soft_index)) if soft_scale is None else np.asarray(soft_scale, float)
        L = self.layout = QpLayout(
            n_x, n_u, N, self.soft_index, self.soft_scale, n_keepout, pos_index, soft_rate, dt, ad_mask, bd_mask
        )
        self.n_soft = L.n_soft
        # Rate components bound (x_1 - x_0) / dt_0 at node 1: the known x_0 moves to the bounds.
        self._rate_k = np.flatnonzero(L.soft_rate)
        self._rate_x0 = 0.0 if dt is None else 1.0 / float(np.asarray(dt)[0])
        self._soft_lo = np.full((N, self.n_soft), -_OSQP_INF)
        self._soft_hi = np.full((N, self.n_soft), _OSQP_INF)
        self.ix, self.iu, self.isl, self.ia, self.n_z, self.n_c = L.ix, L.iu, L.isl, L.ia, L.n_z, L.n_c
        self.n_ko = L.n_ko
        self.r_dyn, self.r_u, self.r_soft, self.r_ko, self.r_slack = L.r_dyn, L.r_u, L.r_soft, L.r_ko, L.r_slack
        self._pos_K = L.pos_K
        # The entries of -Ad_j (j >= 1) and -Bd_j in the pattern: where they go, and which they are.
        # As flat indices into Ad[1:] and Bd (a take per sample, cheaper than a boolean mask), and the ones left out.
        pa, pb = L.pos_A.ravel(), L.pos_B.ravel()
        self._in_A, self._in_B = np.flatnonzero(pa >= 0), np.flatnonzero(pb >= 0)
        self._out_A, self._out_B = np.flatnonzero(pa < 0), np.flatnonzero(pb < 0)
        self._at_A, self._at_B = pa[self._in_A], pb[self._in_B]

        # --- cost: P is constant, q is updated ------------------------------------------------
        self._Q = np.asarray(Q, float).reshape(N, n_x).copy()
        self._R = np.asarray(R, float).reshape(N, n_u).copy()
        self._P_N = np.diag(self._Q[-1]) if P_N is None else np.asarray(P_N, float)
        P = L.cost_matrix(self._Q, self._R, self._P_N, slack_weight[0], keepout_slack_weight[0])
        self._slack_lin = np.tile(np.broadcast_to(np.asarray(slack_weight[1], float), (self.n_soft,)), N)
        self._ko_lin = keepout_slack_weight[1]

        # --- constraints: the layout's pattern; a sample writes values only ---------------------
        A = L.A
        self._Ax = A.data.copy()
        self._A = A.copy()  # unscaled values, for the residual check

        self._q = np.zeros(self.n_z)
        self._q[self.isl : self.ia] = self._slack_lin
        self._q[self.ia :] = self._ko_lin
        self._l = np.full(self.n_c, -_OSQP_INF)
        self._u = np.full(self.n_c, _OSQP_INF)
        self._l[self.r_u[0] : self.r_u[1]] = np.tile(np.maximum(u_lo, -_OSQP_INF), N)
        self._u[self.r_u[0] : self.r_u[1]] = np.tile(np.minimum(u_hi, _OSQP_INF), N)
        self._l[self.r_slack[0] : self.r_slack[1]] = 0.0

        P_s, A_s = self._equilibrate(P, A, nominal)
        opts = dict(OSQP_SETTINGS)
        opts.update(settings or {})
        self.solver = osqp.OSQP()
        q_s, l_s, u_s = self._scaled_vectors()
        self.solver.setup(P_s, q_s, A_s, l_s, u_s, **opts)
        self._rho0 = float(opts.get("rho", 0.1))
        self.reset_warm_start()

    def _equilibrate(
        self, P: sp.csc_matrix, A: sp.csc_matrix, nominal: tuple[np.ndarray, np.ndarray] | None
    ) -> tuple[sp.csc_matrix, sp.csc_matrix]:
        """Fixed equilibration (Ruiz) of the KKT matrix from nominal values; the scaled ``P`` and ``A``.

        OSQP's own scaling is off: it would be recomputed from every update (costly) and would
        make the iterates depend on the history of updates, so that a restored state could not
        reproduce them bit for bit. Sets the variable, constraint and cost scalings ``_D``,
        ``_E``, ``_c`` and the factors ``_fA`` that scale the values of ``A``.
        """
        A_nom = A.copy()
        if nominal is not None:
            A_nom.data[self._at_A] = -np.asarray(nominal[0], float)[1:].ravel()[self._in_A]
            A_nom.data[self._at_B] = -np.asarray(nominal[1], float).ravel()[self._in_B]
        A_nom.data[self._pos_K] = 1.0 / np.sqrt(3.0)
        self._D, self._E, self._c = _ruiz(P, A_nom)
        P_cols = np.repeat(np.arange(self.n_z), np.diff(P.indptr))
        P_s = P.copy()
        P_s.data = self._c * P.data * self._D[P.indices] * self._D[P_cols]
        A_cols = np.repeat(np.arange(self.n_z), np.diff(A.indptr))
        self._fA = self._E[A.indices] * self._D[A_cols]
        A_s = A.copy()
        A_s.data = A.data * self._fA
        return P_s, A_s

    # --- solver memory (part of the controller's saved state) -----------------------------------
    def reset_warm_start(self) -> None:
        """Forget the duals and the adapted step size (as a freshly set-up solver)."""
        self.y = np.zeros(self.n_c)
        self.rho = self._rho0
        self._rho_good = self._rho0
        self.solver.update_settings(rho=self.rho)

    def forget_duals(self) -> None:
        """After a failed, rejected or suspect sample: zero duals, and the step size of the last
        converged solve (the set-up value would be far off in flight: measured 15-20 against 0.1,
        and with it the solves after a glitch ran into the iteration cap)."""
        self.y = np.zeros(self.n_c)
        if self.rho != self._rho_good:
            self.rho = self._rho_good
            self.solver.update_settings(rho=self.rho)

    def get_memory(self) -> dict:
        """Duals and step size that the next solve starts from, JSON-serialisable."""
        return {"y": self.y.tolist(), "rho": self.rho, "rho_good": self._rho_good}

    def set_memory(self, m: dict) -> None:
        """Restore :meth:`get_memory`."""
        self.y = np.asarray(m["y"], float)
        self.rho = float(m["rho"])
        self._rho_good = float(m.get("rho_good", self.rho))
        self.solver.update_settings(rho=self.rho)

    def set_keepout(self, normals: np.ndarray, lower: np.ndarray) -> None:
        """Set the keep-out rows for the next solve.

        Parameters
        ----------
        normals : numpy.ndarray, shape (N, K, 3)
            ``n_ij`` multiplying the position of node j (nodes 1..N).
        lower : numpy.ndarray, shape (N, K)
            ``b_ij``; ``-inf`` makes a row inactive.
        """
        self._Ax[self._pos_K] = np.where(np.isfinite(lower)[..., None], normals, 0.0)
        a, b = self.r_ko
        self._l[a:b] = np.maximum(lower.ravel(), -_OSQP_INF)

    def set_soft_bounds(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """Set the soft state bounds, arrays of shape (len(soft_index),) or (N, len(soft_index)).

        Row ``j`` bounds node ``j + 1``; for a rate component, the rate over the step into it.
        """
        n_soft = self.n_soft
        self._soft_lo = np.array(np.broadcast_to(lo, (self.N, n_soft)), float)
        self._soft_hi = np.array(np.broadcast_to(hi, (self.N, n_soft)), float)
        a, _ = self.r_soft
        self._u[a : a + 2 * self.N * n_soft : 2] = self._soft_hi.ravel()
        self._l[a + 1 : a + 2 * self.N * n_soft : 2] = self._soft_lo.ravel()

    def solve(
        self,
        Ad: np.ndarray,
        Bd: np.ndarray,
        e: np.ndarray,
        x0: np.ndarray,
        x_ref: np.ndarray,
        u_ref: np.ndarray,
        warm_U: np.ndarray | None = None,
        warm_X: np.ndarray | None = None,
    ) -> QpResult:
        """Write the values of one sample and solve.

        Parameters
        ----------
        Ad : numpy.ndarray, shape (N, n_x, n_x)
        Bd : numpy.ndarray, shape (N, n_x, n_u)
        e : numpy.ndarray, shape (N, n_x)
            Affine term of each step.
        x0 : numpy.ndarray, shape (n_x,)
        x_ref : numpy.ndarray, shape (N, n_x)
            References of nodes 1..N.
        u_ref : numpy.ndarray, shape (N, n_u)
        warm_U, warm_X : numpy.ndarray, optional
            Primal warm start (shifted previous plan), shapes (N, n_u) and (N, n_x).
        """
        t0 = time.perf_counter()
        N, n_x, n_u = self.N, self.n_x, self.n_u
        bad = _first_bad(Ad=Ad, Bd=Bd, e=e, x0=x0, x_ref=x_ref, u_ref=u_ref)
        if bad is None and warm_U is not None and warm_X is not None:
            bad = _first_bad(warm_U=warm_U, warm_X=warm_X)
        if bad is None:
            bad = self._keepout_bad()
        if bad is None and (Ad[1:].ravel()[self._out_A].any() or Bd.ravel()[self._out_B].any()):
            bad = "Ad or Bd has non-zeros outside the QP's sparsity pattern (fmu_src.mpc.prediction.qp_pattern)"
        if bad is not None:
            return self._rejected(f"invalid data: {bad}", x0, time.perf_counter() - t0)
        rhs = self._write_values(Ad, Bd, e, x0, x_ref, u_ref)
        q_s, l_s, u_s = self._scaled_vectors()
        code = self._update_solver(q_s, l_s, u_s, self._Ax * self._fA)
        if code != 0:
            return self._rejected(f"OSQP rejected the data update (exit code {code})", x0, time.perf_counter() - t0)
        # Warm start from the shifted plan (primal) and the last duals, explicitly, so that a
        # restored state reproduces the same iterations.
        z = np.zeros(self.n_z)
        if warm_U is not None and warm_X is not None:
            z[self.ix : self.iu] = warm_X.ravel()
            z[self.iu : self.isl] = warm_U.ravel()
        self.solver.warm_start(x=z / self._D, y=self._c * self.y / self._E)
        t_update = time.perf_counter() - t0
        x_s, y_s, info = self._solve_raw()
        status_val = int(info.status_val)
        self._keep_memory(status_val, y_s, info)
        z = x_s * self._D
        finite = z.size == self.n_z and bool(-DATA_MAX <= z.min() and z.max() <= DATA_MAX)  # NaN fails too
        ok = finite and status_val in USABLE
        if ok and status_val in UNCONVERGED:
            # An unconverged ADMM iterate is used only if it satisfies the dynamics.
            Az = self._eval_dyn_residual(z, rhs)
            ok = Az < 1e-2
        if not finite:
            z = np.zeros(self.n_z)
        X = np.empty((N + 1, n_x))
        X[0] = x0
        X[1:] = z[self.ix : self.iu].reshape(N, n_x)
        return QpResult(
            status=str(info.status),
            status_val=status_val,
            ok=ok,
            X=X,
            U=z[self.iu : self.isl].reshape(N, n_u),
            slack=z[self.isl : self.ia].reshape(N, self.n_soft),
            keepout_slack=z[self.ia :],
            iterations=int(info.iter),
            update_time=t_update,
            solve_time=float(info.solve_time),
        )

    def _write_values(
        self, Ad: np.ndarray, Bd: np.ndarray, e: np.ndarray, x0: np.ndarray, x_ref: np.ndarray, u_ref: np.ndarray
    ) -> np.ndarray:
        """Write one sample's dynamics and references through the layout's index maps (unscaled).

        Returns
        -------
        numpy.ndarray, shape (N, n_x)
            Right-hand side of the dynamics rows (``e``, with ``Ad_0 x_0`` in the first).
        """
        self._Ax[self._at_A] = -Ad[1:].ravel()[self._in_A]
        self._Ax[self._at_B] = -Bd.ravel()[self._in_B]
        rhs = e.copy()
        # Ad_0 x_0 summed in column order (a cumulative sum, not BLAS): the native QP's sum, bit for bit.
        rhs[0] += np.cumsum(Ad[0] * x0, axis=1)[:, -1]
        a, b = self.r_dyn
        self._l[a:b] = rhs.ravel()
        self._u[a:b] = rhs.ravel()
        if self._rate_k.size:  # rate rows of node 1: x_1 / dt_0 within the bounds + x_0 / dt_0
            rows = self.r_soft[0] + 2 * self._rate_k
            shift = x0[self.soft_index[self._rate_k]] * self._rate_x0
            self._u[rows] = self._soft_hi[0, self._rate_k] + shift
            self._l[rows + 1] = self._soft_lo[0, self._rate_k] + shift
        qx = -(self._Q * x_ref)
        qx[-1] = -(self._P_N @ x_ref[-1])
        self._q[self.ix : self.iu] = qx.ravel()
        self._q[self.iu : self.isl] = -(self._R * u_ref).ravel()
        return rhs

    def _keep_memory(self, status_val: int, y_s: np.ndarray, info: object) -> None:
        """Keep the duals and step size of a healthy solve as the next warm start, else forget them.

        Only a converged solve with sane duals and step size seeds the next one: the duals of
        an unconverged or glitched sample can be finite yet huge, and then every later solve
        runs into the iteration cap (a controller stuck in its fallback for good). Keeping the
        duals of unconverged but sane solves was measured too: recovery after a phantom
        intruder took longer (up to 10 samples against 5).
        """
        rho = float(info.rho_estimate)
        healthy = (
            status_val == OsqpStatus.SOLVED
            and y_s.size == self.n_c
            and bool(-DUAL_MAX <= y_s.min() and y_s.max() <= DUAL_MAX)  # NaN fails too
            and RHO_RANGE[0] <= rho <= RHO_RANGE[1]
        )
        if not healthy:
            self.forget_duals()
            return
        self.y = y_s * self._E / self._c
        # Keep the step size a known value, so that the solver holds exactly the memory
        # (x, y, rho) that get_memory() reports and a restored copy repeats the iterations:
        # if OSQP adapted it inside the solve, or its estimate moved by more than the
        # adaptation tolerance, apply the estimate explicitly (a refactorisation, so only
        # then).
        if info.rho_updates > 0 or not (self.rho / 5.0 <= rho <= self.rho * 5.0):
            self.rho = rho
            self.solver.update_settings(rho=rho)
        self._rho_good = self.rho

    def _update_solver(self, q: np.ndarray, lower: np.ndarray, upper: np.ndarray, Ax: np.ndarray) -> int:
        """New vectors and matrix values (then OSQP refactorises); OSQP's exit code, 0 if accepted.

        osqp's ``OSQP.update`` clips the bounds (ours are within +-1e30 already) and keeps a
        copy of everything for its derivatives (unused here): about 0.07 ms per sample on B1.
        When the extension's own update methods are there (osqp 1.x), they are called directly.
        """
        raw = self._raw_solver
        if raw is None:
            try:
                self.solver.update(q=q, l=lower, u=upper, Ax=Ax)
            except ValueError:  # osqp's wrapper raises on a rejected update
                return -1
            return 0
        code = int(raw.update_data_vec(q=q, l=lower, u=upper) or 0)
        if code == 0:
            code = int(raw.update_data_mat(P_x=None, P_i=None, A_x=Ax, A_i=None) or 0)
        return code

    def _keepout_bad(self) -> str | None:
        """Why the keep-out rows set for this sample are unusable, or None."""
        a, b = self.r_ko
        lower = self._l[a:b]
        if np.isnan(lower).any() or (lower > DATA_MAX).any():
            return "keep-out lower bounds must be finite (or -inf for an inactive row) and at most 1e9 m"
        return _first_bad(keepout_normals=self._Ax[self._pos_K])

    def _rejected(self, why: str, x0: np.ndarray, t_update: float) -> QpResult:
        """Result of a sample whose values never reached a solve; the next solve starts cold."""
        self.forget_duals()
        N, n_x, n_u = self.N, self.n_x, self.n_u
        X = np.zeros((N + 1, n_x))
        X[0] = x0
        return QpResult(
            status=why,
            status_val=STATUS_INVALID_DATA,
            ok=False,
            X=X,
            U=np.zeros((N, n_u)),
            slack=np.zeros((N, self.n_soft)),
            keepout_slack=np.zeros(N),
            iterations=0,
            solve_time=0.0,
            update_time=t_update,
        )

    def _solve_raw(self) -> tuple[np.ndarray, np.ndarray, object]:
        """OSQP solve: the (scaled) primal and dual solutions and OSQP's info.

        osqp's ``OSQP.solve`` also copies every info field into a new namespace and caches
        the result for its derivatives (unused here), about 0.02 ms per sample; with osqp
        1.x the extension is called directly.
        """
        raw = self._raw_solver
        if raw is None:
            res = self.solver.solve(raise_error=False)
            return np.asarray(res.x, float), np.asarray(res.y, float), res.info
        raw.solve()
        sol = raw.solution
        return np.asarray(sol.x, float), np.asarray(sol.y, float), raw.info

    @property
    def _raw_solver(self):
        raw = getattr(self.solver, "_solver", None)
        return raw if hasattr(raw, "update_data_vec") and hasattr(raw, "update_data_mat") else None

    def _eval_dyn_residual(self, z: np.ndarray, rhs: np.ndarray) -> float:
        """Max violation of the dynamics rows for a primal ``z``."""
        self._A.data[:] = self._Ax
        a, b = self.r_dyn
        return float(np.max(np.abs((self._A @ z)[a:b] - rhs.ravel())))

    def _scaled_vectors(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``q``, ``l``, ``u`` in the equilibrated problem (infinite bounds stay infinite)."""
        inf = _OSQP_INF
        l_s = np.where(self._l <= -inf, -inf, self._l * self._E)
        u_s = np.where(self._u >= inf, inf, self._u * self._E)
        return self._c * self._D * self._q, l_s, u_s


def _first_bad(**arrays: np.ndarray) -> str | None:
    """Name of the first array with a non-finite entry or one beyond :data:`DATA_MAX`, or None."""
    for name, a in arrays.items():
        a = np.asarray(a, float).ravel()
        # One dot product per array (this runs every sample): NaN and inf propagate, and a sum
        # of squares within DATA_MAX^2 bounds every entry; only a failure looks closer.
        with np.errstate(over="ignore", invalid="ignore"):  # an overflow to inf is the answer
            fine = a @ a <= DATA_MAX * DATA_MAX
        if fine:
            continue
        if not np.all(np.isfinite(a)):
            return f"{name} has non-finite entries"
        if float(np.max(np.abs(a))) > DATA_MAX:
            return f"{name} has entries beyond {DATA_MAX:g}"
    return None


def _ruiz(P: sp.csc_matrix, A: sp.csc_matrix, iterations: int = 15) -> tuple[np.ndarray, np.ndarray, float]:
    """Ruiz equilibration of the KKT matrix ``[[P, A'], [A, 0]]`` and a cost scaling.

    Parameters
    ----------
    P : scipy.sparse.csc_matrix, shape (n, n)
        Upper triangle of the Hessian.
    A : scipy.sparse.csc_matrix, shape (m, n)

    Returns
    -------
    D : numpy.ndarray, shape (n,)
        Variable scaling, ``x = D x~``.
    E : numpy.ndarray, shape (m,)
        Constraint scaling.
    c : float
        Cost scaling.
    """
    n, m = P.shape[0], A.shape[0]
    Pf = abs(P + sp.triu(P, 1).T).tocsc()
    Aa = abs(A).tocsc()
    D, E = np.ones(n), np.ones(m)
    for _ in range(iterations):
        Ps = sp.diags(D) @ Pf @ sp.diags(D)
        As = sp.diags(E) @ Aa @ sp.diags(D)
        col = np.maximum(np.asarray(Ps.max(axis=0).todense()).ravel(), np.asarray(As.max(axis=0).todense()).ravel())
        row = np.asarray(As.max(axis=1).todense()).ravel()
        D /= np.sqrt(np.clip(col, 1e-4, 1e4))
        E /= np.sqrt(np.clip(row, 1e-4, 1e4))
    Ps = sp.diags(D) @ Pf @ sp.diags(D)
    mean_col = float(np.mean(np.asarray(Ps.max(axis=0).todense()).ravel()))
    c = 1.0 / np.clip(mean_col, 1e-4, 1e4)
    return D, E, float(c)
