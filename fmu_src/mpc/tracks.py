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


def associate(s_prev, v_prev, s_n, v_own_n, dt: float) -> list[int]:
    """The previous track each slot continues, -1 for none (see the module's description).

    Plain floats (at most eight of each, where numpy's per-call cost would be most of the work).

    Parameters
    ----------
    s_prev, v_prev : sequence of 3 floats, T of them
        The tracks' positions relative to the ownship (m) and velocities (m/s) at the previous sample, NED.
    s_n : sequence of 3 floats, I of them
        This sample's traffic positions relative to the ownship, NED, m.
    v_own_n : sequence of 3 floats
        The ownship's ground velocity, NED, m/s.
    dt : float
        Time since the previous sample, s (> 0).

    Returns
    -------
    list of int, length I
    """
    match = [-1] * len(s_n)
    if not len(s_prev) or not len(s_n):
        return match
    gate = GATE_MIN + 0.5 * GATE_ACCEL * dt * dt
    g2 = gate * gate
    ox, oy, oz = (float(x) for x in v_own_n)
    pairs = []
    for i, ((sx, sy, sz), (vx, vy, vz)) in enumerate(zip(s_prev, v_prev)):
        qx, qy, qz = sx + (vx - ox) * dt, sy + (vy - oy) * dt, sz + (vz - oz) * dt  # predicted
        for j, (px, py, pz) in enumerate(s_n):
            dx, dy, dz = px - qx, py - qy, pz - qz
            d = dx * dx + dy * dy + dz * dz
            if d <= g2:  # (a NaN never is)
                pairs.append((d, i, j))
    pairs.sort()  # the smallest distance first; ties: the lower track, then the lower slot
    taken_t, taken_s = set(), set()
    for _, i, j in pairs:
        if i not in taken_t and j not in taken_s:
            match[j] = i
            taken_t.add(i)
            taken_s.add(j)
    return match


class TrafficTracks:
    """The tracks of the previous sample, with their track rates (see the module's description).

    Attributes
    ----------
    t : float
        Time of the sample, s.
    s, v, rate, has_rate, course0, has_course0 : numpy.ndarray
        Per track (I): the position relative to the ownship (I, 3; NED, m) and the ground velocity (I, 3;
        NED, m/s) then, the filtered track rate (rad/s) and whether it is known, the first course (rad) and
        whether it is known (copies; the tracks are kept as plain floats).
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """No tracks."""
        self.t = 0.0
        self._s: list[list[float]] = []
        self._v: list[list[float]] = []
        self._rate: list[float] = []
        self._has_rate: list[bool] = []
        self._course0: list[float] = []
        self._has_course0: list[bool] = []

    @property
    def s(self) -> np.ndarray:
        return np.array(self._s, float).reshape(-1, 3)

    @property
    def v(self) -> np.ndarray:
        return np.array(self._v, float).reshape(-1, 3)

    @property
    def rate(self) -> np.ndarray:
        return np.array(self._rate, float)

    @property
    def has_rate(self) -> np.ndarray:
        return np.array(self._has_rate, bool)

    @property
    def course0(self) -> np.ndarray:
        return np.array(self._course0, float)

    @property
    def has_course0(self) -> np.ndarray:
        return np.array(self._has_course0, bool)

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
        s_l = np.asarray(s_n, float).reshape(-1, 3).tolist()
        v_l = np.asarray(v_n, float).reshape(-1, 3).tolist()
        if len(s_l) != len(v_l) or len(s_l) > MAX_TRACKS:
            raise ValueError(
                f"{len(s_l)} traffic positions and {len(v_l)} velocities: they must match, at most {MAX_TRACKS}"
            )
        dt = float(t) - self.t
        fresh = not (0.0 < dt <= MAX_GAP)
        match = [-1] * len(s_l) if fresh else associate(self._s, self._v, s_l, np.asarray(v_own_n, float).tolist(), dt)
        out = TrafficTracks()
        out.t = float(t)
        out._s, out._v = s_l, v_l
        a = 0.0 if fresh else dt / (RATE_TAU + dt)
        v2_min = TRACK_SPEED_MIN * TRACK_SPEED_MIN
        for j, i in enumerate(match):
            vx1, vy1 = v_l[j][0], v_l[j][1]
            moving = vx1 * vx1 + vy1 * vy1 > v2_min
            chi1 = math.atan2(vy1, vx1)
            rate, has_rate, course0, has_course0 = 0.0, False, 0.0, False
            if i >= 0 and self._has_course0[i]:
                course0, has_course0 = self._course0[i], True
            elif moving:
                course0, has_course0 = chi1, True
            if i >= 0:
                vx0, vy0 = self._v[i][0], self._v[i][1]
                if vx0 * vx0 + vy0 * vy0 > v2_min and moving:
                    raw = wrap_angle(chi1 - math.atan2(vy0, vx0)) / dt
                    prev = self._rate[i]
                    rate, has_rate = (prev + a * (raw - prev) if self._has_rate[i] else raw), True
            out._rate.append(rate)
            out._has_rate.append(has_rate)
            out._course0.append(course0)
            out._has_course0.append(has_course0)
        return out

    def turn_rates(self) -> np.ndarray:
        """The tracks' rates where known and at least :data:`TURN_RATE_MIN` in magnitude, else 0, rad/s (I,)."""
        return np.array(
            [r if h and abs(r) >= TURN_RATE_MIN else 0.0 for r, h in zip(self._rate, self._has_rate)], float
        )

    def course_changes(self) -> np.ndarray:
        """The tracks' ground tracks less their first ones, wrapped to (-pi, pi], rad (I,); 0 where either is
        unknown (slower than :data:`TRACK_SPEED_MIN` horizontally)."""
        v2_min = TRACK_SPEED_MIN * TRACK_SPEED_MIN
        out = []
        for (vx, vy, _), c0, has in zip(self._v, self._course0, self._has_course0):
            out.append(wrap_angle(math.atan2(vy, vx) - c0) if has and vx * vx + vy * vy > v2_min else 0.0)
        return np.array(out, float)

    def get_state(self) -> list[float]:
        """Hidden state, shape (:data:`STATE_LEN`,): the count, the time, then per track the relative
        position, the velocity, the rate, the has-rate flag, the first course and its flag (unused tracks
        zero)."""
        out = [float(len(self._s)), self.t]
        for row in zip(self._s, self._v, self._rate, self._has_rate, self._course0, self._has_course0):
            out += [*row[0], *row[1], row[2], float(row[3]), row[4], float(row[5])]
        return out + [0.0] * (STATE_LEN - len(out))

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
        self._s, self._v = rows[:, 0:3].tolist(), rows[:, 3:6].tolist()
        self._rate, self._has_rate = rows[:, 6].tolist(), (rows[:, 7] == 1.0).tolist()
        self._course0, self._has_course0 = rows[:, 8].tolist(), (rows[:, 9] == 1.0).tolist()
