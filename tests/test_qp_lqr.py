"""Tests of the fixed-pattern LTV-MPC QP (``fmu_src.mpc.qp.LtvMpcQp``).

Independent answers:

* unconstrained MPC with the DARE solution as terminal weight is the infinite-horizon
  discrete LQR, so the plan must be ``u_j = -K x_j`` along ``x_{j+1} = (A - B K) x_j``
  (``scipy.linalg.solve_discrete_are``);
* the condensed QP (states eliminated) solved with dense linear algebra, and with box
  constraints by ``scipy.optimize.lsq_linear`` (bounded-variable least squares);
* closed-form solutions of small soft-constrained problems.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.optimize import lsq_linear

from fmu_src.mpc.discretize import zoh
from fmu_src.mpc.qp import LtvMpcQp
from fmu_src.mpc.sdc import SdcModel
from plant.params import AirframeParams

TIGHT = dict(eps_abs=1e-10, eps_rel=1e-10, polishing=True, max_iter=50000)


# --- independent references -------------------------------------------------------------


def _lqr(A: np.ndarray, B: np.ndarray, q: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    P = sla.solve_discrete_are(A, B, np.diag(q), np.diag(r))
    K = np.linalg.solve(np.diag(r) + B.T @ P @ B, B.T @ P @ A)
    return 0.5 * (P + P.T), K


def _condense(Ad, Bd, e, x0, Q, R, P_N, x_ref, u_ref):
    """Return (M, b, H, g, F, G) of the condensed problem.

    ``X = F + G U`` stacks x_1..x_N; cost ``1/2 U'HU + g'U`` (+ const);
    ``M U - b`` is the weighted residual whose squared norm is twice the cost.
    """
    N, n, m = Bd.shape
    F = np.zeros(N * n)
    G = np.zeros((N * n, N * m))
    x = x0.copy()
    for j in range(N):
        x = Ad[j] @ x + e[j]
        F[j * n:(j + 1) * n] = x
        if j > 0:
            G[j * n:(j + 1) * n, : j * m] = Ad[j] @ G[(j - 1) * n:j * n, : j * m]
        G[j * n:(j + 1) * n, j * m:(j + 1) * m] = Bd[j]
    Qbar = np.zeros((N * n, N * n))
    for j in range(N - 1):
        Qbar[j * n:(j + 1) * n, j * n:(j + 1) * n] = np.diag(Q[j])
    Qbar[(N - 1) * n:, (N - 1) * n:] = np.diag(Q[N - 1]) if P_N is None else P_N
    Rbar = np.diag(np.asarray(R, float).ravel())
    xr, ur = x_ref.ravel(), u_ref.ravel()
    H = G.T @ Qbar @ G + Rbar
    g = G.T @ Qbar @ (F - xr) - Rbar @ ur
    Lq = np.linalg.cholesky(Qbar).T
    Lr = np.sqrt(Rbar)
    M = np.vstack([Lq @ G, Lr])
    b = np.concatenate([-Lq @ (F - xr), Lr @ ur])
    return M, b, H, g, F, G


def _random_system(rng: np.random.Generator, n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    while True:
        A = rng.normal(size=(n, n)) * 0.7
        B = rng.normal(size=(n, m))
        ctrb = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(n)])
        if np.linalg.matrix_rank(ctrb) == n and np.max(np.abs(np.linalg.eigvals(A))) > 1.05:
            return A, B  # controllable and open-loop unstable


def _trim_model(states: slice) -> tuple[np.ndarray, np.ndarray]:
    p = AirframeParams()
    model = SdcModel(p)
    x_trim = np.zeros(12)
    x_trim[2] = -1000.0
    x_trim[3] = 75.0
    B = model.B * (0.5 * (p.u_max - p.u_min))  # inputs normalised by their range, as in the controller
    Ad, Bd = zoh(model.A(x_trim)[None], B, np.array([0.1]))
    return Ad[0][states, states], Bd[0][states]


def _solve_mpc(Ad, Bd, q, r, N, x0, P_N, u_lo=None, u_hi=None, **kw):
    n, m = Bd.shape[-2:]
    Adt = np.broadcast_to(Ad, (N, n, n)) if Ad.ndim == 2 else Ad
    Bdt = np.broadcast_to(Bd, (N, n, m)) if Bd.ndim == 2 else Bd
    qp = LtvMpcQp(
        n, m, N, np.tile(q, (N, 1)), np.tile(r, (N, 1)),
        np.full(m, -np.inf) if u_lo is None else u_lo,
        np.full(m, np.inf) if u_hi is None else u_hi,
        P_N=P_N, settings=TIGHT, **kw,
    )
    res = qp.solve(Adt, Bdt, np.zeros((N, n)), x0, np.zeros((N, n)), np.zeros((N, m)))
    return qp, res


# --- unconstrained MPC = LQR ----------------------------------------------------------------


def _check_lqr(Ad, Bd, q, r, x0, N=40, rtol=1e-6):
    P, K = _lqr(Ad, Bd, q, r)
    _, res = _solve_mpc(Ad, Bd, q, r, N, x0, P)
    assert res.ok, res.status
    u_lqr = -K @ x0
    err = np.linalg.norm(res.U[0] - u_lqr) / np.linalg.norm(u_lqr)
    assert err <= rtol, f"first move differs from -K x0 by {err:.3e} (relative)"
    # the whole plan follows the LQR closed loop
    x = x0.copy()
    Acl = Ad - Bd @ K
    scale = np.linalg.norm(x0)
    for j in range(N):
        assert np.linalg.norm(res.X[j] - x) <= rtol * scale * 10, j
        assert np.linalg.norm(res.U[j] + K @ x) <= rtol * max(np.linalg.norm(u_lqr), 1e-12) * 10, j
        x = Acl @ x
    assert np.allclose(res.slack, 0.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_unconstrained_mpc_equals_lqr_random_system(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, m = 5 + seed, 2
    Ad, Bd = _random_system(rng, n, m)
    q = rng.uniform(0.5, 2.0, n)
    r = rng.uniform(0.5, 2.0, m)
    _check_lqr(Ad, Bd, q, r, rng.normal(size=n))


@pytest.mark.parametrize("states", [slice(0, 12), slice(2, 12)], ids=["full", "states2-11"])
def test_unconstrained_mpc_equals_lqr_uav_at_trim(states: slice) -> None:
    Ad, Bd = _trim_model(states)
    n = Ad.shape[0]
    ctrb = np.hstack([np.linalg.matrix_power(Ad, k) @ Bd for k in range(n)])
    assert np.linalg.matrix_rank(ctrb) == n
    q_full = np.array([1e-3, 1e-3, 1e-2, 1.0, 4.0, 0.2, 20.0, 20.0, 200.0, 5.0, 5.0, 5.0]) * 0.1
    q = q_full[states]
    r = np.full(6, 1.0)
    x0_full = np.array([20.0, -15.0, 10.0, 2.0, -1.0, 0.5, 0.1, -0.05, 0.2, 0.01, 0.05, -0.02])
    _check_lqr(Ad, Bd, q, r, x0_full[states])


# --- constraints ------------------------------------------------------------------------------


def test_input_bounds_respected_and_optimal() -> None:
    rng = np.random.default_rng(5)
    n, m, N = 4, 2, 15
    Ad, Bd = _random_system(rng, n, m)
    q, r = np.ones(n), np.full(m, 0.1)
    P, K = _lqr(Ad, Bd, q, r)
    x0 = 3.0 * rng.normal(size=n)
    u_lo, u_hi = np.array([-0.4, -0.3]), np.array([0.5, 0.2])
    assert np.any((-K @ x0 < u_lo) | (-K @ x0 > u_hi)), "test needs an active bound"
    _, res = _solve_mpc(Ad, Bd, q, r, N, x0, P, u_lo=u_lo, u_hi=u_hi)
    assert res.ok
    assert np.all(res.U >= u_lo - 1e-9) and np.all(res.U <= u_hi + 1e-9)
    # independent: bounded-variable least squares on the condensed problem
    Adt, Bdt = np.broadcast_to(Ad, (N, n, n)), np.broadcast_to(Bd, (N, n, m))
    M, b, *_ = _condense(Adt, Bdt, np.zeros((N, n)), x0, np.tile(q, (N, 1)), np.tile(r, (N, 1)), P,
                         np.zeros((N, n)), np.zeros((N, m)))
    ref = lsq_linear(M, b, bounds=(np.tile(u_lo, N), np.tile(u_hi, N)), method="bvls", tol=1e-14)
    U_ref = ref.x.reshape(N, m)
    np.testing.assert_allclose(res.U, U_ref, atol=1e-6)
    n_active = np.sum(np.isclose(U_ref, u_lo, atol=1e-9) | np.isclose(U_ref, u_hi, atol=1e-9))
    assert n_active >= 1


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_soft_bound_slack_closed_form_when_violation_is_forced(sign: float) -> None:
    """x+ = x + u, |u| <= 0.1, x0 = 5 sign, soft bound |x| <= 1: the bound cannot be met.

    Every move goes at the input limit towards the bound, x_j = sign (5 - 0.1 j), and the
    slack is exactly the violation, s_j = 4 - 0.1 j.
    """
    N = 10
    qp = LtvMpcQp(1, 1, N, np.ones((N, 1)), np.full((N, 1), 1e-3), np.array([-0.1]), np.array([0.1]),
                  soft_index=(0,), soft_scale=np.array([1.0]), settings=TIGHT)
    qp.set_soft_bounds(np.array([-1.0]), np.array([1.0]))
    A = np.ones((N, 1, 1))
    res = qp.solve(A, A.copy(), np.zeros((N, 1)), np.array([5.0 * sign]), np.zeros((N, 1)), np.zeros((N, 1)))
    assert res.ok
    j = np.arange(1, N + 1)
    np.testing.assert_allclose(res.U[:, 0], -0.1 * sign, atol=1e-8)
    np.testing.assert_allclose(res.X[1:, 0], sign * (5.0 - 0.1 * j), atol=1e-8)
    np.testing.assert_allclose(res.slack[:, 0], 4.0 - 0.1 * j, atol=1e-7)
    assert res.slack.shape == (N, 1) and np.all(res.slack > 0.0)


def test_soft_bound_slacks_are_per_component_scaled_violations() -> None:
    """Two softened states, a slack each per node: s_jk = violation_k / scale_k (neither buys the other).

    (A lighter quadratic slack penalty than the default keeps ADMM's convergence to 1e-10 within the
    iteration cap here: with (1e4, 1e3) and both slacks active it stalls near the answer.)
    """
    N = 12
    scale = np.array([1.0, 0.5])
    qp = LtvMpcQp(2, 2, N, np.ones((N, 2)), np.full((N, 2), 1e-2), np.full(2, -0.1), np.full(2, 0.1),
                  soft_index=(0, 1), soft_scale=scale, slack_weight=(1e2, 1e3), settings=TIGHT)
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    qp.set_soft_bounds(lo, hi)
    A = np.broadcast_to(np.eye(2), (N, 2, 2)).copy()
    res = qp.solve(A, A.copy(), np.zeros((N, 2)), np.array([3.0, -2.0]), np.zeros((N, 2)), np.zeros((N, 2)))
    assert res.ok
    X = res.X[1:]
    viol = np.maximum(0.0, np.maximum((X - hi) / scale, (lo - X) / scale))
    np.testing.assert_allclose(res.slack, viol, atol=1e-7)
    assert np.all(res.slack[:, 0] > 0.5) and np.all(res.slack[:9, 1] > 0.1)  # x_j = (3 - 0.1 j, -2 + 0.1 j)
    # each state pays for its own violation, so each is driven at its input limit towards its bound
    # (with one slack per node for both, the smaller scaled violation was free)
    np.testing.assert_allclose(res.U[:, 0], -0.1, atol=1e-8)
    np.testing.assert_allclose(res.U[:, 1], 0.1, atol=1e-8)


def test_soft_bound_inactive_gives_zero_slack_and_unconstrained_solution() -> None:
    rng = np.random.default_rng(8)
    n, m, N = 3, 2, 20
    Ad, Bd = _random_system(rng, n, m)
    q, r = np.ones(n), np.ones(m)
    P, _ = _lqr(Ad, Bd, q, r)
    x0 = np.array([0.3, -0.2, 0.1])
    _, free = _solve_mpc(Ad, Bd, q, r, N, x0, P)
    assert np.max(np.abs(free.X[:, [0, 2]])) < 1.0  # the bounds below are not touched
    _, soft = _solve_mpc(Ad, Bd, q, r, N, x0, P, soft_index=(0, 2), soft_scale=np.array([1.0, 0.05]))
    # default soft bounds are +-inf (1e30): set finite, inactive ones in a fresh problem. (With the
    # default slack weights (1e4, 1e3) ADMM stalls 2e-7 short of this answer at tolerances below 1e-8,
    # as the layout before per-component slacks did with (1e4, 10): (1e2, 1e3) converges in 220.)
    qp = LtvMpcQp(n, m, N, np.tile(q, (N, 1)), np.tile(r, (N, 1)), np.full(m, -np.inf), np.full(m, np.inf),
                  P_N=P, soft_index=(0, 2), soft_scale=np.array([1.0, 0.05]), slack_weight=(1e2, 1e3), settings=TIGHT)
    qp.set_soft_bounds(np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    res = qp.solve(np.broadcast_to(Ad, (N, n, n)), np.broadcast_to(Bd, (N, n, m)), np.zeros((N, n)), x0,
                   np.zeros((N, n)), np.zeros((N, m)))
    for r_ in (soft, res):
        assert r_.ok
        assert np.max(np.abs(r_.slack)) <= 1e-9
        np.testing.assert_allclose(r_.U, free.U, atol=1e-8)


# --- rate components (the vertical speed from the down position) ------------------------------


def test_rate_rows_are_the_mean_rate_over_each_step() -> None:
    """The soft rows of a rate component, against a hand-built dense matrix on a non-uniform grid.

    Row pair of node j, component k: ``y - sc s <= hi`` and ``y + sc s >= lo`` with ``y = x_j[i]`` or
    ``(x_j[i] - x_{j-1}[i]) / dt_{j-1}``; at node 1 the known ``x_0[i] / dt_0`` is moved to the bounds.
    """
    n, m, N = 3, 1, 6
    dt = 0.1 * 1.3 ** np.arange(N)
    soft, scale, rate = (2, 1), np.array([0.5, 2.0]), (True, False)
    qp = LtvMpcQp(n, m, N, np.ones((N, n)), np.ones((N, m)), np.full(m, -1.0), np.full(m, 1.0),
                  soft_index=soft, soft_scale=scale, soft_rate=rate, dt=dt)
    L = qp.layout
    rng = np.random.default_rng(11)
    z = rng.normal(size=L.n_z)
    X = z[L.ix : L.iu].reshape(N, n)
    S = z[L.isl : L.ia].reshape(N, 2)
    got = (L.A @ z)[L.r_soft[0] : L.r_soft[1]].reshape(N, 2, 2)  # node, component, (upper, lower)
    x_prev = np.vstack([np.zeros(n), X[:-1]])  # x_0 enters through the bounds, not the matrix
    y = np.column_stack([(X[:, 2] - x_prev[:, 2]) / dt, X[:, 1]])
    np.testing.assert_allclose(got[:, :, 0], y - scale * S, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(got[:, :, 1], y + scale * S, rtol=1e-14, atol=1e-14)
    # the bounds of node 1's rate rows carry x_0 / dt_0 once a sample is written
    lo, hi = np.array([-1.0, -5.0]), np.array([2.0, 5.0])
    qp.set_soft_bounds(lo, hi)
    x0 = np.array([0.0, 0.0, 0.7])
    qp.solve(np.broadcast_to(np.eye(n), (N, n, n)), np.ones((N, n, m)), np.zeros((N, n)), x0,
             np.zeros((N, n)), np.zeros((N, m)))
    a = L.r_soft[0]
    assert qp._u[a] == pytest.approx(hi[0] + 0.7 / dt[0]) and qp._l[a + 1] == pytest.approx(lo[0] + 0.7 / dt[0])
    assert qp._u[a + 2] == hi[1] and qp._u[a + 4] == hi[0]  # node 1's state row, node 2's rate row


def test_rate_bound_slack_closed_form_when_violation_is_forced() -> None:
    """A climbing double integrator against a soft climb-rate bound it cannot meet at once.

    ``x = [z, w]``: ``w_{j+1} = w_j + dt_j u_j``, ``z_{j+1} = z_j + dt_j w_j + dt_j^2 u_j / 2``, ``|u| <= a``,
    ``w_0 = 3``, soft bound ``(z_{j+1} - z_j) / dt_j <= 1`` on a geometric grid. Braking at ``-a``
    throughout is optimal while the bound is violated, so the mean rate over step j is
    ``3 - a (t_j + dt_j / 2)`` (``t_j`` the start of the step) and the slack is its excess over 1
    divided by the slack unit. (Slack weights (1e2, 1e3): with the default (1e4, 1e3) and active
    slacks, ADMM under the fixed equilibration does not reach 1e-10 within 50,000 iterations.)
    """
    N, a_max, unit = 12, 0.5, 0.25
    dt = 0.2 * 1.15 ** np.arange(N)
    Ad = np.array([[[1.0, d], [0.0, 1.0]] for d in dt])
    Bd = np.array([[[0.5 * d * d], [d]] for d in dt])
    qp = LtvMpcQp(2, 1, N, np.full((N, 2), 1e-2), np.full((N, 1), 1e-2), np.array([-a_max]), np.array([a_max]),
                  soft_index=(0,), soft_scale=np.array([unit]), soft_rate=(True,), dt=dt, slack_weight=(1e2, 1e3),
                  settings=TIGHT)
    qp.set_soft_bounds(np.array([-1e3]), np.array([1.0]))
    res = qp.solve(Ad, Bd, np.zeros((N, 2)), np.array([0.0, 3.0]), np.zeros((N, 2)), np.zeros((N, 1)))
    assert res.ok
    t_start = np.concatenate([[0.0], np.cumsum(dt)[:-1]])
    mean_rate = 3.0 - a_max * (t_start + 0.5 * dt)
    violated = np.flatnonzero(mean_rate > 1.0)
    braking = violated[:-1]  # the last violated step may already brake less
    assert braking.size >= 5
    np.testing.assert_allclose(res.U[braking, 0], -a_max, atol=1e-7)
    np.testing.assert_allclose(res.slack[braking, 0], (mean_rate[braking] - 1.0) / unit, atol=1e-6)
    # and the slack is the plan's own rate excess, step by step
    plan_rate = np.diff(res.X[:, 0]) / dt
    np.testing.assert_allclose(res.slack[:, 0], np.maximum(plan_rate - 1.0, 0.0) / unit, atol=1e-6)


def test_a_rate_component_needs_the_step_lengths() -> None:
    with pytest.raises(ValueError, match="step lengths"):
        LtvMpcQp(2, 1, 4, np.ones((4, 2)), np.ones((4, 1)), np.array([-1.0]), np.array([1.0]),
                 soft_index=(0,), soft_rate=(True,))
    with pytest.raises(ValueError, match="one per softened component"):
        LtvMpcQp(2, 1, 4, np.ones((4, 2)), np.ones((4, 1)), np.array([-1.0]), np.array([1.0]),
                 soft_index=(0, 1), soft_rate=(True,), dt=np.ones(4))


# --- value updates on the fixed pattern --------------------------------------------------------


def _ltv_data(rng: np.random.Generator, N: int, n: int, m: int, sparse: bool):
    Ad = np.stack([np.eye(n) + 0.2 * rng.normal(size=(n, n)) for _ in range(N)])
    Bd = rng.normal(size=(N, n, m))
    if sparse:  # exact zeros where the other data set is dense
        Ad[:, 0, 1:] = 0.0
        Ad[:, 2, :] = 0.0
        Bd[:, 1, :] = 0.0
    e = 0.1 * rng.normal(size=(N, n))
    x0 = rng.normal(size=n)
    x_ref = rng.normal(size=(N, n))
    u_ref = 0.3 * rng.normal(size=(N, m))
    return Ad, Bd, e, x0, x_ref, u_ref


def test_value_updates_match_fresh_problem_and_condensed_solution() -> None:
    rng = np.random.default_rng(21)
    N, n, m = 8, 4, 2
    Q = rng.uniform(0.5, 2.0, (N, n))
    R = rng.uniform(0.1, 1.0, (N, m))
    G = rng.normal(size=(n, n))
    P_N = G @ G.T + np.eye(n)
    inf = np.full(m, np.inf)

    def make() -> LtvMpcQp:
        return LtvMpcQp(n, m, N, Q, R, -inf, inf, P_N=P_N, settings=TIGHT)

    data1 = _ltv_data(rng, N, n, m, sparse=True)
    data2 = _ltv_data(rng, N, n, m, sparse=False)
    data3 = _ltv_data(rng, N, n, m, sparse=True)
    reused = make()
    for data in (data1, data2, data3):
        res = reused.solve(*data)
        fresh = make().solve(*data)
        assert res.ok and fresh.ok
        np.testing.assert_allclose(res.U, fresh.U, rtol=1e-7, atol=1e-8)
        np.testing.assert_allclose(res.X, fresh.X, rtol=1e-7, atol=1e-8)
        # independent: the condensed problem with dense linear algebra
        Ad, Bd, e, x0, x_ref, u_ref = data
        _, _, H, g, F, Gm = _condense(Ad, Bd, e, x0, Q, R, P_N, x_ref, u_ref)
        U_ref = np.linalg.solve(H, -g)
        np.testing.assert_allclose(res.U.ravel(), U_ref, rtol=1e-7, atol=1e-8)
        # the predicted states obey this data's dynamics, node by node
        for j in range(N):
            np.testing.assert_allclose(res.X[j + 1], Ad[j] @ res.X[j] + Bd[j] @ res.U[j] + e[j], atol=1e-8)
        np.testing.assert_array_equal(res.X[0], x0)


def test_warm_start_does_not_change_the_solution() -> None:
    rng = np.random.default_rng(4)
    N, n, m = 10, 3, 2
    Q, R = np.ones((N, n)), np.full((N, m), 0.5)
    qp = LtvMpcQp(n, m, N, Q, R, np.full(m, -0.3), np.full(m, 0.3), settings=TIGHT)
    data = _ltv_data(rng, N, n, m, sparse=False)
    cold = LtvMpcQp(n, m, N, Q, R, np.full(m, -0.3), np.full(m, 0.3), settings=TIGHT).solve(*data)
    warm = qp.solve(*data, warm_U=rng.normal(size=(N, m)), warm_X=rng.normal(size=(N, n)))
    assert cold.ok and warm.ok
    np.testing.assert_allclose(warm.U, cold.U, atol=1e-7)
    assert np.all(np.abs(warm.U) <= 0.3 + 1e-9)


def test_osqp_wrapper_path_gives_the_same_solution(monkeypatch: pytest.MonkeyPatch) -> None:
    """The direct extension calls (osqp 1.x) and osqp's Python wrapper solve the same way."""
    rng = np.random.default_rng(7)
    Ad, Bd = _random_system(rng, 6, 2)
    q, r, x0 = np.ones(6), np.full(2, 0.1), rng.normal(size=6)
    u_lo, u_hi = np.full(2, -0.3), np.full(2, 0.3)
    qp_raw, direct = _solve_mpc(Ad, Bd, q, r, 15, x0, None, u_lo, u_hi)
    assert qp_raw._raw_solver is not None  # osqp 1.x: the direct path was the one taken
    monkeypatch.setattr(LtvMpcQp, "_raw_solver", property(lambda self: None))
    _, wrapped = _solve_mpc(Ad, Bd, q, r, 15, x0, None, u_lo, u_hi)
    assert direct.ok and wrapped.ok and direct.iterations == wrapped.iterations
    np.testing.assert_array_equal(direct.U, wrapped.U)
    np.testing.assert_array_equal(direct.X, wrapped.X)
    assert np.max(np.abs(direct.U)) == pytest.approx(0.3, abs=1e-6)  # the input bounds are active
