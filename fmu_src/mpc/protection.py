"""Flight-envelope protections: the envelope rows of the QP and the protection of the applied command.

The protections (:class:`fmu_src.mpc.settings.Limits`) are the airspeed band
``speed_min .. speed_max`` (airspeed from the wind the controller is given, whatever
``speed_mode``), the bank and pitch limits and the climb and descent rates. In what is flown
they come first, the keep-out constraints second and the mission third. They hold in two layers:

1. **The plan** (:func:`envelope_bounds`). Every node of the QP carries soft bounds on the
   body-x airspeed, the bank, the pitch and the vertical speed (the down position's mean rate
   over the step into the node), each :data:`PLAN_MARGIN` inside its limit, each with a slack of
   its own (:data:`SLACK_WEIGHT` per :data:`SLACK_UNIT`, the exact penalty of the keep-out slack
   per metre). They shape the avoidance manoeuvre, but they are not what holds the limits:
   OSQP's tolerances are relative to the largest numbers of the problem (positions of
   kilometres), so a solution may leave them by a degree or more with a zero slack; and an
   exact penalty far above the keep-out's was measured to slow OSQP without changing the
   flight (see :data:`SLACK_WEIGHT`). Where the aircraft is far outside a bound (more than
   :data:`RECOVER_BAND` beyond its limit), the bound starts from the aircraft and closes in
   (:func:`recovery_funnel`), so that OSQP is not asked for a violation it can only meet with
   large slacks.
2. **The command** (:class:`EnvelopeProtection`). Before a command is applied, it is checked
   against the plant's own equations of motion over the next sample, and the one input that
   drives each protected quantity is limited so that the quantity stays within its limit:
   the roll moment for the bank and the pitching moment for the pitch (second order: the
   attitude must be able to stop before the limit with a fraction :data:`BRAKING_FRACTION` of
   the moment authority), the normal force for the vertical speed and the thrust for the
   airspeed (first order: the quantity must be within its limit at the end of the sample,
   which is what the plan's own rows ask of every node; a slower approach than the plan's, a
   0.5 s time constant, was tried and cut avoidance manoeuvres the plan had sized: in the glitch
   fuzz a vertical avoidance lost 41 m of separation, 123 m against 164 m). Away from the
   limits nothing is changed. This layer is
   what gives the envelope priority over the keep-out: a command that avoids by leaving the
   envelope is cut back to the envelope.

The command layer cannot create authority the airframe does not have, and each quantity is
held through its own input only: an airspeed that falls with the thrust at its limit, a vertical
speed the normal force cannot stop at a large angle of attack (which the normal-force plant
allows), or an attitude already beyond its limit (a measurement glitch believed, an upset) is
driven back at full authority, not held.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fmu_src.mpc.settings import Limits
from plant.dynamics import drag_force_b, rotation_nb
from plant.params import AirframeParams
from plant.state import EUL, I_PHI, I_THETA, I_U, I_ZD, RATE, VEL

#: The softened components of the QP, in order: the state each bounds and whether it is the
#: state's mean rate over a step (the vertical speed from the down position).
SOFT_INDEX = (I_U, I_PHI, I_THETA, I_ZD)
SOFT_RATE = (False, False, False, True)
#: One slack unit of each component: m/s, rad, rad, m/s.
SLACK_UNIT = np.array([1.0, 0.05, 0.05, 1.0])
#: ``(quadratic, linear)`` penalty per slack unit and node: the linear (exact) part equals the
#: keep-out slack's default per metre. Measured with 1e5: the same flights (the crossing at a
#: 1219.2 m safety distance banks 44.90 deg either way, held by the command layer), but starting
#: outside the bounds (103 or 47 m/s) OSQP reached its iteration cap more often and 7 samples fell
#: back to the shifted plan or the recovery law, against none with 1e3.
SLACK_WEIGHT = (1e4, 1e3)
#: How far inside each limit the plan's bounds lie (airspeed m/s, bank rad, pitch rad, vertical
#: speed m/s): the command layer is then rarely needed in normal flight.
PLAN_MARGIN = np.array([1.0, math.radians(1.0), math.radians(1.0), 0.5])
#: Fraction of the roll and pitch moment authority the attitude protection counts on to stop
#: the attitude before its limit.
BRAKING_FRACTION = 0.5
#: Margins of the command layer inside the limits (bank and pitch rad, vertical speed and
#: airspeed m/s), for what the one-sample forecast does not see (the plant's sub-steps).
COMMAND_MARGIN = {"bank": math.radians(0.1), "pitch": math.radians(0.1), "vs": 0.05, "airspeed": 0.1}
#: How far beyond its limit a protection still brings its quantity back (bank and pitch rad,
#: vertical speed and airspeed m/s): a small overshoot (the forecast's error, a gust) is undone,
#: a quantity further out is left to the plan and the recovery law (see
#: :meth:`EnvelopeProtection.command`).
RECOVER_BAND = {"bank": math.radians(5.0), "pitch": math.radians(5.0), "vs": 2.0, "airspeed": 5.0}
#: Below this |cos(phi)| the pitching moment is no pitch control: the pitch is not protected there.
MIN_PITCH_AUTHORITY = 0.2
#: How far beyond its plan bound the measured quantity must be before the bound follows it (the
#: recovery funnel of :func:`recovery_funnel`), in :data:`SOFT_INDEX` order (airspeed m/s, bank
#: rad, pitch rad, vertical speed m/s): :data:`RECOVER_BAND` beyond the limit, so that within the
#: band, where the command layer brings the quantity back, the plan's bounds never move.
FUNNEL_BAND = np.array(
    [RECOVER_BAND["airspeed"], RECOVER_BAND["bank"], RECOVER_BAND["pitch"], RECOVER_BAND["vs"]]
) + PLAN_MARGIN
#: Rates at which the funnel's bounds close in on the plan bounds, in :data:`SOFT_INDEX` order
#: (airspeed m/s^2, bank rad/s, pitch rad/s, vertical speed m/s^2): about a quarter of the
#: airframe's thrust authority (3.9 m/s^2) and slow attitude and climb changes, which any
#: aircraft that is outside its envelope can follow.
FUNNEL_RATE = np.array([1.0, 0.2, 0.1, 1.0])


def envelope_bounds(limits: Limits, n: int, wind_b_x: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Soft bounds of the envelope rows at the QP's nodes, each :data:`PLAN_MARGIN` inside its limit.

    Parameters
    ----------
    limits : Limits
    n : int
        Number of nodes ``N``.
    wind_b_x : numpy.ndarray, shape (N,), or None
        Body-x component of the wind the controller is given, at the nodes' attitudes, m/s; None
        is calm air.

    Returns
    -------
    lo, hi : numpy.ndarray, shape (N, 4)
        Bounds on ``[v_b_x (m/s), phi (rad), theta (rad), v_n_z (m/s)]`` (:data:`SOFT_INDEX`): the
        body-x ground speed is the body-x airspeed plus ``wind_b_x``, so that it bounds the
        airspeed; the vertical speed is the down position's mean rate over the step into the node.
    """
    m = PLAN_MARGIN
    lo = np.tile(
        [limits.speed_min + m[0], -limits.bank_max + m[1], -limits.pitch_max + m[2], -limits.vs_climb_max + m[3]],
        (n, 1),
    )
    hi = np.tile(
        [limits.speed_max - m[0], limits.bank_max - m[1], limits.pitch_max - m[2], limits.vs_descent_max - m[3]],
        (n, 1),
    )
    if wind_b_x is not None:
        lo[:, 0] += wind_b_x
        hi[:, 0] += wind_b_x
    return lo, hi


def envelope_quantities(x: np.ndarray, v_n: np.ndarray) -> np.ndarray:
    """The quantities of the envelope rows measured now, in :data:`SOFT_INDEX` order, shape (4,).

    ``[v_b_x (m/s), phi (rad), theta (rad), v_n_z (m/s)]`` from the state ``x`` (12,) and its NED
    velocity ``v_n`` (3,), m/s.
    """
    return np.array([x[I_U], x[I_PHI], x[I_THETA], v_n[2]], float)


def recovery_funnel(lo: np.ndarray, hi: np.ndarray, y0: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The envelope rows' bounds widened to a funnel from the measured quantities back to the bounds.

    When the aircraft is far outside a bound (an upset, a believed glitch that made it manoeuvre,
    a phantom obstacle it escaped), the plan cannot meet that bound at the first nodes, and the
    slacks of a large violation made OSQP run into its iteration cap for seconds (measured: 8 to
    13 samples after a 1 s burst, with the vertical speed or the airspeed 4 to 35 units outside),
    with the aircraft already flying back. So a quantity more than :data:`FUNNEL_BAND` beyond its
    bound gets a bound that starts ``FUNNEL_BAND`` inside the measured value and closes in at
    :data:`FUNNEL_RATE` until it meets the plan bound: ``lo_j' = min(lo_j, y0 + band + rate tau_j)``
    and ``hi_j' = max(hi_j, y0 - band - rate tau_j)``. Within the band nothing changes (the bound
    is then never above ``y0 + band``), and the funnel is continuous in ``y0``.

    Parameters
    ----------
    lo, hi : numpy.ndarray, shape (N, 4)
        The plan bounds (:func:`envelope_bounds`).
    y0 : numpy.ndarray, shape (4,)
        The measured quantities (:func:`envelope_quantities`).
    tau : numpy.ndarray, shape (N,)
        Times of the nodes 1..N, s.

    Returns
    -------
    lo, hi : numpy.ndarray, shape (N, 4)
    """
    ramp = FUNNEL_RATE[None, :] * tau[:, None]
    return np.minimum(lo, (y0 + FUNNEL_BAND)[None, :] + ramp), np.maximum(hi, (y0 - FUNNEL_BAND)[None, :] - ramp)


def _second_order_bound(y: float, y_dot: float, limit: float, braking: float, Ts: float) -> float:
    """Largest acceleration of ``y`` over the next ``Ts`` after which ``y`` can still stop at ``limit``.

    With the acceleration held over the sample, ``y_1 = y + Ts (y_dot + w) / 2`` and
    ``w = y_dot_1``; the condition is ``y_1 + max(w, 0)^2 / (2 braking) <= limit``, increasing in
    ``w``, whose largest solution is taken.

    Parameters
    ----------
    y, y_dot : float
        The quantity and its rate now.
    limit : float
        Upper limit of ``y``.
    braking : float
        Deceleration counted on after the sample, > 0.
    Ts : float
        Sample period, s.

    Returns
    -------
    float
        The largest allowed ``y_ddot`` over the sample.
    """
    c0 = limit - y - 0.5 * Ts * y_dot
    if c0 >= 0.0:
        w_max = braking * (-0.5 * Ts + math.sqrt(0.25 * Ts * Ts + 2.0 * c0 / braking))
    else:
        w_max = 2.0 * c0 / Ts
    return (w_max - y_dot) / Ts


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` of two 3-vectors (``numpy.cross`` costs several times more on 3-vectors)."""
    a0, a1, a2 = (float(v) for v in a)
    b0, b1, b2 = (float(v) for v in b)
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _first_order_bound(y: float, limit: float, Ts: float, hold_limit: float) -> float:
    """Largest rate of ``y`` over the next ``Ts`` after which ``y`` is at most ``limit``.

    ``inf`` (no bound) when ``y`` is beyond ``hold_limit`` already: see :meth:`EnvelopeProtection.command`.
    """
    if y > hold_limit:
        return math.inf
    return (limit - y) / Ts


def _stoppable(y: float, y_dot: float, limit: float, full_braking: float) -> bool:
    """``y`` can still stop at or before ``limit`` with the full deceleration ``full_braking`` (> 0)."""
    return y + max(y_dot, 0.0) ** 2 / (2.0 * full_braking) <= limit


@dataclass(frozen=True)
class ProtectionResult:
    """A protected command.

    Attributes
    ----------
    u : numpy.ndarray, shape (6,)
        The command, N and N m, within the airframe limits.
    active : tuple of str
        The protections that changed it (``"airspeed"``, ``"vs"``, ``"bank"``, ``"pitch"``).
    """

    u: np.ndarray
    active: tuple[str, ...]


class EnvelopeProtection:
    """The command layer of the protections (see the module's description).

    Parameters
    ----------
    airframe : plant.params.AirframeParams
        The equations of motion the forecast uses (the plant's, :mod:`plant.dynamics`).
    limits : Limits
    Ts : float
        Sample period, s.
    """

    def __init__(self, airframe: AirframeParams, limits: Limits, Ts: float) -> None:
        self.airframe, self.limits, self.Ts = airframe, limits, Ts
        p = airframe
        self._J = np.array([p.J_xx, p.J_yy, p.J_zz])
        self._full_brake = np.array([p.M_x_max / p.J_xx, p.M_y_max / p.J_yy])
        self._brake = BRAKING_FRACTION * self._full_brake
        self._u_min, self._u_max = p.u_min, p.u_max  # (6,): the airframe makes them anew per call

    def command(self, x: np.ndarray, u: np.ndarray, wind_n: np.ndarray | None, d_hat: np.ndarray) -> ProtectionResult:
        """The command ``u`` limited so that the protected quantities stay within their limits.

        A protection holds a limit it is inside of, or just beyond: one side of a channel acts
        only while the measured quantity is within :data:`RECOVER_BAND` of that limit (for the
        bank and pitch: can still stop there at full authority). Further out, which in normal
        flight the protection does not let happen, what brings the aircraft back is the plan and
        the recovery law, not a full-authority command from one sample's measurement: a believed
        measurement glitch (a roll of pi, a roll rate of 10 rad/s) would otherwise turn into a
        real upset (measured in the glitch fuzz: airspeeds down to 37 m/s and 127 m of altitude
        lost in 150 bursts, against 73 m/s and 39 m without the protection).

        Parameters
        ----------
        x : numpy.ndarray, shape (12,)
            The measured state (trusted).
        u : numpy.ndarray, shape (6,)
            The command to apply, N and N m.
        wind_n : numpy.ndarray, shape (3,), or None
            The wind the controller is given, NED, m/s.
        d_hat : numpy.ndarray, shape (6,)
            The estimated input-equivalent disturbance, N and N m (added to the forecast's forces).

        Returns
        -------
        ProtectionResult
        """
        out = np.clip(np.asarray(u, float), self._u_min, self._u_max)
        active: list[str] = []
        phi_dot, theta_dot, phi_ddot, theta_ddot = self._attitude(x, out, d_hat, active)
        # The forces act over the sample at the attitude it turns through: take the rotation at
        # the middle of the sample (measured: the attitude at its start misses the vertical speed
        # by 0.05 m/s in a roll held at the bank limit).
        euler = np.asarray(x[EUL], float).copy()
        dt2 = 0.5 * self.Ts
        euler[0] += dt2 * phi_dot + 0.5 * dt2 * dt2 * phi_ddot
        euler[1] += dt2 * theta_dot + 0.5 * dt2 * dt2 * theta_ddot
        self._forces(x, euler, out, wind_n, d_hat, active)
        return ProtectionResult(out, tuple(dict.fromkeys(active)))

    def _attitude(
        self, x: np.ndarray, out: np.ndarray, d_hat: np.ndarray, active: list[str]
    ) -> tuple[float, float, float, float]:
        """Bank and pitch by the roll and pitching moments (``out[3]``, ``out[4]``, edited in place).

        The Euler accelerations are exact for the Euler form of the equations of motion
        (:func:`plant.dynamics.f`): ``W omega_b' + W' omega_b``. Returns the Euler rates and the
        Euler accelerations of the protected command, ``(phi', theta', phi'', theta'')``, rad/s and
        rad/s^2.
        """
        lim, Ts = self.limits, self.Ts
        phi, theta = float(x[EUL][0]), float(x[EUL][1])
        omega = np.asarray(x[RATE], float)
        pr, qr, rr = (float(w) for w in omega)
        sf, cf = math.sin(phi), math.cos(phi)
        tt, ct = math.tan(theta), math.cos(theta)
        J = self._J
        om_dot = (out[3:6] + d_hat[3:6] - _cross(omega, J * omega)) / J
        phi_dot = pr + (qr * sf + rr * cf) * tt
        theta_dot = qr * cf - rr * sf
        phi_ddot = (
            om_dot[0]
            + (om_dot[1] * sf + om_dot[2] * cf) * tt
            + (qr * cf - rr * sf) * phi_dot * tt
            + (qr * sf + rr * cf) * theta_dot / (ct * ct)
        )
        theta_ddot = om_dot[1] * cf - om_dot[2] * sf - (qr * sf + rr * cf) * phi_dot
        lim_b = lim.bank_max - COMMAND_MARGIN["bank"]
        hi = lo = math.inf
        band = lim.bank_max + RECOVER_BAND["bank"]
        if _stoppable(phi, phi_dot, band, self._full_brake[0]):
            hi = _second_order_bound(phi, phi_dot, lim_b, self._brake[0], Ts)
        if _stoppable(-phi, -phi_dot, band, self._full_brake[0]):
            lo = _second_order_bound(-phi, -phi_dot, lim_b, self._brake[0], Ts)
        phi_ddot += self._limit(out, 3, phi_ddot, 1.0 / J[0], -lo, hi, "bank", active) / J[0]
        if abs(cf) >= MIN_PITCH_AUTHORITY:
            lim_p = lim.pitch_max - COMMAND_MARGIN["pitch"]
            brake = self._full_brake[1] * abs(cf)
            hi = lo = math.inf
            band = lim.pitch_max + RECOVER_BAND["pitch"]
            if _stoppable(theta, theta_dot, band, brake):
                hi = _second_order_bound(theta, theta_dot, lim_p, self._brake[1], Ts)
            if _stoppable(-theta, -theta_dot, band, brake):
                lo = _second_order_bound(-theta, -theta_dot, lim_p, self._brake[1], Ts)
            theta_ddot += self._limit(out, 4, theta_ddot, cf / J[1], -lo, hi, "pitch", active) * cf / J[1]
        return phi_dot, theta_dot, phi_ddot, theta_ddot

    def _forces(
        self,
        x: np.ndarray,
        euler: np.ndarray,
        out: np.ndarray,
        wind_n: np.ndarray | None,
        d_hat: np.ndarray,
        active: list[str],
    ) -> None:
        """Airspeed by the thrust (``out[0]``) and vertical speed by the normal force (``out[2]``), in place.

        ``euler`` (3,) is the attitude the forces are turned with over the sample, rad. Two passes:
        the second takes the drag at the body velocity of the middle of the sample that the first
        pass's forces give (the drag follows the velocity the command changes; measured: without
        it, a roll held at the bank limit descends 0.03 m/s faster than the forecast).
        """
        p, lim, Ts = self.airframe, self.limits, self.Ts
        v_b = np.asarray(x[VEL], float)
        R = rotation_nb(*(float(a) for a in euler))
        R_now = rotation_nb(*(float(a) for a in x[EUL]))
        g_b = p.g * R[2]  # gravity in body axes over the sample, m/s^2
        # The measured airspeed (against the wind given) and vertical speed over ground.
        v_a = v_b if wind_n is None else v_b - R_now.T @ np.asarray(wind_n, float)
        V = math.sqrt(float(v_a @ v_a))
        vz = float(R_now[2] @ v_b)
        guard_v = V > 1.0 and v_a[0] > 0.0
        guard_z = R[2, 2] > 1e-3
        m_v, m_z = COMMAND_MARGIN["airspeed"], COMMAND_MARGIN["vs"]
        hi_v = _first_order_bound(V, lim.speed_max - m_v, Ts, lim.speed_max + RECOVER_BAND["airspeed"])
        lo_v = -_first_order_bound(-V, -(lim.speed_min + m_v), Ts, -lim.speed_min + RECOVER_BAND["airspeed"])
        hi_z = _first_order_bound(vz, lim.vs_descent_max - m_z, Ts, lim.vs_descent_max + RECOVER_BAND["vs"])
        lo_z = -_first_order_bound(-vz, lim.vs_climb_max - m_z, Ts, lim.vs_climb_max + RECOVER_BAND["vs"])
        cross_wv = _cross(np.asarray(x[RATE], float), v_b)
        v_mid = v_b
        for _ in range(2):
            drag = drag_force_b(v_mid, R, p, wind_n)
            if guard_v:  # d|v_a|/dt = v_a . ((F + D) / m + R^T g) / |v_a|
                V_dot = float(v_a @ ((out[:3] + d_hat[:3] + drag) / p.mass + g_b)) / V
                gain = float(v_a[0]) / (p.mass * V)  # per N of F_x
                self._limit(out, 0, V_dot, gain, lo_v, hi_v, "airspeed", active)
            if guard_z:  # dv_n_z/dt = g + (R (F + D))_z / m
                vz_dot = p.g + float(R[2] @ (out[:3] + d_hat[:3] + drag)) / p.mass
                gain_z = R[2, 2] / p.mass
                self._limit(out, 2, vz_dot, gain_z, lo_z, hi_z, "vs", active)
            v_dot = (out[:3] + d_hat[:3] + drag) / p.mass + g_b - cross_wv
            v_mid = v_b + 0.5 * Ts * v_dot

    def _limit(
        self, out: np.ndarray, i: int, rate: float, gain: float, lo: float, hi: float, name: str, active: list[str]
    ) -> float:
        """Limit the input ``out[i]`` (in place) so that the rate it drives lies in ``[lo, hi]``; the change.

        ``rate`` is the rate now and ``gain > 0`` its change per unit input. When both bounds cannot
        hold (a quantity beyond both of its limits cannot be), the upper one wins. The input stays
        within the airframe's limits; a change adds ``name`` to ``active``.
        """
        u_i = float(out[i])
        new = u_i
        if rate > hi:
            new = u_i + (hi - rate) / gain
        elif rate < lo:
            new = u_i + (lo - rate) / gain
        new = min(max(new, float(self._u_min[i])), float(self._u_max[i]))
        if new != u_i:
            active.append(name)
            out[i] = new
        return new - u_i
