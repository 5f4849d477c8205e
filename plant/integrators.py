"""Fixed-step RK4 integration, with sub-steps inside each communication step."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from plant.dynamics import f_quat, internal_from_state, saturate, state_from_internal
from plant.params import AirframeParams
from plant.state import STATE_NAMES as STATE_NAMES_


def rk4_step(fun: Callable[[np.ndarray], np.ndarray], s: np.ndarray, dt: float) -> np.ndarray:
    """One classical 4th-order Runge-Kutta step of ``s' = fun(s)`` over ``dt`` seconds."""
    k1 = fun(s)
    k2 = fun(s + 0.5 * dt * k1)
    k3 = fun(s + 0.5 * dt * k2)
    k4 = fun(s + dt * k3)
    return s + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


class RigidBodyPlant:
    """The plant as a plain Python model: quaternion state, RK4 with sub-steps.

    Parameters
    ----------
    params : AirframeParams
    x0 : numpy.ndarray, shape (12,)
        Initial state in the layout of :mod:`plant.state`.
    wind_n : numpy.ndarray, shape (3,), optional
        Constant wind, NED, m/s.
    max_substep : float
        Largest RK4 sub-step, s. A communication step ``h`` is split into
        ``ceil(h / max_substep)`` equal sub-steps.
    drag : bool
        Include aerodynamic drag.
    """

    def __init__(
        self,
        params: AirframeParams,
        x0: np.ndarray,
        wind_n: np.ndarray | None = None,
        max_substep: float = 0.025,
        drag: bool = True,
    ) -> None:
        if not max_substep > 0.0:
            raise ValueError(f"max_substep = {max_substep!r} s: must be > 0")
        self.params = params
        self.wind_n = None if wind_n is None else np.asarray(wind_n, float)
        self.max_substep = float(max_substep)
        self.drag = drag
        self.s = internal_from_state(np.asarray(x0, float))

    @property
    def x(self) -> np.ndarray:
        """Current 12-state (Euler) vector, shape (12,)."""
        return state_from_internal(self.s)

    def step(self, u: np.ndarray, h: float) -> np.ndarray:
        """Advance by a communication step ``h`` s with the input held (ZOH).

        The input is saturated at the airframe limits first.

        Returns
        -------
        numpy.ndarray, shape (12,)
            State at the end of the step.
        """
        u_sat = saturate(np.asarray(u, float), self.params)
        n = max(1, int(np.ceil(h / self.max_substep - 1e-9)))
        dt = h / n

        def rhs(s: np.ndarray) -> np.ndarray:
            return f_quat(s, u_sat, self.params, self.wind_n, self.drag)

        s = self.s
        for _ in range(n):
            s = rk4_step(rhs, s, dt)
            s[6:10] /= np.linalg.norm(s[6:10])  # keep the quaternion on the unit sphere
        self.s = s
        return self.x


def plant_from_parameters(values: dict[str, float]) -> RigidBodyPlant:
    """Build the plant from named parameter values, as the plant FMU and the master do.

    Names: the :class:`AirframeParams` fields, ``<state>_0`` for the initial state
    (e.g. ``p_n_z_0``, ``v_b_x_0``), ``wind_n_x``/``wind_n_y``/``wind_n_z`` (m/s) and
    ``max_substep`` (s). Missing names take their defaults (zero initial state, no wind).

    Raises
    ------
    ValueError
        Invalid airframe parameters (the message names the field).
    """
    from dataclasses import fields as _fields

    from plant.state import STATE_NAMES

    airframe = AirframeParams(**{f.name: float(values[f.name]) for f in _fields(AirframeParams) if f.name in values})
    x0 = np.array([float(values.get(f"{n}_0", 0.0)) for n in STATE_NAMES])
    wind = np.array([float(values.get(f"wind_n_{a}", 0.0)) for a in "xyz"])
    return RigidBodyPlant(
        airframe, x0, wind_n=wind if np.any(wind) else None, max_substep=float(values.get("max_substep", 0.025))
    )


#: Names of :func:`plant_outputs`, in order.
OUTPUT_NAMES = (*STATE_NAMES_, "v_n_x", "v_n_y", "v_n_z", "airspeed")


def plant_outputs(plant: RigidBodyPlant) -> np.ndarray:
    """Everything the plant publishes: 12 states, NED velocity (m/s), airspeed (m/s).

    Returns
    -------
    numpy.ndarray, shape (16,)
        In the order of :data:`OUTPUT_NAMES`.
    """
    from plant.dynamics import quat_to_rotation

    v_n = quat_to_rotation(plant.s[6:10]) @ plant.s[3:6]
    return np.concatenate([plant.x, v_n, [airspeed(plant)]])


def airspeed(plant: RigidBodyPlant) -> float:
    """Magnitude of the air-relative velocity of a plant, m/s."""
    from plant.dynamics import quat_to_rotation

    v_b = plant.s[3:6]
    if plant.wind_n is not None:
        v_b = v_b - quat_to_rotation(plant.s[6:10]).T @ plant.wind_n
    return float(np.sqrt(v_b @ v_b))
