"""The fallback policy: the safe command when a sample yields no usable plan.

In order of preference: the previous plan, shifted to now and flown open loop (for at
most ``N - 1`` samples); with a usable measurement, a wings-level recovery law; without
one, trim level flight. The status says which was applied.
"""

from __future__ import annotations

import math

import numpy as np

from fmu_src.mpc.guidance import wrap_angle
from fmu_src.mpc.plan import PlanMemory
from fmu_src.mpc.status import Status
from fmu_src.mpc.wind import SPEED_AIR, body_wind
from plant.params import AirframeParams
from plant.state import EUL, I_PHI, I_THETA, I_U, RATE

#: Wings-level recovery law (:meth:`FallbackPolicy.recovery_command`): natural frequency, rad/s,
#: damping ratio and speed gain, 1/s. Slow enough for any airframe's moment limits to follow.
RECOVERY_OMEGA = 1.5
RECOVERY_ZETA = 0.8
RECOVERY_SPEED_GAIN = 0.2


class FallbackPolicy:
    """Safe commands without a solved plan.

    Parameters
    ----------
    airframe : plant.params.AirframeParams
    plan : PlanMemory
        The plan to fly open loop (aged by one sample per use).
    u0, u_scale : numpy.ndarray, shape (6,)
        Input offset and half ranges of the scaled plan inputs, N and N m.
    u_trim : numpy.ndarray, shape (6,)
        Trim input at the commanded speed, N and N m.
    speed_cmd : float
        Commanded speed, m/s.
    speed_mode : int
        What the recovery law holds: the airspeed (``SPEED_AIR``, 0) from the wind it is given, or
        the body-x speed over ground (1).
    """

    def __init__(
        self,
        airframe: AirframeParams,
        plan: PlanMemory,
        u0: np.ndarray,
        u_scale: np.ndarray,
        u_trim: np.ndarray,
        speed_cmd: float,
        speed_mode: int = SPEED_AIR,
    ) -> None:
        self.airframe, self.plan = airframe, plan
        self.u0, self.u_scale, self.u_trim, self.speed_cmd = u0, u_scale, u_trim, speed_cmd
        self.speed_mode = speed_mode

    def command(
        self, bad_input: bool, x: np.ndarray | None, wind_n: np.ndarray | None = None
    ) -> tuple[np.ndarray, Status, bool]:
        """The safe command for this sample.

        Parameters
        ----------
        bad_input : bool
            The measurement was rejected (else the solve failed).
        x : numpy.ndarray, shape (12,), or None
            A usable measurement, for the recovery law.
        wind_n : numpy.ndarray, shape (3,), or None
            The wind the controller is given, NED, m/s (None: calm air), for the recovery law.

        Returns
        -------
        u : numpy.ndarray, shape (6,)
            Command within the airframe limits, N and N m.
        status : Status
        plan_used_up : bool
            No plan was left: the caller starts the next solve cold.
        """
        p = self.airframe
        du = self.plan.open_loop_input()
        if du is not None:
            u = np.clip(self.u0 + du * self.u_scale, p.u_min, p.u_max)
            return u, Status.BAD_INPUT_PLAN if bad_input else Status.PLAN, False
        u = np.clip(self.u_trim, p.u_min, p.u_max) if x is None else self.recovery_command(x, wind_n)
        return u, Status.BAD_INPUT_TRIM if bad_input else Status.RECOVERY, True

    def trim_command(self) -> np.ndarray:
        """Trim level flight at the commanded speed, within the limits, shape (6,)."""
        return np.clip(self.u_trim, self.airframe.u_min, self.airframe.u_max)

    def held_speed(self, x: np.ndarray, wind_n: np.ndarray | None = None) -> float:
        """The speed the recovery law holds: the body-x airspeed ``v_b_x - (R_nb^T wind_n)_x`` in
        airspeed mode (the body-x ground speed without a wind), the body-x ground speed in
        ground-speed mode, m/s."""
        u = float(x[I_U])
        if self.speed_mode == SPEED_AIR and wind_n is not None:
            u -= float(body_wind(np.asarray(x[EUL], float)[None, :], wind_n)[0, 0])
        return u

    def recovery_command(self, x: np.ndarray, wind_n: np.ndarray | None = None) -> np.ndarray:
        """Wings-level recovery, the safe command when there is a measurement but no plan, shape (6,).

        Fixed controls (trim) do not bring an aircraft back from an unusual attitude, so, as a
        pilot would: unload (normal force scaled by ``max(cos phi, 0)``), roll wings level, level
        the pitch and damp the rates with a second-order law of natural frequency
        :data:`RECOVERY_OMEGA` and damping :data:`RECOVERY_ZETA` per axis (moments = inertia times
        the wanted angular acceleration), and hold the commanded speed with the thrust: the
        airspeed from the wind ``wind_n`` (NED, m/s) in airspeed mode (:meth:`held_speed`).
        """
        p = self.airframe
        J = np.array([p.J_xx, p.J_yy, p.J_zz])
        wn, zeta = RECOVERY_OMEGA, RECOVERY_ZETA
        att_err = np.array([wrap_angle(float(x[I_PHI])), float(x[I_THETA]), 0.0])
        u = self.u_trim.copy()
        u[3:6] = J * (-(wn * wn) * att_err - 2.0 * zeta * wn * x[RATE])
        u[2] = self.u_trim[2] * max(math.cos(att_err[0]), 0.0)
        u[0] = self.u_trim[0] + p.mass * RECOVERY_SPEED_GAIN * (self.speed_cmd - self.held_speed(x, wind_n))
        u[1] = 0.0
        return np.clip(u, p.u_min, p.u_max)
