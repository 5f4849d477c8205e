"""The Dryden turbulence of the plant against independent answers.

* the scales and intensities against MIL-F-8785C's formulas and Figure 7, worked by hand here;
* the shaping filters' spectra against the standard's Dryden spectra, the exact discretisation
  against ``scipy.linalg.expm`` (Van Loan), the stationary statistics of the discrete model
  against the Dryden autocorrelations at every lag, at two step sizes, and long seeded runs
  against the same variances and correlations;
* the seeded stream against ``numpy.random.Generator(PCG64(seed))`` drawn here, and save/restore
  (JSON, the Python plant, the plant adapter, the built plant FMU) repeating it bit for bit;
* turbulence 0 against trajectories recorded before the feature existed;
* the scenario field reaching both plants, and the default mission flown in moderate turbulence.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math

import numpy as np
import pytest
import scipy.linalg

from plant.integrators import RigidBodyPlant, airspeed, plant_from_parameters, plant_outputs
from plant.turbulence import DrydenScales, DrydenTurbulence, TurbulenceError, dryden_scales, gamma_p

FT = 0.3048  # m
KT = 1852.0 / 3600.0  # m/s
V = 76.2  # m/s: with L = 1750 ft = 533.4 m, L / V = 7 s exactly a multiple of both steps below
STEPS = (0.025, 0.1)  # s: the plant's default sub-step and a communication step


def _turbulence(intensity: int = 2, height: float = 1000.0, airspeed: float = V, seed: int = 7) -> DrydenTurbulence:
    return DrydenTurbulence(dryden_scales(intensity, height), airspeed, seed)


def _series(t: DrydenTurbulence, dt: float, n: int) -> np.ndarray:
    """``n`` gusts (the current one first), shape (n, 3)."""
    out = []
    for _ in range(n):
        out.append(t.gust_b)
        t.advance(dt)
    return np.array(out)


# --- scales and intensities (MIL-F-8785C 3.7.2) --------------------------------------------


def test_medium_high_altitude_scales_from_figure_7():
    # 1000 m = 3280.84 ft, between the 1750 ft and 3750 ft points of Figure 7.
    h = 1000.0 / FT
    s = (h - 1750.0) / 2000.0
    for level, (lo, hi) in {1: (6.9, 7.4), 2: (9.6, 10.6), 3: (17.6, 23.0)}.items():
        sc = dryden_scales(level, 1000.0)
        sigma = (lo + s * (hi - lo)) * FT
        assert sc.sigma_u == pytest.approx(sigma, rel=1e-12)
        assert sc.sigma_v == sc.sigma_w == sc.sigma_u  # isotropic
        assert sc.L_u == sc.L_v == sc.L_w == pytest.approx(1750.0 * FT, rel=1e-15)
    assert dryden_scales(2, 1000.0).sigma_u == pytest.approx(3.1594, abs=1e-4)  # 10.37 ft/s
    # on a tabulated point, and above the table (held at its last value)
    assert dryden_scales(3, 7500.0 * FT).sigma_w == pytest.approx(23.6 * FT, rel=1e-12)
    assert dryden_scales(3, 90000.0 * FT).sigma_w == pytest.approx(5.1 * FT, rel=1e-12)


def test_low_altitude_scales():
    h = 500.0  # ft
    k = 0.177 + 0.000823 * h
    for level, w20 in {1: 15.0, 2: 30.0, 3: 45.0}.items():
        sc = dryden_scales(level, h * FT)
        sigma_w = 0.1 * w20 * KT
        assert sc.sigma_w == pytest.approx(sigma_w, rel=1e-12)
        assert sc.sigma_u == sc.sigma_v == pytest.approx(sigma_w / k**0.4, rel=1e-12)
        assert sc.L_w == pytest.approx(h * FT, rel=1e-12)
        assert sc.L_u == sc.L_v == pytest.approx(h * FT / k**1.2, rel=1e-12)
    assert dryden_scales(2, -50.0).L_w == pytest.approx(10.0 * FT)  # clipped at 10 ft


def test_transition_band_is_linear_between_the_two_models():
    lo, hi = dryden_scales(2, 1000.0 * FT), dryden_scales(2, 2000.0 * FT)
    assert lo.L_u == pytest.approx(1000.0 * FT) and lo.sigma_u == pytest.approx(0.1 * 30.0 * KT)  # k = 1 at 1000 ft
    assert hi.L_u == pytest.approx(1750.0 * FT) and hi.sigma_u == pytest.approx((9.6 + 250.0 / 2000.0) * FT)
    mid = dryden_scales(2, 1250.0 * FT)
    for name in ("sigma_u", "sigma_v", "sigma_w", "L_u", "L_v", "L_w"):
        assert getattr(mid, name) == pytest.approx(0.75 * getattr(lo, name) + 0.25 * getattr(hi, name), rel=1e-12)


def test_bad_settings_are_refused():
    with pytest.raises(TurbulenceError, match="1 .light"):
        dryden_scales(4, 1000.0)
    with pytest.raises(TurbulenceError, match="airspeed of at least 1 m/s"):
        _turbulence(airspeed=0.0)
    with pytest.raises(TurbulenceError, match="seed"):
        _turbulence(seed=-1)
    with pytest.raises(TurbulenceError, match="turbulence step"):
        _turbulence().advance(-0.1)
    with pytest.raises(TurbulenceError, match="must be an integer"):
        plant_from_parameters({"v_b_x_0": 75.0, "turbulence": 1.5})


# --- the filters: spectra, exact discretisation, statistics --------------------------------


def _dryden_psd(sc: DrydenScales, omega: np.ndarray) -> np.ndarray:
    """MIL-F-8785C's Dryden spectra Phi(Omega) of u, v, w (one-sided, spatial, m^2/s^2 per rad/m)."""
    xu, xv, xw = ((L * omega) ** 2 for L in (sc.L_u, sc.L_v, sc.L_w))
    return np.array([
        sc.sigma_u**2 * 2 * sc.L_u / math.pi / (1 + xu),
        sc.sigma_v**2 * sc.L_v / math.pi * (1 + 3 * xv) / (1 + xv) ** 2,
        sc.sigma_w**2 * sc.L_w / math.pi * (1 + 3 * xw) / (1 + xw) ** 2,
    ])


def _mil_hdbk_1797_lateral(sigma: float, L: float, omega: np.ndarray) -> np.ndarray:
    """MIL-HDBK-1797's lateral/vertical Dryden spectrum (its own scale length L)."""
    x = (L * omega) ** 2
    return sigma**2 * 2 * L / math.pi * (1 + 12 * x) / (1 + 4 * x) ** 2


@pytest.mark.parametrize("height", [100.0, 1000.0])  # low and medium/high altitude
def test_filter_spectra_are_the_dryden_spectra(height):
    t = _turbulence(height=height)
    A, B, C = t.continuous_model()
    omega = np.logspace(-5, 0, 60)  # rad/m
    psd = np.empty((3, omega.size))
    for i, Om in enumerate(omega):
        H = C @ np.linalg.solve(1j * V * Om * np.eye(5) - A, B)  # (3, 3): one input per component
        psd[:, i] = (V / math.pi) * np.sum(np.abs(H) ** 2, axis=1)  # temporal two-sided -> spatial one-sided
    np.testing.assert_allclose(psd, _dryden_psd(t.scales, omega), rtol=1e-10)
    # MIL-HDBK-1797 writes the same spectrum with half the scale length (L_v = L_u / 2 = 875 ft up high)
    np.testing.assert_allclose(psd[2], _mil_hdbk_1797_lateral(t.scales.sigma_w, t.scales.L_w / 2, omega), rtol=1e-10)


def _van_loan(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``exp(A dt)`` and ``int_0^dt exp(A s) B B^T exp(A^T s) ds`` (Van Loan, 1978)."""
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n], M[:n, n:], M[n:, n:] = -A, B @ B.T, A.T
    E = scipy.linalg.expm(M * dt)  # holds exp(+A dt) too: accurate only while a dt is a few units
    return scipy.linalg.expm(A * dt), E[n:, n:].T @ E[:n, n:]


@pytest.mark.parametrize("dt", [1e-4, 0.025, 0.1, 1.0, 5.0])
def test_discretisation_is_exact(dt):
    t = _turbulence(height=150.0)  # low altitude: three different time constants, a dt up to 2.5
    A, B, _ = t.continuous_model()
    Phi, G = t.discrete_model(dt)
    Phi_ref, Q_ref = _van_loan(A, B, dt)
    np.testing.assert_allclose(Phi, Phi_ref, rtol=1e-12, atol=1e-15)
    scale = np.sqrt(np.outer(np.diag(Q_ref), np.diag(Q_ref)))  # relative to the variances
    np.testing.assert_allclose((G @ G.T) / scale, Q_ref / scale, rtol=0, atol=1e-11)


def test_incomplete_gamma_against_scipy():
    from scipy.special import gammainc

    for n in (1, 2, 3):
        for x in (1e-9, 1e-4, 0.0035, 0.3, 1.0, 1.0000001, 2.5, 40.0):
            assert gamma_p(n, x) == pytest.approx(gammainc(n, x), rel=1e-13)
    assert gamma_p(3, math.inf) == 1.0 and gamma_p(3, 0.0) == 0.0


def _dryden_correlation(sc: DrydenScales, airspeed: float, tau: np.ndarray) -> np.ndarray:
    """The autocorrelations of u, v, w (the Fourier transforms of the Dryden spectra), m^2/s^2, shape (3, n)."""
    au, av, aw = airspeed / sc.L_u, airspeed / sc.L_v, airspeed / sc.L_w
    return np.array([
        sc.sigma_u**2 * np.exp(-au * tau),
        sc.sigma_v**2 * (1 - av * tau / 2) * np.exp(-av * tau),
        sc.sigma_w**2 * (1 - aw * tau / 2) * np.exp(-aw * tau),
    ])


def test_dryden_correlation_is_the_transform_of_the_spectrum():
    """The correlation formulas used below, from the spectra by numerical integration."""
    from scipy.integrate import quad

    sc = dryden_scales(2, 150.0)  # three different scale lengths
    for i in range(3):

        def psd(Om: float, i: int = i) -> float:
            return float(_dryden_psd(sc, np.array([Om]))[i, 0])

        for tau in (0.0, 0.5, 3.5, 7.0, 20.0):
            if tau == 0.0:
                val = quad(psd, 0, np.inf)[0]
            else:  # R(tau) = int_0^inf Phi(Omega) cos(Omega V tau) dOmega, by QAWF
                val = quad(psd, 0, np.inf, weight="cos", wvar=V * tau)[0]
            expected = _dryden_correlation(sc, V, np.array([tau]))[i, 0]
            assert val == pytest.approx(expected, rel=1e-6, abs=1e-8 * sc.sigma_u**2)


@pytest.mark.parametrize("dt", STEPS)
def test_discrete_model_has_the_dryden_statistics_at_every_lag(dt):
    """The sampled process of the exact discretisation: C Phi^k P C^T = R(k dt), whatever dt."""
    t = _turbulence(height=1000.0)
    A, B, C = t.continuous_model()
    Phi, G = t.discrete_model(dt)
    P = scipy.linalg.solve_continuous_lyapunov(A, -B @ B.T)  # stationary covariance of the states
    np.testing.assert_allclose(Phi @ P @ Phi.T + G @ G.T, P, rtol=1e-10)  # stationary under the step too
    lag = round(t.scales.L_u / V / dt)  # L / V = 7 s
    k = np.unique(np.r_[0, 1, 7, lag, 3 * lag, np.arange(0, 5 * lag, 37)])
    cov = np.array([np.diag(C @ np.linalg.matrix_power(Phi, int(j)) @ P @ C.T) for j in k]).T
    np.testing.assert_allclose(cov, _dryden_correlation(t.scales, V, k * dt), rtol=1e-9, atol=1e-12)
    sigma2 = t.scales.sigma_u**2
    i = int(np.nonzero(k == lag)[0][0])
    assert cov[0, i] / sigma2 == pytest.approx(math.exp(-1), rel=1e-9)  # u: exp(-1) at L / V
    assert cov[1, i] / sigma2 == pytest.approx(math.exp(-1) / 2, rel=1e-9)  # v, w: exp(-1) / 2
    # the stationary start draws from P
    Phi_inf, G_inf = t.discrete_model(math.inf)
    assert not Phi_inf.any()
    np.testing.assert_allclose(G_inf @ G_inf.T, P, rtol=1e-10)


@pytest.mark.parametrize("dt", STEPS)
def test_long_seeded_run_has_the_dryden_variance_and_correlation(dt):
    """Sample statistics of 50,000 s of gusts (7000 correlation times) at two step sizes; tolerance: 4
    standard errors (6.7 % of sigma^2 for u). Measured (seed 2024): variance / sigma^2 = 0.971, 1.005, 1.011
    at 0.025 s and 0.984, 1.017, 1.015 at 0.1 s; correlation at L / V = 0.353, 0.179, 0.188 and 0.355,
    0.198, 0.188 (exp(-1) = 0.368, exp(-1) / 2 = 0.184)."""
    duration = 50_000.0
    t = _turbulence(height=1000.0, seed=2024)
    g = _series(t, dt, round(duration / dt))
    sigma2 = t.scales.sigma_u**2
    lag = round(t.scales.L_u / V / dt)
    var = g.var(axis=0) / sigma2
    rho = np.mean(g[:-lag] * g[lag:], axis=0) / sigma2
    # Standard error of a sample variance over T s: sigma^2 sqrt(2 int rho^2 / T); int rho^2 = L / V (u),
    # 7 L / (8 V) (v, w). The lagged product's is about the same size.
    se = np.sqrt(2 * np.array([1.0, 7 / 8, 7 / 8]) * t.scales.L_u / V / duration)
    assert np.all(np.abs(var - 1) < 4 * se), (var, se)
    assert np.all(np.abs(rho - [math.exp(-1), math.exp(-1) / 2, math.exp(-1) / 2]) < 4 * se), (rho, se)
    assert np.all(np.abs(g.mean(axis=0)) < 4 * np.sqrt(2 * t.scales.L_u / V / duration) * t.scales.sigma_u)
    assert np.all(4 * se < 0.07)  # "within a few per cent"


# --- the seeded stream ---------------------------------------------------------------------


def test_stream_is_pcg64_of_the_seed():
    t = _turbulence(seed=7)
    n = np.random.Generator(np.random.PCG64(7)).standard_normal(10)
    sigma, a, dt = t.scales.sigma_u, V / t.scales.L_u, 0.025
    u0 = sigma * n[0]  # the stationary start of u: sigma times the first normal
    assert t.gust_b[0] == u0
    t.advance(dt)
    assert t.gust_b[0] == pytest.approx(math.exp(-a * dt) * u0 + sigma * math.sqrt(1 - math.exp(-2 * a * dt)) * n[5],
                                        rel=1e-15)


def test_advance_applies_the_discrete_model():
    t = _turbulence(height=150.0, seed=3)
    t.advance(0.1)
    st = t.get_state()
    x0 = np.array(st["x"])
    g = np.random.Generator(np.random.PCG64(3))
    g.bit_generator.state = {"bit_generator": "PCG64", "has_uint32": 0, "uinteger": 0,
                             "state": {"state": int(st["rng"]["state"], 16), "inc": int(st["rng"]["inc"], 16)}}
    e = g.standard_normal(5)
    t.advance(0.1)
    Phi, G = t.discrete_model(0.1)
    _, _, C = t.continuous_model()
    np.testing.assert_allclose(t.get_state()["x"], Phi @ x0 + G @ e, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(t.gust_b, C @ (Phi @ x0 + G @ e), rtol=1e-13, atol=1e-14)


def test_same_seed_same_gusts_other_seed_other_gusts():
    for dt in STEPS:
        a, b = _series(_turbulence(seed=11), dt, 500), _series(_turbulence(seed=11), dt, 500)
        np.testing.assert_array_equal(a, b)
        assert not np.any(a == _series(_turbulence(seed=12), dt, 500))
    # a zero step changes and draws nothing
    t = _turbulence(seed=11)
    before = t.get_state()
    t.advance(0.0)
    assert t.get_state() == before


def test_golden_gusts():
    """Pins the stream (seed 7, dt 0.025 s, moderate at 1000 m, 75 m/s): PCG64, seeding and the
    filters are machine-independent; a change here changes every recorded turbulent run."""
    g = _series(_turbulence(airspeed=75.0, seed=7), 0.025, 401)
    expected = np.array(GOLDEN_GUSTS)
    np.testing.assert_allclose(g[[0, 1, 100, 400]], expected, rtol=1e-13, atol=1e-13)


#: u_g, v_g, w_g (m/s) at t = 0, 0.025, 2.5 and 10 s.
GOLDEN_GUSTS = [
    [0.0038865219145632953, -0.278144163587398, -2.6508852757700403],
    [-0.258358721852375, -0.04320035753075108, -2.8745773493479665],
    [-4.351058615939224, -4.847461593046532, -4.99072039641857],
    [-4.300596433815167, 4.3186831302819115, -2.3507691057942717],
]


# --- save and restore ------------------------------------------------------------------------


def test_turbulence_state_round_trip_through_json():
    t = _turbulence(seed=5)
    _series(t, 0.025, 123)
    saved = json.loads(json.dumps(t.get_state()))
    first = _series(t, 0.025, 300)
    other = _turbulence(seed=99)  # another instance, another seed: the state carries the generator
    other.set_state(saved)
    np.testing.assert_array_equal(_series(other, 0.025, 300), first)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda s: s.pop("x"), "keys"),
        (lambda s: s["x"].pop(), "list of 5"),
        (lambda s: s["x"].__setitem__(2, float("nan")), "x.2. = nan"),
        (lambda s: s["rng"].__setitem__("state", "12ab"), "rng.state"),
        (lambda s: s["rng"].__setitem__("state", "0x" + "f" * 33), "rng.state"),
        (lambda s: s["rng"].__setitem__("inc", "0x2"), "odd"),
        (lambda s: s["rng"].__setitem__("bit_generator", "MT19937"), "PCG64"),
        (lambda s: s["rng"].__setitem__("has_uint32", 2), "has_uint32"),
        (lambda s: s["rng"].__setitem__("uinteger", -1), "uinteger"),
    ],
)
def test_bad_turbulence_state_is_refused_whole(change, message):
    t = _turbulence(seed=5)
    good = t.get_state()
    bad = copy.deepcopy(good)
    change(bad)
    with pytest.raises(TurbulenceError, match=message):
        t.set_state(bad)
    assert t.get_state() == good


MODERATE = {"p_n_z_0": -1000.0, "v_b_x_0": 75.0, "psi_0": 0.4, "wind_n_x": 4.0, "turbulence": 2, "turbulence_seed": 7}
U_TRIM = np.array([267.0, 0.0, -1962.0, 0.0, 0.0, 0.0])


def _fly(plant: RigidBodyPlant, n: int, h: float = 0.1) -> np.ndarray:
    """The outputs after each of ``n`` steps at the trim input."""
    out = []
    for _ in range(n):
        plant.step(U_TRIM, h)
        out.append(plant_outputs(plant))
    return np.array(out)


def test_python_plant_state_repeats_the_gusts():
    plant = plant_from_parameters(MODERATE)
    _fly(plant, 20)
    saved = json.loads(json.dumps(plant.get_state()))
    first = _fly(plant, 50)
    fresh = plant_from_parameters({**MODERATE, "turbulence_seed": 8})  # the state brings its own generator
    fresh.set_state(saved)
    np.testing.assert_array_equal(_fly(fresh, 50), first)
    # the gusts act: the airspeed (output 15) and the velocity differ from the calm plant's
    calm = plant_from_parameters({**MODERATE, "turbulence": 0})
    calm_out = _fly(calm, 70)[20:]
    assert np.max(np.abs(calm_out[:, 15] - first[:, 15])) > 1.0
    assert np.max(np.abs(calm_out[:, 3:6] - first[:, 3:6])) > 1e-3
    with pytest.raises(ValueError, match="no turbulence"):
        calm.set_state(saved)
    with pytest.raises(ValueError, match="missing"):
        fresh.set_state({**saved, "turbulence": None})


def test_gusts_enter_the_drag_as_air_velocity():
    """One sub-step from rest in the air mass: with the body at the gust's velocity there is no drag."""
    plant = plant_from_parameters(MODERATE)
    gust = np.array(plant.turbulence.gust_b)
    from plant.dynamics import f_quat, rotation_nb

    R = rotation_nb(0.0, 0.0, 0.4)
    s = plant.s.copy()
    s[3:6] = R.T @ plant.wind_n + gust  # moving with the air
    hover = np.array([0.0, 0.0, -plant.params.mass * plant.params.g, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(f_quat(s, hover, plant.params, plant.wind_n, True, tuple(gust))[3:6], 0.0, atol=1e-12)
    assert airspeed(plant) == pytest.approx(np.linalg.norm(plant.s[3:6] - R.T @ plant.wind_n - gust), rel=1e-15)


def _adapter(values: dict):
    from fmu_src.fmi.uav_plant_fmu import UavPlant
    from fmu_src.fmi.variables import PLANT_VARIABLES

    vr = {v.name: i for i, v in enumerate(PLANT_VARIABLES)}
    s = UavPlant(instance_name="p")
    for name, value in values.items():
        (s.set_integer if isinstance(value, int) else s.set_real)([vr[name]], [value])
    s.exit_initialization_mode()
    outs = [vr[v.name] for v in PLANT_VARIABLES if v.causality == "output"]
    return s, outs


def _adapter_steps(s, outs, t0: float, n: int) -> np.ndarray:
    rows = []
    for k in range(n):
        assert s.do_step(t0 + 0.1 * k, 0.1)
        rows.append(s.get_real(outs))
    return np.array(rows)


def test_plant_adapter_state_repeats_the_gusts():
    s, outs = _adapter(MODERATE)
    _adapter_steps(s, outs, 0.0, 10)
    data = s._fmu_state_to_bytes(s._get_fmu_state())
    first = _adapter_steps(s, outs, 1.0, 40)
    fresh, _ = _adapter({**MODERATE, "turbulence_seed": 1})
    fresh._set_fmu_state(fresh._fmu_state_from_bytes(data))
    assert not [m.msg for m in fresh.log_queue]
    np.testing.assert_array_equal(_adapter_steps(fresh, outs, 1.0, 40), first)


def test_plant_adapter_refuses_a_bad_turbulence_state_whole():
    s, outs = _adapter(MODERATE)
    _adapter_steps(s, outs, 0.0, 5)
    state = s._get_fmu_state()
    before = json.dumps(state)
    for change in (
        lambda st: st.__setitem__("turbulence", None),
        lambda st: st["turbulence"]["rng"].__setitem__("inc", "0x4"),
        lambda st: st["values"].__setitem__("turbulence", 0),  # a state of a plant without turbulence
    ):
        bad = json.loads(before)
        change(bad)
        s._set_fmu_state(bad)
        assert "nothing changed" in s.log_queue[-1].msg and "turbulence" in s.log_queue[-1].msg
        assert json.dumps(s._get_fmu_state()) == before


def test_plant_adapter_refuses_turbulence_without_airspeed():
    from fmu_src.fmi.uav_plant_fmu import PlantConfigError

    with pytest.raises(PlantConfigError, match="invalid turbulence parameters.*airspeed"):
        _adapter({**MODERATE, "v_b_x_0": 0.5, "wind_n_x": 0.0})


def test_plant_fmu_state_repeats_the_gusts(fmus):
    from fmu_src.fmi.variables import PLANT_VARIABLES
    from orchestrator.master import FmuComponent

    def steps(p, t0: float, n: int) -> np.ndarray:
        rows = []
        for k in range(n):
            p.set_inputs(p.inputs, U_TRIM, t0 + 0.1 * k)
            p.do_step(t0 + 0.1 * k, 0.1)
            rows.append(p.get_outputs(t0 + 0.1 * (k + 1)))
        return np.array(rows)

    p = FmuComponent(fmus["plant"], "turb_state", MODERATE, PLANT_VARIABLES)
    try:
        steps(p, 0.0, 10)
        st = p.fmu.getFMUstate()
        data = p.fmu.serializeFMUstate(st)
        first = steps(p, 1.0, 40)
        p.fmu.setFMUstate(st)
        np.testing.assert_array_equal(steps(p, 1.0, 40), first)
        p.fmu.freeFMUstate(st)
    finally:
        p.close()
    q = FmuComponent(fmus["plant"], "turb_state2", {**MODERATE, "turbulence_seed": 3}, PLANT_VARIABLES)
    try:
        q.fmu.setFMUstate(q.fmu.deSerializeFMUstate(data))
        np.testing.assert_array_equal(steps(q, 1.0, 40), first)
    finally:
        q.close()
    # and the Python plant, with the same parameters, flies the same gusts
    plant = plant_from_parameters(MODERATE)
    py = []
    for _ in range(50):
        plant.step(U_TRIM, 0.1)
        py.append(plant_outputs(plant))
    np.testing.assert_allclose(np.array(py)[10:], first, rtol=0, atol=1e-9)


# --- turbulence 0 changes nothing -------------------------------------------------------------

#: SHA-256 of the little-endian float64 outputs of :func:`_reference_run`, recorded with the plant
#: of commit 682cba3, before turbulence existed.
REFERENCE_SHA256 = {
    "calm": "c3dde3642aa07acb0007f258ab9a7349644f5a564a1cc1281e2c36b144cca480",
    "wind": "d129d70efe625147cee869bc253c72df1119fc69d00e084a4a9cd696883df7ff",
}
REFERENCE_VALUES = {
    "calm": {"p_n_z_0": -1000.0, "v_b_x_0": 75.0},
    "wind": {"p_n_z_0": -1000.0, "v_b_x_0": 75.0, "psi_0": 0.3, "wind_n_x": 3.0, "wind_n_y": -2.0, "wind_n_z": 0.5},
}


def _reference_inputs(k: int) -> np.ndarray:
    """Exact in binary floating point, so the reference does not depend on a libm."""
    return np.array([900.0 + 40.0 * (k % 7), 5.0 * (k % 5) - 10.0, -1962.0 + 30.0 * (k % 11 - 5),
                     2.0 * (k % 3 - 1), -3.0 * (k % 4 - 1.5), float(k % 5 - 2)])


def _reference_run(step) -> str:
    """300 communication steps of 0.1 s and 0.07 s; the SHA-256 of every output after each."""
    out = [step(_reference_inputs(k), 0.1 if k % 3 else 0.07) for k in range(300)]
    return hashlib.sha256(np.array(out).astype("<f8").tobytes()).hexdigest()


@pytest.mark.parametrize("case", sorted(REFERENCE_VALUES))
@pytest.mark.parametrize("turbulence", [None, 0])
def test_turbulence_zero_is_the_plant_before_turbulence(case, turbulence, monkeypatch):
    import plant.integrators

    def no_turbulence(*args, **kwargs):
        raise AssertionError("turbulence = 0 built a turbulence model")

    monkeypatch.setattr(plant.integrators, "DrydenTurbulence", no_turbulence)
    values = dict(REFERENCE_VALUES[case])
    if turbulence is not None:
        values.update(turbulence=turbulence, turbulence_seed=12345)
    p = plant_from_parameters(values)
    assert p.turbulence is None

    def step(u, h):
        p.step(u, h)
        return plant_outputs(p)

    assert _reference_run(step) == REFERENCE_SHA256[case]
    assert p.get_state()["turbulence"] is None


def test_plant_fmu_with_turbulence_zero_is_the_plant_before_turbulence(fmus):
    from fmu_src.fmi.variables import PLANT_VARIABLES
    from orchestrator.master import FmuComponent

    p = FmuComponent(fmus["plant"], "turb_zero", {**REFERENCE_VALUES["wind"], "turbulence": 0}, PLANT_VARIABLES)
    t = [0.0]
    try:

        def step(u, h):
            p.set_inputs(p.inputs, u, t[0])
            p.do_step(t[0], h)
            t[0] += h
            return p.get_outputs(t[0])

        assert _reference_run(step) == REFERENCE_SHA256["wind"]
    finally:
        p.close()


# --- the scenario field and the closed loop -----------------------------------------------------


def _default_with_turbulence(tmp_path, extra: str = "turbulence = 2\nturbulence_seed = 7\n"):
    from orchestrator.scenario import load_scenario, shipped_scenarios

    text = shipped_scenarios()["default"].read_text()
    path = tmp_path / "default.toml"
    path.write_text(text + "\n[aircraft.plant]\n" + extra)
    return load_scenario(path)


def test_scenario_sets_turbulence_for_both_plants(tmp_path):
    from orchestrator.master import PythonPlantComponent
    from orchestrator.scenario import ScenarioError

    scn = _default_with_turbulence(tmp_path)
    values = scn.aircraft[0].plant_parameters()
    assert values["turbulence"] == 2 and values["turbulence_seed"] == 7
    py = PythonPlantComponent("uav1_plant", values)
    assert py.plant.turbulence.seed == 7
    assert py.plant.turbulence.scales == dryden_scales(2, 1000.0)
    for bad, message in (("turbulence = 4", r"\[0, 3\]"), ("turbulence = 1.5", "integer"),
                         ("turbulence_seed = -1", "range")):
        with pytest.raises(ScenarioError, match=message) as exc:
            _default_with_turbulence(tmp_path, bad + "\n")
        assert "aircraft[0].plant." + bad.split()[0] in str(exc.value)


@pytest.fixture(scope="module")
def moderate_run(fmus, tmp_path_factory):
    from orchestrator.master import run

    scn = _default_with_turbulence(tmp_path_factory.mktemp("turb"))
    return run(scn, fmus["controller"], fmus["plant"], progress=False)


def test_default_mission_in_moderate_turbulence(moderate_run):
    from orchestrator.metrics import WAYPOINT_TOLERANCE, run_metrics

    m = run_metrics(moderate_run)["aircraft"]["uav1"]
    ac = moderate_run.aircraft[0]
    # the gusts were there: airspeed minus ground-relative speed spreads by about sigma_u (3.16 m/s)
    v_b = np.linalg.norm(np.column_stack([ac.signal(n) for n in ("v_b_x", "v_b_y", "v_b_z")]), axis=1)
    spread = float(np.std(ac.signal("airspeed") - v_b))
    assert 0.5 * 3.16 < spread < 1.5 * 3.16
    # the tolerances of the metrics and of tests/test_closed_loop.py: speed 75 m/s +- 5 % in
    # cruise and +- 10 % in turns, every waypoint within WAYPOINT_TOLERANCE of its fly-by allowance,
    # no solver failure
    assert m["max_dev_cruise"] <= 0.05 * 75.0, m["max_dev_cruise"]
    assert m["max_dev_turn"] <= 0.10 * 75.0, m["max_dev_turn"]
    assert m["waypoints_reached"] == 4, m["waypoint_miss"]
    assert all(d <= a + WAYPOINT_TOLERANCE for d, a in zip(m["waypoint_miss"], m["waypoint_allowance"]))
    assert m["mission_complete"]
    assert m["solver_failures"] == 0
    assert m["limit_exceedances_total"] == 0, m["limit_exceedances"]  # bank, pitch, airspeed, stall, climb, descent


def test_head_on_in_moderate_turbulence(fmus):
    """The shipped head-on encounter with moderate turbulence on the plant (seed 7): the keep-out
    holds, the speed stays in its band, the waypoint is reached, no solver failure and no sample
    beyond a protection (measured: 166.7 m, bank at most 24.0 deg, 0 exceedances)."""
    from orchestrator.master import run
    from orchestrator.metrics import run_metrics, suite_row
    from orchestrator.scenario import load_scenario

    scn = load_scenario("head_on")
    for ac in scn.aircraft:
        ac.plant.update(turbulence=2, turbulence_seed=7)
    m = run_metrics(run(scn, fmus["controller"], fmus["plant"], progress=False))
    a = m["aircraft"]["uav1"]
    assert suite_row(m, avoid=True)["pass"]
    assert m["pairs"] and not any(p["loss_of_separation"] or p["nmac"] for p in m["pairs"])
    assert a["max_dev_cruise"] <= 0.05 * 75.0 and a["solver_failures"] == 0
    assert a["limit_exceedances_total"] == 0, a["limit_exceedances"]


def test_python_plant_flies_the_same_turbulent_mission(fmus, moderate_run, tmp_path):
    from orchestrator.master import run

    scn = _default_with_turbulence(tmp_path)
    scn.simulation.plant = "python"
    scn.simulation.stop_time = 30.0
    py = run(scn, fmus["controller"], None, progress=False)
    n = len(py.time)
    np.testing.assert_allclose(py.aircraft[0].plant, moderate_run.aircraft[0].plant[:n], rtol=0, atol=1e-6)
