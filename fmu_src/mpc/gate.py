"""Measurement checks of the controller: the envelope of a usable state and the innovation gate.

A measured state is unusable when it is non-finite, outside the declared range of its
variable (:mod:`plant.state`), or so close to theta = +-pi/2 that the Euler kinematics are
singular. A usable one may still be a glitch: the innovation gate asks whether the airframe
could physically have got there from the last trusted measurement, with more than twice its
whole control authority (plus gravity) acting over the elapsed time. That bound holds for
any real flight, whatever the controller commanded and however well its model predicted,
so the gate never rejects a true measurement of the plant; it rejects jumps of position,
velocity, attitude or rates that no aircraft can make, and holds them for at most
:data:`GATE_HOLD_TIME` before it believes them (a re-initialised plant is a real jump).

A measurement is *trusted* (a reference the gate may reject against) only once the
measurement after it was consistent with it, so that a glitch on the very first sample, or
right after a jump was believed, can never lock out the true state.

The bounds grow with the elapsed time, so a glitch that stays stuck at a value the airframe
could reach would in the end be believed. The attitude bound therefore comes from the body
rates: the rotation angle is at most the integral of the angular speed, bounded interval by
interval from the rates of the held measurements (where those rates are themselves
plausible). In normal flight a pitch stuck 1 rad off stays rejected for the whole second of
the hold; only when the aircraft really spins near its full authority can a 1 rad error be
reached within a hold.

A stuck glitch can still be believed: its own body rates, or the time its hold took, can make it
reachable before the hold is over (a bank 1.5 rad off with a pitch rate of -4 rad/s, in level
flight, is believed after 0.6 s). The true state that follows is then unreachable from the glitch
and would be held for the whole second. So when a measurement is accepted after a hold only thanks
to the bounds' growth over it (it is outside the bounds of one sample interval, the elapsed time
over the held samples and itself), the reference it replaced is kept as the *previous* one, for up
to :data:`PREVIOUS_TIME` after its own time. A measurement that the current reference rejects but
the previous one reaches is believed at once, as a jump (the controller starts afresh), and the
two references swap: the gate cannot tell which of the two is the truth, so it keeps both
hypotheses, and whichever the measurements continue wins. When the measurement after a hold is
within one interval's bounds (the truth back after a short glitch), no previous reference is kept:
measured in the glitch fuzz, an older reference kept then let a glitch stuck soon after (phi = pi,
a pitch rate of -10 rad/s) be believed at its first sample as a jump, against bounds 1.1 s wide.

Checking held measurements against the QP's plan flown open loop was
measured and rejected: when that plan diverges from the aircraft (after a failed solve), it
locks the true state out and the aircraft departs.
"""

from __future__ import annotations

import math

import numpy as np

from plant.dynamics import rotation_nb
from plant.params import AirframeParams
from plant.state import EUL, I_PHI, I_PSI, I_THETA, N_X, POS, RATE, STATE_NAMES, STATES, VEL

#: Smallest |cos(theta)| of a usable measurement: the Z-Y-X Euler rates (tan and 1/cos of the
#: pitch) are singular at theta = +-pi/2, so within 1.1 degrees of it the model is meaningless.
COS_THETA_MIN = 0.02
#: Longest run of measurements the innovation gate rejects in a row, s (then it believes them).
GATE_HOLD_TIME = 1.0
#: How long after its time the reference before an accepted-after-a-hold measurement is kept, s: the
#: truth comes back at most a burst of GATE_HOLD_TIME (and one sample) after it; within this the
#: bounds from it are those a hold uses anyway, a quarter longer.
PREVIOUS_TIME = 1.25 * GATE_HOLD_TIME
#: Floors of the gate, for noise: position m, NED velocity m/s, attitude rad, body rates rad/s.
FLOOR_POSITION, FLOOR_VELOCITY, FLOOR_ATTITUDE, FLOOR_RATE = 20.0, 5.0, 0.3, 1.0
_STATE_MIN = np.array([s.min for s in STATES])
_STATE_MAX = np.array([s.max for s in STATES])


def _norm3(v: np.ndarray) -> float:
    """Euclidean norm of a 3-vector, as a float."""
    a, b, c = v.tolist()
    return math.sqrt(a * a + b * b + c * c)


def measurement_problem(x: np.ndarray) -> str | None:
    """Why a measured state cannot be used (names the variable, value and what is allowed), or None.

    Parameters
    ----------
    x : numpy.ndarray, shape (12,)
        Measured state in the layout of :mod:`plant.state`.
    """
    if x.shape != (N_X,):
        return f"measured state has shape {x.shape}, expected ({N_X},)"
    bad = ~np.isfinite(x)
    if bad.any():
        return f"non-finite input(s) {[STATE_NAMES[i] for i in np.flatnonzero(bad)]}"
    out = (x < _STATE_MIN) | (x > _STATE_MAX)
    if out.any():
        i = int(np.flatnonzero(out)[0])
        return (
            f"out-of-envelope input {STATE_NAMES[i]} = {float(x[i])!r} {STATES[i].unit} "
            f"(allowed [{STATES[i].min:g}, {STATES[i].max:g}])"
        )
    if abs(math.cos(x[I_THETA])) < COS_THETA_MIN:
        return (
            f"out-of-envelope input theta = {float(x[I_THETA])!r} rad: the Euler kinematics are singular "
            f"there (|cos(theta)| must be at least {COS_THETA_MIN})"
        )
    return None


class MeasurementGate:
    """Innovation gate against the last trusted measurement (see the module docstring).

    Bounds after ``t`` s, per component, all from the airframe: twice its control authority, plus
    gravity, drag and the gyroscopic coupling.

    * NED velocity, m/s: ``5 + a_max t`` with ``a_max = 2 max|F| / m + g + D / m`` and
      ``D = rho s^2 max(CdA) / 2`` the largest drag at the speeds reachable, ``s = |v_ref| + 5 +
      (2 max|F| / m + g) t`` (drag only slows the aircraft); compared in the world frame, so that
      a rotation of the body axes is not mistaken for an acceleration;
    * position, m: ``20 + 5 t + a_max t^2 / 2`` (the integral) from the reference moved on at its
      velocity;
    * body rates, rad/s, per axis: ``1 + (2 M_i t + g_i E) / J_i`` from Euler's equations, with
      ``g_i = |J_j - J_k| / sqrt(J_j J_k)`` (so that ``|J_j - J_k| |omega_j omega_k| <= g_i T`` for
      the rotational energy ``T``) and ``E = T0 t + sqrt(T0) c t^2 + c^2 t^3 / 3`` the bound of the
      integral of ``T``: only the moments change it, so ``sqrt(T)`` grows at most at
      ``c = 2 |M_max| / sqrt(2 min J)`` from the reference's ``T0``;
    * attitude, as the one angle of the rotation between the two attitudes (frame-free, no
      Euler singularity), rad: ``0.3`` plus, summed over the intervals between the reference,
      the held measurements with plausible rates and now, ``max(|omega_0|, |omega_1|) dt +
      alpha dt^2 / 4``: a bound of the integral of the angular speed when both ends' rates are
      measured and the angular acceleration is at most ``alpha`` (twice the authority, in norm).

    Parameters
    ----------
    airframe : AirframeParams
    max_hold : int
        Longest run of rejected samples.
    """

    def __init__(self, airframe: AirframeParams, max_hold: int) -> None:
        a = airframe
        self.mass = a.mass
        self.f_max = float(np.max(np.abs(np.concatenate([a.u_min[:3], a.u_max[:3]]))))
        self.g = a.g
        self.half_rho_cda = 0.5 * a.rho * max(a.CdA_x, a.CdA_y, a.CdA_z)
        J = np.array([a.J_xx, a.J_yy, a.J_zz])
        m_max = np.maximum(np.abs(a.u_min[3:]), np.abs(a.u_max[3:]))
        j_cross = np.abs(J[[1, 2, 0]] - J[[2, 0, 1]])  # |J_yy - J_zz|, |J_zz - J_xx|, |J_xx - J_yy|
        # As plain floats for the per-sample check.
        self._alpha0 = float(np.max(m_max / J))  # rad/s^2, without gyroscopic coupling
        self._axes = tuple(zip(m_max.tolist(), j_cross.tolist(), J.tolist()))  # (M_max, |dJ|, J) per axis
        # The rate bound (see _inconsistency): |J_j - J_k| / (J_i sqrt(J_j J_k)) per axis, 1/(kg m^2), and
        # how fast sqrt(T) of the rotational energy T can grow at twice the moment authority,
        # 2 |M_max| / sqrt(2 min J), sqrt(J)/s.
        J_other = np.sqrt(J[[1, 2, 0]] * J[[2, 0, 1]])
        self._gyro = (j_cross / (J * J_other)).tolist()
        mx, my, mz = m_max.tolist()
        self._spin = 2.0 * math.sqrt(mx * mx + my * my + mz * mz) / math.sqrt(2.0 * float(np.min(J)))
        self.max_hold = max(int(max_hold), 0)
        #: Floors of the twelve components (the bounds at t = 0).
        self.floor = np.empty(N_X)
        self.floor[POS], self.floor[VEL] = FLOOR_POSITION, FLOOR_VELOCITY
        self.floor[EUL], self.floor[RATE] = FLOOR_ATTITUDE, FLOOR_RATE
        self.reset()

    def reset(self) -> None:
        """Forget the reference (a fresh instance)."""
        self.ref_x: np.ndarray | None = None  # (12,) the last accepted measurement
        self.ref_R = np.eye(3)  # its attitude R_nb
        self.ref_v_n = np.zeros(3)  # its NED velocity, m/s
        self.ref_t = 0.0  # its time, s
        self.trusted = False  # the measurement after it agreed with it
        self.held = 0  # consecutive rejected measurements
        # The turn since the reference, bounded from the body rates of the held measurements whose
        # rates were plausible: up to the last of them (rad), its |omega| (rad/s) and its time (s).
        self.turn = 0.0
        self.last_w = 0.0
        self.last_t = 0.0
        # The reference before the last accepted-after-a-hold measurement, and its time, s (None: none).
        self.prev_x: np.ndarray | None = None
        self.prev_t = 0.0

    def check(self, t: float, x: np.ndarray) -> tuple[str, str]:
        """Judge a usable measurement ``x`` (12,) at time ``t`` s.

        Returns
        -------
        (verdict, why)
            ``"accept"`` (consistent with the reference); ``"reject"`` (unreachable from a
            trusted reference; hold); ``"jump"`` (unreachable, but believed: the reference is
            untrusted or the hold is over; the caller starts afresh). ``why`` names the first
            component beyond its bound, ``""`` when accepted.
        """
        R = rotation_nb(*x[EUL])
        v_n = R @ x[VEL]
        dt = t - self.ref_t
        why, rates_ok, turn = "", False, 0.0
        if self.ref_x is not None and dt > 0.0:
            why, rates_ok, turn = self._inconsistency(x, R, v_n, t)
        if self.ref_x is not None and dt > 0.0 and not why:
            held = self.held
            prev = (self.ref_x, self.ref_t)
            # Believed after a hold only thanks to the bounds' growth over it (not within those of one
            # sample interval): it may be a stuck glitch, and the reference it replaced the truth.
            needed = held > 0 and bool(self._inconsistency(x, R, v_n, t, self.ref_t + dt / (held + 1))[0])
            self._take(t, x, R, v_n, trusted=True)
            if needed:
                self.prev_x, self.prev_t = prev
            return "accept", ""
        if why and self.trusted and self._reaches_previous(t, x, R, v_n):
            prev = (self.ref_x, self.ref_t)
            self._take(t, x, R, v_n, trusted=True)
            self.prev_x, self.prev_t = prev
            return "jump", f"{why}; reachable from the reference before the last hold"
        if why and self.trusted and self.held < self.max_hold:
            self.held += 1
            if rates_ok:  # its rates bound the turn up to now: the next check starts from here
                self.turn, self.last_w, self.last_t = turn, _norm3(x[RATE]), float(t)
            return "reject", why
        self._take(t, x, R, v_n, trusted=False)
        return ("jump" if why else "accept"), why

    def _take(self, t: float, x: np.ndarray, R: np.ndarray, v_n: np.ndarray, trusted: bool) -> None:
        self.ref_x, self.ref_R, self.ref_v_n = x.copy(), R, v_n
        self.ref_t, self.trusted, self.held = float(t), trusted, 0
        self.turn, self.last_w, self.last_t = 0.0, _norm3(x[RATE]), float(t)
        if not trusted:  # a believed jump or a first measurement: no hypothesis before it
            self.prev_x = None

    def _reaches_previous(self, t: float, x: np.ndarray, R: np.ndarray, v_n: np.ndarray) -> bool:
        """Whether ``x`` at ``t`` s is reachable from the previous reference (while it is kept), as from
        a fresh reference: the bounds of :meth:`check`, no turn bound carried over. ``R`` and ``v_n``
        are those of ``x``."""
        ref, t_ref = self.prev_x, self.prev_t
        if ref is None or not (t_ref < t <= t_ref + PREVIOUS_TIME):
            return False
        now = (self.ref_x, self.ref_R, self.ref_v_n, self.ref_t, self.turn, self.last_w, self.last_t)
        self.ref_x, self.ref_R, self.ref_t = ref, rotation_nb(*ref[EUL]), t_ref
        self.ref_v_n = self.ref_R @ ref[VEL]
        self.turn, self.last_w, self.last_t = 0.0, _norm3(ref[RATE]), t_ref
        why, _, _ = self._inconsistency(x, R, v_n, t)
        self.ref_x, self.ref_R, self.ref_v_n, self.ref_t, self.turn, self.last_w, self.last_t = now
        return not why

    def _inconsistency(
        self, x: np.ndarray, R: np.ndarray, v_n: np.ndarray, t_now: float, t_bound: float | None = None
    ) -> tuple[str, bool, float]:
        """The first quantity beyond its bound at ``t_now`` s, or ``""``; whether the body rates
        were plausible; and the bound of the turn since the reference (rad).

        ``R`` (3, 3) is the attitude of ``x`` as ``R_nb`` and ``v_n`` (3,) its NED velocity. With
        ``t_bound`` (s) the bounds are those of that time (the turn from the reference's own rates),
        the prediction from the reference that of ``t_now``. Plain floats: this runs at every
        sample, on three-vectors.
        """
        t = t_now - self.ref_t
        tb = t if t_bound is None else t_bound - self.ref_t
        xs, ref = x.tolist(), self.ref_x.tolist()
        vn, vr = v_n.tolist(), self.ref_v_n.tolist()
        # Velocity: twice the largest force, gravity, and the largest drag at the speeds reachable
        # (drag only slows the aircraft, so force and gravity bound the speed); position: its integral.
        a_f = 2.0 * self.f_max / self.mass + self.g
        speed = math.sqrt(vr[0] ** 2 + vr[1] ** 2 + vr[2] ** 2) + FLOOR_VELOCITY + a_f * tb
        a_max = a_f + self.half_rho_cda * speed * speed / self.mass
        tol_v = FLOOR_VELOCITY + a_max * tb
        tol_p = FLOOR_POSITION + FLOOR_VELOCITY * tb + 0.5 * a_max * tb * tb
        # Body rates, per axis from Euler's equations: |d omega_i| <= (2 M_i + |J_j - J_k| |omega_j
        # omega_k|) / J_i dt, with |omega_j omega_k| <= T / sqrt(J_j J_k) for the rotational energy T.
        # The moments alone change T (dT/dt = omega . M), so sqrt(T) grows at most at
        # 2 |M_max| / sqrt(2 min J) (self._spin) and the time integral of T is at most
        # T0 t + sqrt(T0) c t^2 + c^2 t^3 / 3 from the reference's T0.
        jx, jy, jz = self._axes[0][2], self._axes[1][2], self._axes[2][2]
        e0 = 0.5 * (jx * ref[9] * ref[9] + jy * ref[10] * ref[10] + jz * ref[11] * ref[11])
        c = self._spin
        e_int = tb * (e0 + tb * (math.sqrt(e0) * c + c * c * tb / 3.0))
        # A held measurement advances the turn budget (see below) only when all of it is plausible
        # but its attitude: its rates then bound the turn up to it.
        why = ""
        for k in range(3):
            m, _, j = self._axes[k]
            err, tol_w = xs[9 + k] - ref[9 + k], FLOOR_RATE + (2.0 * m * tb / j + self._gyro[k] * e_int)
            if abs(err) > tol_w and not why:
                why = f"{STATE_NAMES[9 + k]} = {xs[9 + k]:.4g} rad/s, {err:+.4g} in {t:.3g} s (allowed +-{tol_w:.3g})"
        for k in range(3):
            err = vn[k] - vr[k]
            if abs(err) > tol_v:
                return (
                    f"NED velocity {'NED'[k]} changed by {err:.4g} m/s in {t:.3g} s (allowed +-{tol_v:.3g})",
                    False,
                    0.0,
                )
        for k in range(3):
            err = xs[k] - (ref[k] + vr[k] * t)
            if abs(err) > tol_p:
                return f"position {'NED'[k]} changed by {err:.4g} m in {t:.3g} s (allowed +-{tol_p:.3g})", False, 0.0
        if why:
            return why, False, 0.0
        # The attitude as one rotation angle (frame-free, no Euler singularity). It is at most the
        # integral of the angular speed. Over an interval whose ends' rates are measured, with
        # |d omega/dt| at most alpha, that integral is at most max(|w_0|, |w_1|) dt + alpha dt^2 / 4;
        # the intervals between held measurements with plausible rates add up (self.turn). So the
        # rates say how far the aircraft can have turned, and an attitude glitch that stays stuck
        # is not believed merely because time has passed. trace(R_ref' R) is the sum of the
        # elementwise product.
        if t_bound is None:
            dt, turn0, last_w = t_now - self.last_t, self.turn, self.last_w
        else:  # one interval from the reference
            dt, turn0, last_w = tb, 0.0, math.sqrt(ref[9] ** 2 + ref[10] ** 2 + ref[11] ** 2)
        w_ends = max(last_w, math.sqrt(xs[9] ** 2 + xs[10] ** 2 + xs[11] ** 2))
        w_mid = w_ends + 0.5 * self._alpha0 * dt  # the largest rate within the interval
        alpha_turn = 2.0 * math.sqrt(sum(((m + jc * w_mid * w_mid) / j) ** 2 for m, jc, j in self._axes))
        turn = turn0 + w_ends * dt + 0.25 * alpha_turn * dt * dt
        tol_r = FLOOR_ATTITUDE + turn
        angle = math.acos(min(1.0, max(-1.0, 0.5 * (float((self.ref_R * R).sum()) - 1.0))))
        if angle > tol_r:
            return (
                f"attitude (phi, theta, psi) = ({xs[I_PHI]:.3g}, {xs[I_THETA]:.3g}, {xs[I_PSI]:.3g}) rad turned "
                f"{angle:.3g} rad in {t:.3g} s (allowed {tol_r:.3g})",
                True,
                turn,
            )
        return "", True, turn

    def plan_violation(
        self, Ad: np.ndarray, Bd: np.ndarray, e: np.ndarray, X: np.ndarray, U: np.ndarray, m: int
    ) -> str | None:
        """Whether the first ``m`` steps of a QP plan break the model it was solved with, or None.

        OSQP's tolerances are relative to the size of the data, so a sample with huge numbers
        (a keep-out sphere of 1e6 m around the aircraft) can pass them with a plan that no
        aircraft could fly, and that plan is what the fallback flies while measurements are
        held. The allowance is a tenth of the gate's floors (2 m, 0.5 m/s, 0.03 rad, 0.1 rad/s),
        about 7 times the largest residual seen in normal flight.

        Parameters
        ----------
        Ad, Bd, e : numpy.ndarray, shapes (N, 12, 12), (N, 12, 6), (N, 12)
        X : numpy.ndarray, shape (N + 1, 12)
        U : numpy.ndarray, shape (N, 6)
        m : int
            Steps checked.
        """
        pred = (Ad[:m] @ X[:m, :, None] + Bd[:m] @ U[:m, :, None])[:, :, 0] + e[:m]
        err = np.max(np.abs(X[1 : m + 1] - pred), axis=0)
        allowed = 0.1 * self.floor
        over = err > allowed
        if not over.any():
            return None
        i = int(np.flatnonzero(over)[0])
        return (
            f"the QP plan breaks the model by {err[i]:.3g} {STATES[i].unit} in {STATE_NAMES[i]} "
            f"(allowed {allowed[i]:g})"
        )

    # --- state save / restore -------------------------------------------------------------------
    def get_state(self) -> dict:
        """The reference and the hold counter, JSON-serialisable."""
        return {
            "ref_x": None if self.ref_x is None else self.ref_x.tolist(),
            "ref_v_n": self.ref_v_n.tolist(),
            "ref_t": self.ref_t,
            "trusted": self.trusted,
            "held": self.held,
            "turn": self.turn,
            "last_w": self.last_w,
            "last_t": self.last_t,
            "prev_x": None if self.prev_x is None else self.prev_x.tolist(),
            "prev_t": self.prev_t,
        }

    def set_state(self, s: dict) -> None:
        """Restore :meth:`get_state`."""
        self.ref_x = None if s["ref_x"] is None else np.asarray(s["ref_x"], float)
        self.ref_R = np.eye(3) if self.ref_x is None else rotation_nb(*self.ref_x[EUL])
        self.ref_v_n = np.asarray(s["ref_v_n"], float)
        self.ref_t = float(s["ref_t"])
        self.trusted = bool(s["trusted"])
        self.held = int(s["held"])
        self.turn, self.last_w, self.last_t = float(s["turn"]), float(s["last_w"]), float(s["last_t"])
        prev = s.get("prev_x")
        self.prev_x = None if prev is None else np.asarray(prev, float)
        self.prev_t = float(s.get("prev_t", 0.0))
