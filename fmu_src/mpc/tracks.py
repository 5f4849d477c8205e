"""Traffic tracks: which slot holds which aircraft from one sample to the next, and each one's track rate.

The obstacle slots carry a position and a velocity but no identity, and their order is the host's:
the fmpy master gives the nearest objects first (``orchestrator/master/world.py``), so two aircraft
swap slots whenever their distances cross, and another host may fill them in any order. The
resolution layer needs the same aircraft's velocity over successive samples to see that it
manoeuvres (the stand-on aircraft judges the give-way one's turn, :func:`fmu_src.mpc.resolution.resolve`),
so this stage associates the traffic of each sample with the tracks of the previous one:

* **prediction**: each track's relative position moved on by its relative velocity over the time
  since the last sample (the intruder's last velocity less the ownship's present one);
* **gate**: a slot can continue a track only within :data:`GATE_MIN` plus the distance
  :data:`GATE_ACCEL` covers over that time (two aircraft manoeuvring apart at once);
* **assignment**: greedy nearest neighbour over all track-slot pairs inside the gate, smallest
  distance first (ties: the lower track, then the lower slot), so the result does not depend on the
  slot order; an unmatched slot starts a new track, an unmatched track ends;
* **track rate**: the change of the ground track (``atan2(v_e, v_n)``) over the change of time,
  first-order filtered with time constant :data:`RATE_TAU` from its first value (a constant turn
  gives its exact rate from the second sample on). A track slower than :data:`TRACK_SPEED_MIN`
  horizontally has no track angle and no rate. :meth:`TrafficTracks.turn_rates` reports a rate
  only from :data:`TURN_RATE_MIN` on (below, straight flight: noise must not bend the projection);
* **course change**: the ground track now less the first one the track had (its first sample faster
  than :data:`TRACK_SPEED_MIN` horizontally), wrapped to (-pi, pi]: how far the aircraft has
  manoeuvred since it was first seen (:meth:`TrafficTracks.course_changes`).

After :data:`MAX_GAP` without a sample (or when time goes backwards) every track starts anew. The
state is a flat array (:meth:`TrafficTracks.get_state`) that the FMU state carries; the C stage
(``fmu_src/export/native/daa.c``) does the same operations in the same order.
"""

from __future__ import annotations

import math

import numpy as np

from fmu_src.mpc.guidance import wrap_angle
from fmu_src.mpc.slots import MAX_OBSTACLES

#: Most tracks (one per obstacle slot).
MAX_TRACKS = MAX_OBSTACLES
#: The association gate at no elapsed time, m.
GATE_MIN = 50.0
#: The relative acceleration the gate allows for (two aircraft each pulling 1.5 g apart), m/s^2.
GATE_ACCEL = 30.0
#: Longest time between samples over which a track continues, s.
MAX_GAP = 2.0
#: Time constant of the track-rate filter, s.
RATE_TAU = 1.0
#: Horizontal speed below which a track has no track angle, m/s.
TRACK_SPEED_MIN = 1.0
#: Track rates below this (absolute) are reported as straight flight, rad/s (1 deg/s; a give-way turn
#: of the resolution layer is 5 deg/s, a standard-rate turn 3 deg/s).
TURN_RATE_MIN = math.radians(1.0)
#: Floats per track in the state: relative position (3), velocity (3), rate, has-rate flag, first course,
#: has-first-course flag.
_PER_TRACK = 10
#: Length of :meth:`TrafficTracks.get_state`: the count, the time, then the tracks.
STATE_LEN = 2 + _PER_TRACK * MAX_TRACKS


def associate(s_prev: np.ndarray, v_prev: np.ndarray, s_n: np.ndarray, v_own_n: np.ndarray, dt: float) -> np.ndarray:
    """The previous track each slot continues, -1 for none (see the module's description).

    Parameters
    ----------
    s_prev, v_prev : numpy.ndarray, shape (T, 3)
        The tracks' positions relative to the ownship (m) and velocities (m/s) at the previous sample, NED.
    s_n : numpy.ndarray, shape (I, 3)
        This sample's traffic positions relative to the ownship, NED, m.
    v_own_n : numpy.ndarray, shape (3,)
        The ownship's ground velocity, NED, m/s.
    dt : float
        Time since the previous sample, s (> 0).

    Returns
    -------
    numpy.ndarray of int, shape (I,)
    """
    n_t, n_i = len(s_prev), len(s_n)
    match = np.full(n_i, -1, int)
    if not n_t or not n_i:
        return match
    q = s_prev + (v_prev - v_own_n) * dt  # (T, 3) the predicted relative positions
    dx = s_n[None, :, 0] - q[:, None, 0]
    dy = s_n[None, :, 1] - q[:, None, 1]
    dz = s_n[None, :, 2] - q[:, None, 2]
    d2 = dx * dx + dy * dy + dz * dz  # (T, I)
    gate = GATE_MIN + 0.5 * GATE_ACCEL * dt * dt
    d2 = np.where(d2 <= gate * gate, d2, np.inf)
    for _ in range(min(n_t, n_i)):
        k = int(np.argmin(d2))  # row-major: the lower track, then the lower slot, on a tie
        if d2.flat[k] == np.inf:
            break
        i, j = divmod(k, n_i)
        match[j] = i
        d2[i, :] = np.inf
        d2[:, j] = np.inf
    return match


class TrafficTracks:
    """The tracks of the previous sample, with their track rates (see the module's description)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """No tracks."""
        self.t = 0.0
        self.s = np.zeros((0, 3))
        self.v = np.zeros((0, 3))
        self.rate = np.zeros(0)
        self.has_rate = np.zeros(0, bool)
        self.course0 = np.zeros(0)
        self.has_course0 = np.zeros(0, bool)

    def update(self, t: float, s_n: np.ndarray, v_n: np.ndarray, v_own_n: np.ndarray) -> TrafficTracks:
        """The tracks after this sample's traffic (a new object; ``self`` is unchanged).

        Parameters
        ----------
        t : float
            s.
        s_n, v_n : numpy.ndarray, shape (I, 3)
            The traffic's positions relative to the ownship (m) and ground velocities (m/s), NED; I at
            most :data:`MAX_TRACKS`.
        v_own_n : numpy.ndarray, shape (3,)
            The ownship's ground velocity, NED, m/s.
        """
        s_n, v_n = np.asarray(s_n, float).reshape(-1, 3), np.asarray(v_n, float).reshape(-1, 3)
        if len(s_n) > MAX_TRACKS:
            raise ValueError(f"{len(s_n)} traffic slots: at most {MAX_TRACKS} are tracked")
        dt = float(t) - self.t
        fresh = not (0.0 < dt <= MAX_GAP)
        match = np.full(len(s_n), -1, int) if fresh else associate(self.s, self.v, s_n, np.asarray(v_own_n), dt)
        out = TrafficTracks()
        out.t = float(t)
        out.s, out.v = s_n.copy(), v_n.copy()
        n = len(s_n)
        out.rate, out.has_rate = np.zeros(n), np.zeros(n, bool)
        out.course0, out.has_course0 = np.zeros(n), np.zeros(n, bool)
        a = 0.0 if fresh else dt / (RATE_TAU + dt)
        v2_min = TRACK_SPEED_MIN * TRACK_SPEED_MIN
        for j, i in enumerate(match):
            vx1, vy1 = float(v_n[j, 0]), float(v_n[j, 1])
            moving = vx1 * vx1 + vy1 * vy1 > v2_min
            chi1 = math.atan2(vy1, vx1)
            if i >= 0 and self.has_course0[i]:
                out.course0[j], out.has_course0[j] = self.course0[i], True
            elif moving:
                out.course0[j], out.has_course0[j] = chi1, True
            if i < 0:
                continue
            vx0, vy0 = float(self.v[i, 0]), float(self.v[i, 1])
            if not (vx0 * vx0 + vy0 * vy0 > v2_min and moving):
                continue
            raw = wrap_angle(chi1 - math.atan2(vy0, vx0)) / dt
            prev = float(self.rate[i])
            out.rate[j] = prev + a * (raw - prev) if self.has_rate[i] else raw
            out.has_rate[j] = True
        return out

    def turn_rates(self) -> np.ndarray:
        """The tracks' rates where known and at least :data:`TURN_RATE_MIN` in magnitude, else 0, rad/s (I,)."""
        return np.where(self.has_rate & (np.abs(self.rate) >= TURN_RATE_MIN), self.rate, 0.0)

    def course_changes(self) -> np.ndarray:
        """The tracks' ground tracks less their first ones, wrapped to (-pi, pi], rad (I,); 0 where either is
        unknown (slower than :data:`TRACK_SPEED_MIN` horizontally)."""
        out = np.zeros(len(self.s))
        v2_min = TRACK_SPEED_MIN * TRACK_SPEED_MIN
        for j in range(len(self.s)):
            vx, vy = float(self.v[j, 0]), float(self.v[j, 1])
            if self.has_course0[j] and vx * vx + vy * vy > v2_min:
                out[j] = wrap_angle(math.atan2(vy, vx) - float(self.course0[j]))
        return out

    def get_state(self) -> list[float]:
        """Hidden state, shape (:data:`STATE_LEN`,): the count, the time, then per track the relative
        position, the velocity, the rate, the has-rate flag, the first course and its flag (unused tracks
        zero)."""
        out = np.zeros(STATE_LEN)
        n = len(self.s)
        out[0], out[1] = n, self.t
        rows = out[2:].reshape(MAX_TRACKS, _PER_TRACK)
        rows[:n, 0:3], rows[:n, 3:6], rows[:n, 6], rows[:n, 7] = self.s, self.v, self.rate, self.has_rate
        rows[:n, 8], rows[:n, 9] = self.course0, self.has_course0
        return out.tolist()

    def set_state(self, s: list[float]) -> None:
        """Restore :meth:`get_state`; a wrong length or value raises ValueError naming the entry."""
        a = np.asarray(s, float).reshape(-1)
        if a.shape != (STATE_LEN,):
            raise ValueError(f"traffic tracks state has {a.size} values: needs {STATE_LEN}")
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            raise ValueError(f"traffic tracks state entry {int(bad[0])} = {float(a[bad[0]])!r}: must be finite")
        n = a[0]
        if not (0.0 <= n <= MAX_TRACKS and n == math.floor(n)):
            raise ValueError(f"traffic tracks count = {float(n)!r}: allowed the integers 0 .. {MAX_TRACKS}")
        rows = a[2:].reshape(MAX_TRACKS, _PER_TRACK)[: int(n)]
        for col, what in ((7, "has-rate flag"), (9, "has-first-course flag")):
            flags = rows[:, col]
            if not np.all((flags == 0.0) | (flags == 1.0)):
                k = int(np.flatnonzero((flags != 0.0) & (flags != 1.0))[0])
                raise ValueError(f"traffic track {k} {what} = {float(flags[k])!r}: must be 0 or 1")
        self.t = float(a[1])
        self.s, self.v = rows[:, 0:3].copy(), rows[:, 3:6].copy()
        self.rate, self.has_rate = rows[:, 6].copy(), rows[:, 7] == 1.0
        self.course0, self.has_course0 = rows[:, 8].copy(), rows[:, 9] == 1.0
