"""Typed settings of the controller: what the maths is configured with.

Frozen dataclasses, one per concern, grouped in :class:`ControllerConfig`. They carry
values in SI units and know nothing of FMI: the FMI layer builds them from the variable
table with one validator (:func:`fmu_src.fmi.config.controller_config`), which is also where
the defaults live (the table's start values). A library user can build them directly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant.params import AirframeParams

#: Largest number of waypoints of a mission.
MAX_WAYPOINTS = 16
#: Number of points of the predicted path that the controller outputs.
PLAN_POINTS = 12
#: Largest wind component the controller accepts as an input, m/s.
WIND_MAX = 150.0


class ConfigError(ValueError):
    """A controller setting or the mission is invalid; the message names the variable."""


@dataclass(frozen=True)
class MpcSettings:
    """The prediction and the solver.

    Attributes
    ----------
    sample_period : float
        Controller sample period and first step of the prediction grid, s.
    horizon_steps : int
        Number of prediction steps ``N``.
    lookahead : float
        Length of the prediction horizon, s (a geometric grid when ``> N * sample_period``).
    prediction_mode : int
        0: every node linearised at the current state (frozen); 1: along the shifted plan (LTV).
    prediction_model : int
        0: SDC model; 1: the ``"full"`` neural network; 2: SDC plus a ``"residual"`` network.
    attitude_coupling : bool
        Couple position and attitude through the Jacobian of ``R(Theta) v``.
    model_drag : bool
        The SDC prediction model includes quadratic drag.
    disturbance_gain : float
        Gain of the input-equivalent disturbance estimate, per sample (0 turns it off).
    qp_max_iter : int
        OSQP iteration limit per sample.
    """

    sample_period: float
    horizon_steps: int
    lookahead: float
    prediction_mode: int
    prediction_model: int
    attitude_coupling: bool
    model_drag: bool
    disturbance_gain: float
    qp_max_iter: int


@dataclass(frozen=True)
class Weights:
    """Weights of the MPC cost, per second of the prediction grid.

    Attributes
    ----------
    altitude : float
        On the altitude error, per m^2 s.
    speed, sideslip, heave : float
        On the body-frame velocity errors (x, y, z), per (m/s)^2 s.
    attitude : float
        On the roll and pitch errors, per rad^2 s.
    heading : float
        On the heading error, per rad^2 s.
    rate : float
        On the body-rate errors, per (rad/s)^2 s.
    input : float
        On the inputs normalised by their range, per s.
    avoid_slack : float
        L1 (exact) penalty per metre of keep-out violation.
    """

    altitude: float
    speed: float
    sideslip: float
    heave: float
    attitude: float
    heading: float
    rate: float
    input: float
    avoid_slack: float


@dataclass(frozen=True)
class Limits:
    """The flight envelope (the protections) and the guidance's climb angle.

    The protections hold on the airspeed from the wind the controller is given, whatever
    ``speed_mode``; they come before the keep-out constraints, which come before the mission
    (:mod:`fmu_src.mpc.protection`).

    Attributes
    ----------
    speed_min, speed_max : float
        Minimum and maximum airspeed, m/s. ``speed_min`` keeps the stall margin (see
        ``stall_margin``).
    bank_max, pitch_max : float
        Largest |roll| and |pitch|, rad.
    climb_angle_max : float
        Largest flight-path angle of the altitude reference, rad.
    stall_speed : float
        Stall speed of the airframe in level flight (1 g), m/s: a declared property, since the
        plant has no aerodynamic stall model.
    stall_margin : float
        Factor by which ``speed_min`` must exceed the stall speed at the bank limit (a level
        turn at ``bank_max`` stalls at ``stall_speed / sqrt(cos bank_max)``).
    vs_climb_max, vs_descent_max : float
        Largest climb and descent rate, m/s (both positive; vertical speed over ground,
        ``-v_n_z`` and ``v_n_z``).
    """

    speed_min: float
    speed_max: float
    bank_max: float
    pitch_max: float
    climb_angle_max: float
    stall_speed: float
    stall_margin: float
    vs_climb_max: float
    vs_descent_max: float

    @property
    def speed_floor(self) -> float:
        """The least ``speed_min`` allowed, :func:`min_airspeed_floor` of these limits, m/s."""
        return min_airspeed_floor(self.stall_speed, self.stall_margin, self.bank_max)


def min_airspeed_floor(stall_speed: float, stall_margin: float, bank_max: float) -> float:
    """The least minimum airspeed that keeps the stall margin at the bank limit, m/s.

    A level coordinated turn at bank ``phi`` has the load factor ``1 / cos(phi)``, so it stalls
    at ``stall_speed / sqrt(cos(phi))``; the minimum airspeed must be ``stall_margin`` times that
    at ``phi = bank_max``, since the protections allow both at once.

    Parameters
    ----------
    stall_speed : float
        Stall speed in level flight (1 g), m/s.
    stall_margin : float
        Factor >= 1.
    bank_max : float
        Bank limit, rad, below pi/2.
    """
    return stall_margin * stall_speed / math.sqrt(math.cos(bank_max))


@dataclass(frozen=True)
class AvoidanceSettings:
    """The keep-out constraints from the obstacle slots.

    Attributes
    ----------
    enabled : bool
        Use the obstacle slots (False: fly the mission only).
    safety_distance : float
        Horizontal separation to keep from every obstacle surface or aircraft, m: the radius of
        the keep-out cylinder beyond the object's radius (:mod:`fmu_src.mpc.avoidance`).
    safety_height : float
        Vertical separation to keep from an aircraft, intruder or sphere obstacle, m: the
        half-height of its keep-out cylinder beyond the object's radius.
    safety_margin : float
        Extra buffer on the keep-out constraints, which hold at the nodes only, m; added to
        both the horizontal and the vertical clearance.
    right_of_way_band : float
        Near-symmetric encounters (lateral offset below this fraction of the keep-out radius)
        are resolved by passing right of the obstacle.
    """

    enabled: bool
    safety_distance: float
    safety_height: float
    safety_margin: float
    right_of_way_band: float

    @property
    def clearance(self) -> float:
        """Keep-out radius added to an obstacle's radius, m."""
        return self.safety_distance + self.safety_margin

    @property
    def clearance_vertical(self) -> float:
        """Keep-out half-height added to a sphere obstacle's or aircraft's radius, m."""
        return self.safety_height + self.safety_margin


@dataclass(frozen=True)
class Mission:
    """The waypoints and how they are flown.

    Attributes
    ----------
    waypoints_ned : tuple of (float, float, float)
        Waypoints, NED, m (altitude = -z); at most :data:`MAX_WAYPOINTS`.
    fly_over : tuple of bool
        One per waypoint: flown over (True) or by with turn anticipation (False, the default);
        see :mod:`fmu_src.mpc.guidance`. Empty means all are flown by.
    speed_cmd : float
        Commanded speed, m/s: airspeed (``speed_mode`` 0) or ground speed (1).
    speed_mode : int
        0: the command is airspeed, from the wind the controller is given; 1: ground speed
        (the body-x velocity over ground; the wind is then only used in the drag).
    acceptance_radius : float
        Horizontal arrival radius, m.
    los_distance : float
        Line-of-sight look-ahead distance, m.
    """

    waypoints_ned: tuple[tuple[float, float, float], ...]
    speed_cmd: float
    speed_mode: int
    acceptance_radius: float
    los_distance: float
    fly_over: tuple[bool, ...] = ()

    def __post_init__(self) -> None:
        if self.fly_over and len(self.fly_over) != len(self.waypoints_ned):
            raise ConfigError(
                f"Mission.fly_over has {len(self.fly_over)} flags for {len(self.waypoints_ned)} waypoints: "
                "give one per waypoint, or none (all flown by)"
            )

    def fly_over_flags(self) -> tuple[bool, ...]:
        """One flag per waypoint (all False, fly-by, where :attr:`fly_over` is empty)."""
        return self.fly_over or (False,) * len(self.waypoints_ned)

    def waypoint_array(self) -> np.ndarray:
        """The waypoints as an array, shape (n_wp, 3), NED, m."""
        return np.array(self.waypoints_ned, float).reshape(-1, 3)


@dataclass(frozen=True)
class DaaSettings:
    """Remain well clear: the resolution layer above the MPC (:mod:`fmu_src.mpc.daa`).

    Attributes
    ----------
    enabled : bool
        Resolve conflicts with moving traffic before the keep-out is needed (False: the keep-out
        alone, collision avoidance).
    dmod, hmd : float
        The well-clear volume's horizontal distance threshold and horizontal miss distance, m.
    tau_mod : float
        Its modified tau threshold, s.
    z_thr : float
        Its vertical threshold, m.
    look_ahead : float
        Horizon of the conflict test and the bands, s.
    """

    enabled: bool = True
    dmod: float = 1219.2
    hmd: float = 1219.2
    tau_mod: float = 35.0
    z_thr: float = 137.16
    look_ahead: float = 90.0


@dataclass(frozen=True)
class ControllerConfig:
    """Everything :class:`fmu_src.mpc.controller.MpcController` is configured with.

    Attributes
    ----------
    airframe : plant.params.AirframeParams
        The aircraft the prediction model describes.
    mpc : MpcSettings
    weights : Weights
    limits : Limits
    avoidance : AvoidanceSettings
    mission : Mission
    daa : DaaSettings
    """

    airframe: AirframeParams
    mpc: MpcSettings
    weights: Weights
    limits: Limits
    avoidance: AvoidanceSettings
    mission: Mission
    daa: DaaSettings = DaaSettings()
