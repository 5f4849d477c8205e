"""The QP's sparsity pattern (:func:`fmu_src.mpc.prediction.qp_pattern`): the entries of ``Ad`` and ``Bd`` it leaves
out are exact zeros of every prediction model, and a sample that breaks that is rejected, never solved wrong."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from test_nn import _random_model, _states

from fmu_src.fmi.config import build_controller
from fmu_src.mpc.nn import load_default
from fmu_src.mpc.prediction import continuous_pattern, qp_pattern, zoh_pattern
from fmu_src.mpc.qp import STATUS_INVALID_DATA
from fmu_src.mpc.sdc import position_attitude_jacobian
from plant.state import N_U, N_X


def _expm_blocks(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Ad, Bd of x' = A x + B u held over dt, from scipy's expm of the augmented matrix (the independent answer)."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A * dt, B * dt
    E = scipy.linalg.expm(M)
    return E[:n, :n], E[:n, n:]


@pytest.mark.parametrize("seed", range(6))
def test_zoh_pattern_is_where_the_matrix_exponential_is_non_zero(seed: int) -> None:
    """Random sparse A and B in general position: expm's entries vanish outside zoh_pattern and not inside it."""
    rng = np.random.default_rng(seed)
    n, m = 9, 3
    if seed == 0:  # the controller's own structure
        a_mask, b_mask = continuous_pattern()
        n, m = a_mask.shape[0], b_mask.shape[1]
    else:
        a_mask, b_mask = rng.random((n, n)) < 0.15, rng.random((n, m)) < 0.3
    A = np.where(a_mask, rng.uniform(0.5, 1.5, a_mask.shape) * rng.choice([-1.0, 1.0], a_mask.shape), 0.0)
    B = np.where(b_mask, rng.uniform(0.5, 1.5, b_mask.shape), 0.0)
    Ad, Bd = _expm_blocks(A, B, 0.7)
    ad_mask, bd_mask = zoh_pattern(a_mask, b_mask)
    assert np.all(np.abs(Ad[~ad_mask]) <= 1e-14) and np.all(np.abs(Bd[~bd_mask]) <= 1e-14)
    # inside: non-zero for generic values (a chain of positive-length paths; cancellation has measure zero)
    assert np.all(np.abs(Ad[ad_mask]) > 1e-12) and np.all(np.abs(Bd[bd_mask]) > 1e-12)


def test_the_pattern_leaves_out_the_position_columns_and_the_heading_beyond_north_east() -> None:
    ad, bd = qp_pattern()
    assert ad.shape == (N_X, N_X) and bd.shape == (N_X, N_U) and bd.all()
    assert np.array_equal(ad[:, 0:3], np.eye(N_X, dtype=bool)[:, 0:3])  # x_{j+1} = x_j + ... in the positions
    assert np.flatnonzero(ad[:, 8]).tolist() == [0, 1, 8]  # the heading reaches the north and east positions
    assert np.count_nonzero(~ad) == 42


_CASES = {
    "SDC": ({}, None),
    "SDC, attitude coupling off, no drag": ({"attitude_coupling": 0, "model_drag": 0}, None),
    "SDC, LTV along the plan off": ({"prediction_mode": 0}, None),
    "full network": ({"prediction_model": 1}, "full"),
    "residual network (shipped)": ({"prediction_model": 2}, "default"),
}


@pytest.mark.parametrize("case", sorted(_CASES))
@pytest.mark.parametrize("kernels", ["auto", None])
def test_every_prediction_model_keeps_to_the_pattern(case: str, kernels) -> None:  # noqa: ANN001
    """Ad and Bd of every model, with and without the compiled kernels, at random states, inputs and winds: exactly
    zero outside the pattern."""
    params, net = _CASES[case]
    nn = {"full": lambda: _random_model("full", 3), "default": load_default, None: lambda: None}[net]()
    ctrl = build_controller(params, nn, kernels)
    ad_mask, bd_mask = qp_pattern()
    rng = np.random.default_rng(7)
    N = ctrl.N
    for trial in range(4):
        lin, u_lin = _states(rng, N)
        wind = None if trial == 0 else rng.uniform(-20.0, 20.0, 3)
        Ad, Bd, _ = ctrl.model.discretise(lin, position_attitude_jacobian(lin), u_lin, wind)
        assert not np.any(Ad[:, ~ad_mask]), (case, trial)
        assert not np.any(Bd[:, ~bd_mask]), (case, trial)


def test_a_sample_with_non_zeros_outside_the_pattern_is_rejected_not_solved() -> None:
    ctrl = build_controller({})
    qp, N = ctrl.qp, ctrl.N
    x0 = ctrl.model.trim_state(75.0)
    lin = np.tile(x0, (N, 1))
    Ad, Bd, e = ctrl.model.discretise(lin, position_attitude_jacobian(lin), np.tile(ctrl.u_trim, (N, 1)))
    x_ref, u_ref = np.tile(x0, (N, 1)), np.zeros((N, N_U))
    assert qp.solve(Ad, Bd, e, x0, x_ref, u_ref).ok
    bad = Ad.copy()
    bad[5, 4, 0] = 1e-3  # the side velocity depending on the north position
    res = qp.solve(bad, Bd, e, x0, x_ref, u_ref)
    assert not res.ok and res.status_val == STATUS_INVALID_DATA
    assert res.status == (
        "invalid data: Ad or Bd has non-zeros outside the QP's sparsity pattern (fmu_src.mpc.prediction.qp_pattern)"
    )
    assert qp.solve(Ad, Bd, e, x0, x_ref, u_ref).ok  # the next clean sample solves again
