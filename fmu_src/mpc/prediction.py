"""The prediction model: SDC matrices (or a neural network), coupling and zero-order hold.

Per node ``j`` of the grid the continuous model ``x' = A_c(x) x + B_c u (+ c)`` is
formed at the linearisation state and discretised exactly over ``dt_j``
(:class:`fmu_src.mpc.discretize.BatchZoh`). With ``attitude_coupling`` the position rows
get the Jacobian of ``R(Theta) v`` with respect to the attitude; with a neural network the
rows of ``v_b'`` and ``omega_b'`` are its back-propagated linearisation (``"full"``) or are
corrected by it (``"residual"``). Inputs are scaled by their half range ``u_scale``.
"""

from __future__ import annotations

import math

import numpy as np

from fmu_src.mpc.discretize import BatchZoh
from fmu_src.mpc.kernels import Kernels
from fmu_src.mpc.nn import NnModel, sdc_xdot
from fmu_src.mpc.sdc import SdcModel, position_attitude_jacobian
from fmu_src.mpc.settings import ConfigError, MpcSettings
from fmu_src.mpc.wind import drag_in_wind
from plant.params import AirframeParams
from plant.state import EUL, I_PSI, I_U, N_U, N_X, POS

#: Rows of the accelerations ``[v_b', omega_b']`` in the state derivative.
ACCEL_ROWS = [3, 4, 5, 9, 10, 11]
#: Network kind each ``prediction_model`` needs.
NN_KIND = {1: "full", 2: "residual"}


def continuous_pattern() -> tuple[np.ndarray, np.ndarray]:
    """Where ``A_c`` and ``B_c`` of every prediction model can be non-zero: masks (12, 12) and (12, 7).

    The structure all three models share: the equations of motion do not depend on the position
    (translation invariance), and of the rates only the north and east position rates depend on the
    heading (``R(Theta) v_b``; the body accelerations, the Euler rates and the down rate are invariant
    under a rotation about the vertical). The SDC blocks (:mod:`fmu_src.mpc.sdc`), the attitude
    coupling (:func:`fmu_src.mpc.sdc.position_attitude_jacobian`), the drag in a wind (its heading
    dependence is in the affine column, :func:`fmu_src.mpc.wind.drag_in_wind`) and the networks
    (their inputs :data:`fmu_src.mpc.nn.FEATURE_STATES` hold neither) keep to it. The inputs and the
    affine column (the 7th) may reach every row.
    """
    a = np.ones((N_X, N_X), bool)
    a[:, POS] = False
    a[:, I_PSI] = False
    a[[POS.start, POS.start + 1], I_PSI] = True
    return a, np.ones((N_X, N_U + 1), bool)


def zoh_pattern(a_mask: np.ndarray, b_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the zero-order hold of a continuous pattern can be non-zero: masks of ``Ad`` and ``Bd``.

    ``Ad = expm(A_c dt)`` is a power series in ``A_c``: its entry ``(i, j)`` can be non-zero only if
    state ``j`` reaches the rate of state ``i`` through a chain of ``A_c``'s entries (or ``i = j``),
    and ``Bd = (integral of expm) B_c`` only where such a chain ends at an input. So ``Ad``'s mask is
    the reflexive transitive closure of ``a_mask`` (n, n), and ``Bd``'s that closure times ``b_mask``
    (n, m), in Boolean arithmetic.
    """
    a = np.asarray(a_mask, bool)
    reach = a | np.eye(a.shape[0], dtype=bool)
    while True:
        nxt = (reach.astype(int) @ reach.astype(int)) > 0
        if np.array_equal(nxt, reach):
            break
        reach = nxt
    return reach, (reach.astype(int) @ np.asarray(b_mask, bool).astype(int)) > 0


def qp_pattern() -> tuple[np.ndarray, np.ndarray]:
    """Masks of the entries of ``Ad`` (12, 12) and ``Bd`` (12, 6) that the QP's pattern holds.

    One pattern for every prediction model, so that one OSQP set-up (and one generated solver in
    the native build) serves them all: :func:`zoh_pattern` of :func:`continuous_pattern`. The
    entries left out are exact zeros of every model's ``Ad`` (the position columns are unit
    vectors; the heading column reaches only the north and east positions); leaving them out of
    the KKT matrix makes OSQP's factorisation and solves cheaper (``benchmarks/qp_pattern.py``).
    """
    a, b = continuous_pattern()
    ad, bd = zoh_pattern(a, b)
    return ad, bd[:, :N_U]


def checked_network(model: int, nn: NnModel | None, airframe: AirframeParams) -> NnModel | None:
    """The network for ``prediction_model``, checked against the airframe.

    Raises
    ------
    ConfigError
        No network or the wrong kind for the model, or one trained for other parameters.
    """
    if model == 0:
        return None
    kind = NN_KIND[model]
    if nn is None:
        raise ConfigError(f"prediction_model = {model} needs neural-network weights ({kind!r} kind); none loaded")
    if nn.kind != kind:
        raise ConfigError(f"prediction_model = {model} needs a {kind!r} network; the weights hold {nn.kind!r}")
    # The residual is mostly the drag, so the aerodynamic parameters must match too.
    for name in ("mass", "J_xx", "J_yy", "J_zz", "g", "rho", "CdA_x", "CdA_y", "CdA_z"):
        a, b = getattr(nn.params, name), getattr(airframe, name)
        if not math.isclose(a, b, rel_tol=1e-9):
            raise ConfigError(
                f"{name} = {b!r}: the neural-network weights were trained for {name} = {a!r}; "
                "retrain them for this airframe (uavmpc train) or use prediction_model = 0"
            )
    return nn


class PredictionModel:
    """Discrete-time prediction model of the MPC on a fixed grid.

    Parameters
    ----------
    airframe : plant.params.AirframeParams
    settings : MpcSettings
        ``prediction_model``, ``attitude_coupling`` and ``model_drag`` are used.
    dt : numpy.ndarray, shape (N,)
        Step lengths of the grid, s.
    nn : NnModel, optional
        Network for ``prediction_model`` 1 or 2 (checked by :func:`checked_network`).
    kernels : Kernels, optional
        Compiled SDC matrices, Jacobians and ZOH; numpy when None.

    Attributes
    ----------
    u0 : numpy.ndarray, shape (6,)
        Input the scaled deviations are taken from (gravity balance), N and N m.
    u_scale : numpy.ndarray, shape (6,)
        Half ranges of the inputs, N and N m.
    """

    def __init__(
        self,
        airframe: AirframeParams,
        settings: MpcSettings,
        dt: np.ndarray,
        nn: NnModel | None = None,
        kernels: Kernels | None = None,
    ) -> None:
        self.airframe = airframe
        self.kernels = kernels
        self.N = len(dt)
        self.coupling = settings.attitude_coupling
        self.nn = checked_network(settings.prediction_model, nn, airframe)
        # The residual network was trained on top of the SDC model without drag.
        drag = settings.model_drag if self.nn is None else False
        self.sdc = SdcModel(airframe, drag=drag)
        a = airframe
        self._sdc_par = np.array([a.mass, a.g, a.rho, a.CdA_x, a.CdA_y, a.CdA_z, a.J_xx, a.J_yy, a.J_zz])
        self.u0 = self.sdc.u0
        self.u_scale = 0.5 * (a.u_max - a.u_min)
        self.B_scaled = self.sdc.B * self.u_scale
        self._B_aff = np.zeros((self.N, N_X, N_U + 1))
        # Similarity scaling for the matrix exponential: attitude and rates in units of
        # 1/30 rad, normal force and moments in smaller units, so that the 75 m/s entries
        # of S(v_b) and d(R v)/dTheta no longer dominate the norm (fewer squarings).
        zoh_x_scale = np.array([1.0] * 6 + [1.0 / 30.0] * 6)
        zoh_u_scale = np.array([1.0, 1.0, 0.1, 1.0 / 30.0, 1.0 / 30.0, 1.0 / 30.0, 1.0 / 30.0])
        # The inputs, plus the affine column (coupling, NN) as a 7th input held at 1.
        self._zoh = BatchZoh(dt, N_X, N_U + 1, zoh_x_scale, zoh_u_scale, kernels)
        self._zoh_plain = BatchZoh(dt, N_X, N_U, zoh_x_scale, zoh_u_scale[:N_U], kernels)

    @property
    def drag(self) -> bool:
        """The SDC part models quadratic drag."""
        return self.sdc.drag

    def trim_state(self, speed: float) -> np.ndarray:
        """Straight and level flight at ``speed`` m/s, heading north, shape (12,)."""
        x = np.zeros(N_X)
        x[I_U] = speed
        return x

    def trim(self, speed: float) -> np.ndarray:
        """Level-flight input of the prediction model at ``speed`` m/s, shape (6,), N and N m."""
        u = self.u0.copy()
        if self.sdc.drag:
            p = self.airframe
            u[0] += 0.5 * p.rho * speed * speed * p.CdA_x
        if self.nn is not None:
            # Newton on the network's accelerations: the input that makes them vanish.
            x = self.trim_state(speed)[None, :]
            for _ in range(4):
                a = self.accelerations(x, u[None, :])[0]
                _, J_u = self.nn.jacobians(x, u[None, :])
                if self.nn.kind == "residual":
                    J_u = J_u + self.sdc.B[ACCEL_ROWS][None, :, :]
                u = u - np.linalg.lstsq(J_u[0], a, rcond=None)[0]
        return u

    def accelerations(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``[v_b', omega_b']`` (K, 6) of the network model at states (K, 12) and total inputs (K, 6)."""
        a = self.nn.predict_accel(x, u)
        if self.nn.kind == "residual":
            a = a + sdc_xdot(self.sdc, x, u)[:, ACCEL_ROWS]
        return a

    def sdc_matrices(self, lin: np.ndarray) -> np.ndarray:
        """``A_c`` (N, 12, 12) of the SDC model at the states ``lin`` (N, 12), compiled if available."""
        if self.kernels is None:
            return self.sdc.A(lin)
        return self.kernels.sdc_a(lin, self._sdc_par, self.sdc.drag)

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """:func:`fmu_src.mpc.sdc.position_attitude_jacobian` (K, 3, 3) at states (K, 12), compiled if available."""
        if self.kernels is None:
            return position_attitude_jacobian(x)
        return self.kernels.position_attitude_jacobian(x)

    def discretise(
        self, lin: np.ndarray, Jp: np.ndarray, u_lin: np.ndarray | None = None, wind_n: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """ZOH of the prediction model along ``lin`` (N, 12): ``Ad``, ``Bd`` (scaled inputs), affine term.

        ``Jp`` (N, 3, 3) is :func:`fmu_src.mpc.sdc.position_attitude_jacobian` at ``lin``, used
        when ``attitude_coupling`` is on. With a neural network, ``u_lin`` (N, 6) are the
        total inputs of the plan there: the network is linearised at ``(lin, u_lin)`` with
        its own back-propagated Jacobians and the rows of ``v_b'`` and ``omega_b'`` become
        (full) or gain (residual) that linearisation; the kinematic rows stay the SDC blocks.
        ``wind_n`` (3,), NED, m/s: the drag of the SDC model acts on the air-relative velocity
        (:func:`fmu_src.mpc.wind.drag_in_wind`); None or zero is calm air.

        Returns
        -------
        Ad : numpy.ndarray, shape (N, 12, 12)
        Bd : numpy.ndarray, shape (N, 12, 6)
        e : numpy.ndarray, shape (N, 12)
        """
        A = self.sdc_matrices(lin)
        windy = wind_n is not None and self.sdc.drag and bool(np.any(wind_n))
        if not (self.coupling or self.nn is not None or windy):
            Ad, Bd = self._zoh_plain(A, self.B_scaled)
            return Ad, Bd, np.zeros((self.N, N_X))
        # Affine column so that the model stays exact on the linearisation trajectory.
        B = self._B_aff
        B[:, :, :N_U] = self.B_scaled
        B[:, :, N_U] = 0.0
        if windy:
            diag, affine = drag_in_wind(lin, wind_n, self.airframe)
            A[:, 3, 3], A[:, 4, 4], A[:, 5, 5] = diag[:, 0], diag[:, 1], diag[:, 2]
            B[:, 3:6, N_U] = affine
        if self.coupling:
            A[:, 0:3, 6:9] = Jp
            B[:, 0:3, N_U] = -np.einsum("kij,kj->ki", Jp, lin[:, EUL])
        if self.nn is not None:
            rows = ACCEL_ROWS
            a = self.nn.predict_accel(lin, u_lin)
            J_x, J_u = self.nn.jacobians(lin, u_lin)
            c = a - np.einsum("kij,kj->ki", J_x, lin) - np.einsum("kij,kj->ki", J_u, u_lin - self.u0)
            if self.nn.kind == "full":
                A[:, rows, :] = J_x
                B[:, rows, :N_U] = J_u * self.u_scale
                B[:, rows, N_U] = c
            else:
                A[:, rows, :] += J_x
                B[:, rows, :N_U] += J_u * self.u_scale
                B[:, rows, N_U] += c
        Ad, Bd = self._zoh(A, B)
        return Ad, Bd[:, :, :N_U], Bd[:, :, N_U]
