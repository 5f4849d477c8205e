"""Where a turning intruder is going: the course its turn leads onto, for the resolution layer.

The manoeuvre bands (:mod:`fmu_src.mpc.bands`) take every intruder as flying straight at its present
ground velocity. An intruder that turns toward us (``turning_intruder``: from a parallel track onto a
collision course) is then planned against a line it is leaving: a give-way resolution that passes
behind that line passes ahead of where the intruder is going, and the class is that of a course it no
longer flies.

The projection: an intruder with a reported track rate (:meth:`fmu_src.mpc.tracks.TrafficTracks.turn_rates`)
keeps turning, in the sense of its rate, for as long as the turn brings its straight line closer to us.
Its course is stepped by ``step`` in that sense, over at most a half turn and at most what its rate
turns within the look-ahead; for each course the straight line from its present position at its present
speed is judged against our mission's velocity held, by its horizontal miss distance (the projected
one while closing, the present range when not). It rolls out on the last course before that distance
stops decreasing: an intruder turning onto a collision course is taken to complete it, one whose turn
takes it away from us keeps its present course. Its position is kept; only its velocity changes, so
the bands, the classification and the pass-behind test see the course it is turning onto.

The worst case over the turn in progress, not an intent model: a turn that ends earlier leaves the
intruder between its present course and the projected one. Only the references change; the MPC's
keep-out keeps the slots' measured positions and velocities.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["project_turns"]


def project_turns(
    rel_p: np.ndarray,
    v_intr_n: np.ndarray,
    turn_rate: np.ndarray,
    v_own_n: tuple[float, float, float] | np.ndarray,
    look_ahead: float,
    step: float,
) -> np.ndarray:
    """The velocities the turning intruders roll out with (see the module's description).

    Plain floats and :mod:`math`, in the order of the native stage (``fmu_src/export/native/daa.c``,
    ``project_turns``), so that both builds give the same bits.

    Parameters
    ----------
    rel_p : numpy.ndarray, shape (I, 3)
        The intruders' positions relative to the ownship, NED, m.
    v_intr_n : numpy.ndarray, shape (I, 3)
        Their ground velocities, NED, m/s.
    turn_rate : numpy.ndarray, shape (I,)
        Their track rates, rad/s (0: straight, kept as it is; positive: turning right).
    v_own_n : sequence of 3 floats
        The ownship's mission velocity, held, NED, m/s.
    look_ahead : float
        s (> 0): the turn is projected over at most ``|rate| look_ahead`` (and a half turn).
    step : float
        Course step, rad (> 0).

    Returns
    -------
    numpy.ndarray, shape (I, 3)
        The velocities, NED, m/s: the present one where the intruder does not turn, or turns away; the
        vertical speed is kept.
    """
    rel = np.asarray(rel_p, float).reshape(-1, 3)
    vel = np.array(v_intr_n, float).reshape(-1, 3)
    rates = np.asarray(turn_rate, float).reshape(-1)
    if rates.shape != (len(rel),) or vel.shape != rel.shape:
        raise ValueError(f"turn_rate has {rates.size} values for {len(rel)} intruders and {len(vel)} velocities")
    won, woe = float(v_own_n[0]), float(v_own_n[1])
    for i in range(len(rel)):
        w = float(rates[i])
        vn, ve = float(vel[i, 0]), float(vel[i, 1])
        speed = math.hypot(vn, ve)
        if w == 0.0 or not speed > 0.0:
            continue
        chi = math.atan2(ve, vn)
        sense = 1.0 if w > 0.0 else -1.0
        sn, se = float(rel[i, 0]), float(rel[i, 1])
        r2 = sn * sn + se * se
        n_steps = int(math.floor(min(math.pi, abs(w) * look_ahead) / step + 1e-9))
        best, best_psi = math.inf, chi
        for k in range(n_steps + 1):
            psi = chi + sense * step * k
            un, ue = speed * math.cos(psi) - won, speed * math.sin(psi) - woe
            a = un * un + ue * ue
            sv = sn * un + se * ue
            miss2 = r2 - sv * sv / a if (sv < 0.0 and a > 0.0) else r2
            if not miss2 < best:  # the turn begins to take it away: it rolls out on the last course
                break
            best, best_psi = miss2, psi
        if best_psi != chi:
            vel[i, 0], vel[i, 1] = speed * math.cos(best_psi), speed * math.sin(best_psi)
    return vel
