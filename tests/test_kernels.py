"""The compiled kernels (``fmu_src/mpc/native/mpc_kernels.c``) against their numpy definitions.

Each C function is checked against the numpy function it replaces (which the other test
modules check against independent answers: the nonlinear dynamics, ``scipy.linalg.expm``,
finite differences), and the ZOH also directly against ``scipy.linalg.expm``. The
controller must fly the same closed loop with and without them.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla

from fmu_src.fmi.config import build_controller
from fmu_src.mpc import kernels
from fmu_src.mpc.avoidance import keepout_rows, parse_obstacles
from fmu_src.mpc.discretize import BatchZoh
from fmu_src.mpc.grid import time_grid
from fmu_src.mpc.sdc import SdcModel, position_attitude_jacobian
from plant.integrators import RigidBodyPlant
from plant.params import AirframeParams

P = AirframeParams()


def _b1():
    """benchmarks/b1.py (B1, a busy encounter with all eight slots active); not an installed module."""
    spec = importlib.util.spec_from_file_location("b1", Path(__file__).resolve().parents[1] / "benchmarks" / "b1.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def kern(tmp_path_factory: pytest.TempPathFactory) -> kernels.Kernels:
    """The kernels compiled from the source into a fresh folder (not the user cache)."""
    if kernels.find_c_compiler() is None:
        pytest.skip("no C compiler on this machine: the kernels cannot be built (numpy is used)")
    path = kernels.fmu_library(tmp_path_factory.mktemp("kernels"))
    kernels.compile_library(path)
    return kernels.Kernels(path)


def _states(rng: np.random.Generator, k: int) -> np.ndarray:
    """Random flight states, some with angles in the Taylor range of sinc / cosc."""
    x = np.zeros((k, 12))
    x[:, 0:3] = rng.normal(0.0, 500.0, (k, 3))
    x[:, 3] = rng.uniform(40.0, 110.0, k)
    x[:, 4:6] = rng.normal(0.0, 5.0, (k, 2))
    x[:, 6:8] = rng.uniform(-1.2, 1.2, (k, 2))
    x[:, 8] = rng.uniform(-np.pi, np.pi, k)
    x[:, 9:12] = rng.normal(0.0, 0.5, (k, 3))
    x[: k // 3, 6:8] = rng.normal(0.0, 3e-4, (k // 3, 2))  # |angle| < 1e-3: the Taylor branch
    x[0, 6:8] = 0.0
    return x


def _par(p: AirframeParams) -> np.ndarray:
    return np.array([p.mass, p.g, p.rho, p.CdA_x, p.CdA_y, p.CdA_z, p.J_xx, p.J_yy, p.J_zz])


@pytest.mark.parametrize("drag", [True, False])
def test_sdc_matrices_match_numpy(kern: kernels.Kernels, drag: bool) -> None:
    x = _states(np.random.default_rng(1), 60)
    ref = SdcModel(P, drag=drag).A(x)
    got = kern.sdc_a(x, _par(P), drag)
    assert got.shape == (60, 12, 12)
    np.testing.assert_allclose(got, ref, rtol=1e-14, atol=1e-14)


def test_sdc_matrices_of_another_airframe(kern: kernels.Kernels) -> None:
    p = AirframeParams(mass=3.0, J_xx=0.2, J_yy=0.35, J_zz=0.5, CdA_x=0.02, CdA_y=0.05, CdA_z=0.08)
    x = _states(np.random.default_rng(2), 20)
    np.testing.assert_allclose(kern.sdc_a(x, _par(p), True), SdcModel(p).A(x), rtol=1e-14, atol=1e-14)


def test_position_attitude_jacobian_matches_numpy(kern: kernels.Kernels) -> None:
    x = _states(np.random.default_rng(3), 50)
    np.testing.assert_allclose(kern.position_attitude_jacobian(x), position_attitude_jacobian(x), atol=1e-12)
    # Non-contiguous input (a column slice of a plan) is accepted.
    wide = np.concatenate([x, x], axis=1)[:, :12]
    np.testing.assert_allclose(kern.position_attitude_jacobian(wide), position_attitude_jacobian(x), atol=1e-12)


def _sdc_batch(rng: np.random.Generator, k: int) -> tuple[np.ndarray, np.ndarray]:
    model = SdcModel(P)
    A = model.A(_states(rng, k))
    A[:, 0:3, 6:9] = rng.normal(0.0, 75.0, (k, 3, 3))  # the attitude coupling block
    B = np.zeros((k, 12, 7))
    B[:, :, :6] = model.B * np.array([50.0, 50.0, 200.0, 30.0, 30.0, 30.0])
    B[:, 0:3, 6] = rng.normal(0.0, 50.0, (k, 3))  # the affine column
    return A, B


@pytest.mark.parametrize("m", [6, 7])
def test_zoh_matches_numpy_and_scipy(kern: kernels.Kernels, m: int) -> None:
    rng = np.random.default_rng(4)
    dt = time_grid(0.1, 30, 24.0)
    A, B = _sdc_batch(rng, 30)
    B = B[:, :, :m]
    xs = np.array([1.0] * 6 + [1.0 / 30.0] * 6)
    us = np.array([1.0, 1.0, 0.1, 1 / 30, 1 / 30, 1 / 30, 1 / 30])[:m]
    Ad, Bd = kern.zoh(A, B, dt, xs, us)
    Ad_np, Bd_np = BatchZoh(dt, 12, m, xs, us)(A, B)
    np.testing.assert_allclose(Ad, Ad_np, rtol=1e-13, atol=1e-13 * np.abs(Ad_np).max())
    np.testing.assert_allclose(Bd, Bd_np, rtol=1e-13, atol=1e-13 * np.abs(Bd_np).max())
    for j in (0, 13, 29):  # independent: the augmented exponential
        M = np.zeros((12 + m, 12 + m))
        M[:12, :12], M[:12, 12:] = A[j] * dt[j], B[j] * dt[j]
        E = sla.expm(M)
        np.testing.assert_allclose(Ad[j], E[:12, :12], atol=1e-11 * np.abs(E).max())
        np.testing.assert_allclose(Bd[j], E[:12, 12:], atol=1e-11 * np.abs(E).max())


def test_zoh_generic_sizes_and_shared_b(kern: kernels.Kernels) -> None:
    rng = np.random.default_rng(5)
    for n, m in ((1, 1), (3, 0), (5, 2), (16, 16)):
        A = rng.normal(0.0, 1.0, (7, n, n))
        B = rng.normal(0.0, 1.0, (n, m))  # one B for every node
        dt = rng.uniform(0.01, 3.0, 7)
        Ad, Bd = kern.zoh(A, B, dt, np.ones(n), np.ones(m))
        assert Ad.shape == (7, n, n) and Bd.shape == (7, n, m)
        for j in range(7):
            M = np.zeros((n + m, n + m))
            M[:n, :n], M[:n, n:] = A[j] * dt[j], B * dt[j]
            E = sla.expm(M)
            np.testing.assert_allclose(Ad[j], E[:n, :n], rtol=1e-11, atol=1e-11 * np.abs(E).max())
            np.testing.assert_allclose(Bd[j], E[:n, n:], rtol=1e-11, atol=1e-11 * np.abs(E).max())
    with pytest.raises(ValueError, match="at most 16 states"):
        kern.zoh(np.zeros((1, 17, 17)), np.zeros((17, 1)), np.ones(1), np.ones(17), np.ones(1))
    # BatchZoh falls back to numpy for sizes the C buffers do not hold.
    assert BatchZoh(np.ones(2), 17, 1, kernels=kern).kernels is None


def test_keepout_rows_match_numpy(kern: kernels.Kernels) -> None:
    rng = np.random.default_rng(6)
    N = 30
    raw = np.zeros((8, 9))
    raw[:, 0] = 1.0
    raw[:, 1] = [0, 1, 0, 0, 1, 0, 0, 0]  # two vertical cylinders
    raw[:, 2:5] = rng.normal(0.0, 800.0, (8, 3))
    raw[:, 5:8] = rng.normal(0.0, 40.0, (8, 3))
    raw[:, 8] = rng.uniform(0.0, 120.0, 8)
    p_lin = np.cumsum(np.tile([60.0, 0.0, 0.0], (N, 1)), axis=0)
    raw[0, 2:5] = [1500.0, 3.0, 0.0]  # dead ahead, 3 m off the track: the right-of-way shift
    raw[0, 5:8] = 0.0
    raw[1, 2:5] = [p_lin[4, 0], p_lin[4, 1], 50.0]  # a cylinder through node 4: a degenerate normal there
    raw[1, 5:8] = 0.0
    obs, _ = parse_obstacles(raw, np.zeros(3))
    tau = np.cumsum(time_grid(0.1, N, 24.0))
    o_pred = obs.predict(tau)
    track = np.tile([1.0, 0.02], (N, 1)) * rng.uniform(0.5, 80.0, (N, 1))
    n_np, lo_np = keepout_rows(p_lin, track, obs, o_pred, 160.0, 45.0, 0.3)
    n_c, lo_c = keepout_rows(p_lin, track, obs, o_pred, 160.0, 45.0, 0.3, kern)
    assert (np.abs(n_np[..., 2]) == 1.0).any() and (n_np[..., 2] == 0.0).any()  # both faces
    np.testing.assert_allclose(n_c, n_np, atol=1e-12)
    np.testing.assert_allclose(lo_c, lo_np, rtol=1e-12, atol=1e-9)
    assert n_np[4, 1, 2] == 0.0 and np.allclose(n_np[4, 1, :2], [-0.02, 1.0] / np.hypot(1.0, 0.02))


def test_controller_flies_the_same_with_and_without_kernels(kern: kernels.Kernels) -> None:
    """B1's first 25 s (avoidance active) through both paths: the same commands and plans."""
    b1 = _b1()
    runs = []
    for k in (kern, None):
        ctrl = build_controller(b1.controller_parameters(), kernels=k)
        assert ctrl.kernels is k
        plant = RigidBodyPlant(P, b1.initial_state())
        us, plans = [], []
        for i in range(250):
            t = i * b1.PERIOD
            r = ctrl.step(t, plant.x, b1.slots(t, plant.x[0:3]))
            assert r.status == 0
            us.append(r.u)
            plans.append(r.plan)
            plant.step(r.u, b1.PERIOD)
        runs.append((np.array(us), np.array(plans), r.min_predicted_separation))
    (u_c, plan_c, sep_c), (u_np, plan_np, sep_np) = runs
    np.testing.assert_allclose(u_c, u_np, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(plan_c, plan_np, atol=1e-5)
    assert abs(sep_c - sep_np) < 1e-6


def test_loading_errors_and_the_switch(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    not_a_library = tmp_path / "junk.so"
    not_a_library.write_bytes(b"not ELF")
    with pytest.raises(kernels.KernelError, match="cannot load the kernels .*junk.so"):
        kernels.Kernels(not_a_library)
    monkeypatch.setenv(kernels.ENV_VAR, "off")
    kernels._default.cache_clear()
    try:
        assert kernels.default() is None and "numpy only" in kernels.default_status()
        assert build_controller({}).kernels is None
        k, why = kernels.from_fmu(tmp_path)
        assert k is None and "numpy only" in why
        monkeypatch.setenv(kernels.ENV_VAR, str(not_a_library))
        kernels._default.cache_clear()
        assert kernels.default() is None and "cannot load" in kernels.default_status()
        monkeypatch.delenv(kernels.ENV_VAR)
        k, why = kernels.from_fmu(tmp_path / "resources")
        assert k is None and "the FMU has no" in why
    finally:
        kernels._default.cache_clear()


def test_compile_without_a_compiler_says_so(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(kernels, "find_c_compiler", lambda: None)
    with pytest.raises(kernels.KernelError, match="no C compiler"):
        kernels.compile_library(tmp_path / "k.so")
    with pytest.raises(kernels.KernelError, match="failed .exit"):
        kernels.compile_library(tmp_path / "k.so", ["sh", "-c", "echo broken >&2; exit 3", "cc"])
    assert not list(tmp_path.iterdir())  # no half-written file left behind


def test_an_unwritable_cache_falls_back_to_a_temp_folder(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    if kernels.find_c_compiler() is None:
        pytest.skip("no C compiler on this machine: the kernels cannot be built (numpy is used)")
    blocker = tmp_path / "cache"
    blocker.write_text("a file where the cache folder would be")  # mkdir under it fails
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))
    monkeypatch.setattr(kernels.tempfile, "gettempdir", lambda: str(tmp_path / "tmp"))
    monkeypatch.delenv(kernels.ENV_VAR, raising=False)
    kernels._default.cache_clear()
    try:
        k = kernels.default()
        assert k is not None and k.path.parent.parent == tmp_path / "tmp", kernels.default_status()
    finally:
        kernels._default.cache_clear()


def test_zoh_of_non_finite_matrices_is_nan_and_leaves_the_others_alone(kern: kernels.Kernels) -> None:
    rng = np.random.default_rng(8)
    A, B = _sdc_batch(rng, 4)
    A[1, 3, 3], A[2, 4, 9] = np.inf, np.nan
    dt = np.full(4, 0.5)
    xs, us = np.ones(12), np.ones(7)
    Ad, Bd = kern.zoh(A, B, dt, xs, us)  # returns at once: no squaring loop on an infinite norm
    assert np.isnan(Ad[1]).all() and np.isnan(Bd[2]).all()
    ok = [0, 3]
    Ad_np, Bd_np = BatchZoh(dt[ok], 12, 7, xs, us)(A[ok], B[ok])
    np.testing.assert_allclose(Ad[ok], Ad_np, rtol=1e-13, atol=1e-13 * np.abs(Ad_np).max())
    np.testing.assert_allclose(Bd[ok], Bd_np, rtol=1e-13, atol=1e-13 * np.abs(Bd_np).max())
