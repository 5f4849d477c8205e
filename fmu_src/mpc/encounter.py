"""Encounter geometry under the rules of the air (14 CFR 91.113, SERA.3210), from the tracks.

One ownship/intruder pair is classified from the horizontal ground velocities (tracks) and
the relative geometry, never from a cross-track bias. The classes and the ownship's role are
integer codes (:class:`EncounterClass`, :class:`OwnshipRole`) so that they can be outputs.

The rules
---------
* Head-on (14 CFR 91.113(e), SERA.3210(c)(3)(i)): "approaching head-on, or nearly so": each
  aircraft alters course (SERA: heading) to the right. Neither text gives a band; here the
  tracks are within :attr:`RulesOfTheAir.head_on_band` (15 deg) of reciprocal.
* Converging (91.113(d), SERA.3210(c)(3)(ii)): the aircraft that has the other on its right
  gives way; the other has the right of way.
* Overtaking (91.113(f), SERA.3210(c)(3)(iii)): the overtaken aircraft has the right of way,
  the overtaking one alters course to the right. SERA defines the overtaking aircraft as the
  one that "approaches another from the rear on a line forming an angle of less than 70
  degrees with the plane of symmetry of the latter", i.e. from where it could see neither of
  the other's wing navigation lights at night (their sectors reach 110 deg from dead ahead):
  within :attr:`RulesOfTheAir.overtaking_sector` (70 deg) of the other's tail, i.e. more
  than 110 deg from its nose (20 deg abaft its beam).

The geometry
------------
Tracks ``chi = atan2(v_east, v_north)`` of the ground velocities. The *approach bearing* of
the intruder, seen from the ownship, is the direction from which it approaches, the
direction of ``v_own - v_intruder``, relative to the ownship's track, wrapped to
(-pi, pi], positive to the right; the intruder sees the ownship's approach bearing likewise.
On a collision course this is the line of sight; in general it is the "line" of SERA's
overtaking rule. Then, for a pair in conflict (:func:`in_conflict`), in this order:

1. head-on: ``|wrap_angle(chi_intruder - chi_own - pi)| <= head_on_band``;
2. overtaken: the intruder's approach bearing is more than ``pi - overtaking_sector`` off
   the ownship's track (it comes from within the sector around our tail);
3. overtaking: the ownship's approach bearing, seen from the intruder, is (we come from
   within the sector around its tail);
4. converging, from the right when the intruder's approach bearing is in (0, pi), else from
   the left.

With the tracks as the reference directions the classification is antisymmetric. With
``d = chi_i - chi_o``, ``u`` the relative velocity and ``V`` the ground speeds, the sines of
the two approach bearings are ``-V_i sin(d) / |u|`` and ``+V_o sin(d) / |u|``, of opposite
signs: of a converging pair exactly one has the other on its right. And the two rear sectors
(cosines below ``-cos(70 deg)``) cannot hold at once, since the two cosines, scaled by
``|u|``, add up to ``(V_o + V_i)(1 - cos d) >= 0``. A head-on pair approaches from ahead
(``cos`` of the ownship's approach bearing ``(V_o - V_i cos d) / |u| > 0``), so the cases are
disjoint, and the intruder sees the class :attr:`EncounterClass.mirrored`.

Why the ground tracks
---------------------
14 CFR 91.113 speaks of courses (over the ground); SERA.3210 of headings and of the plane of
symmetry of the airframe. In still air they coincide; in a wind each aircraft's heading
differs from its track by its crab angle (up to ``asin(20/75)`` = 15.5 deg in 20 m/s at
75 m/s). The tracks are chosen because (1) they are what surveillance reports for the other
aircraft (ADS-B and radar give ground track and speed; DAIDALUS works on ground velocities
unless it is given a wind), and both aircraft of a pair then classify from the same data, so
that they agree on who gives way, where headings would need each other's heading and each
one's own wind estimate; (2) the missions and the avoidance are flown over the ground: the
aircraft crab to hold their legs, so the class of an encounter between two legs does not
change with the wind (two aircraft on reciprocal legs crabbing into a 20 m/s crosswind have
headings 31 deg off reciprocal, and a heading-based test would call it converging). An
aircraft that holds a heading and drifts has tracks that differ from its heading by the
drift angle; pass its heading as ``course_*`` to classify by the airframe instead (the
relative geometry, a uniform wind's invariant, is the same either way).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from fmu_src.mpc.guidance import wrap_angle
from fmu_src.mpc.well_clear import (
    DO365_WELL_CLEAR,
    horizontal_miss_distance,
    time_to_horizontal_cpa,
)


class EncounterClass(IntEnum):
    """Geometry of one encounter, seen from the ownship (a future FMU output ``encounter_class``)."""

    #: Diverging, or the projected CPA beyond the look-ahead or outside the miss thresholds.
    NO_CONFLICT = 0
    #: Approaching on nearly reciprocal tracks: both alter course to the right.
    HEAD_ON = 1
    #: Converging with the intruder on our right: we give way.
    CONVERGING_RIGHT = 2
    #: Converging with the intruder on our left: we have the right of way.
    CONVERGING_LEFT = 3
    #: We overtake the intruder: we give way, altering course to the right.
    OVERTAKING = 4
    #: The intruder overtakes us: we have the right of way.
    OVERTAKEN = 5

    @property
    def description(self) -> str:
        """What the code means."""
        return _CLASS_DESCRIPTIONS[self]

    @property
    def role(self) -> OwnshipRole:
        """The ownship's role in this class under the rules of the air."""
        return _ROLES[self]

    @property
    def mirrored(self) -> EncounterClass:
        """The class the intruder sees in the same encounter."""
        return _MIRRORED[self]


class OwnshipRole(IntEnum):
    """What the rules of the air ask of the ownship (a future FMU output ``ownship_role``)."""

    #: No conflict: no rule applies.
    NONE = 0
    #: Right of way: hold heading and speed.
    STAND_ON = 1
    #: Give way: converging, pass behind the other; overtaking, alter course to the right.
    GIVE_WAY = 2
    #: Head-on: alter course to the right (both aircraft do).
    TURN_RIGHT = 3

    @property
    def description(self) -> str:
        """What the code means."""
        return _ROLE_DESCRIPTIONS[self]


_CLASS_DESCRIPTIONS = {
    EncounterClass.NO_CONFLICT: "no conflict (diverging, or no CPA within the look-ahead and thresholds)",
    EncounterClass.HEAD_ON: "head-on: both alter course to the right",
    EncounterClass.CONVERGING_RIGHT: "converging from the right: we give way",
    EncounterClass.CONVERGING_LEFT: "converging from the left: we have the right of way",
    EncounterClass.OVERTAKING: "overtaking: we give way and pass on the right",
    EncounterClass.OVERTAKEN: "being overtaken: we have the right of way",
}
_ROLE_DESCRIPTIONS = {
    OwnshipRole.NONE: "no rule applies",
    OwnshipRole.STAND_ON: "stand on: hold heading and speed",
    OwnshipRole.GIVE_WAY: "give way: pass behind, or alter course to the right when overtaking",
    OwnshipRole.TURN_RIGHT: "head-on: alter course to the right",
}
_ROLES = {
    EncounterClass.NO_CONFLICT: OwnshipRole.NONE,
    EncounterClass.HEAD_ON: OwnshipRole.TURN_RIGHT,
    EncounterClass.CONVERGING_RIGHT: OwnshipRole.GIVE_WAY,
    EncounterClass.CONVERGING_LEFT: OwnshipRole.STAND_ON,
    EncounterClass.OVERTAKING: OwnshipRole.GIVE_WAY,
    EncounterClass.OVERTAKEN: OwnshipRole.STAND_ON,
}
_MIRRORED = {
    EncounterClass.NO_CONFLICT: EncounterClass.NO_CONFLICT,
    EncounterClass.HEAD_ON: EncounterClass.HEAD_ON,
    EncounterClass.CONVERGING_RIGHT: EncounterClass.CONVERGING_LEFT,
    EncounterClass.CONVERGING_LEFT: EncounterClass.CONVERGING_RIGHT,
    EncounterClass.OVERTAKING: EncounterClass.OVERTAKEN,
    EncounterClass.OVERTAKEN: EncounterClass.OVERTAKING,
}


_CODE = {c: int(c) for c in EncounterClass}


@dataclass(frozen=True)
class RulesOfTheAir:
    """Bands of the classification and thresholds of its conflict test (SI units, rad).

    Attributes
    ----------
    head_on_band : float
        Tracks within this of reciprocal are head-on, rad (15 deg).
    overtaking_sector : float
        Half-angle of the sector around an aircraft's tail from which an approaching aircraft
        overtakes it, rad (SERA.3210: 70 deg).
    look_ahead : float
        A conflict needs the horizontal CPA within this time, s (DAIDALUS's default
        look-ahead, 180 s).
    hmd : float
        ... and the projected horizontal miss distance within this, m (DO-365's HMD*).
    vertical : float
        ... and the vertical separation at the horizontal CPA within this, m (DO-365's ZTHR).
    """

    head_on_band: float = np.radians(15.0)
    overtaking_sector: float = np.radians(70.0)
    look_ahead: float = 180.0
    hmd: float = DO365_WELL_CLEAR.hmd
    vertical: float = DO365_WELL_CLEAR.z_thr

    def __post_init__(self) -> None:
        if not 0.0 <= self.head_on_band < np.pi / 2:
            raise ValueError(f"RulesOfTheAir.head_on_band = {self.head_on_band!r}: must be in [0, pi/2) rad")
        if not 0.0 <= self.overtaking_sector < np.pi / 2:
            raise ValueError(f"RulesOfTheAir.overtaking_sector = {self.overtaking_sector!r}: must be in [0, pi/2) rad")
        for name in ("look_ahead", "hmd", "vertical"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0.0):
                raise ValueError(f"RulesOfTheAir.{name} = {value!r}: must be finite and >= 0")


#: The defaults: 15 deg head-on band, SERA's 70 deg overtaking sector, DO-365 thresholds, 180 s.
RULES_OF_THE_AIR = RulesOfTheAir()


def track(v_n: np.ndarray) -> np.ndarray:
    """Course over ground ``atan2(v_east, v_north)``, rad in (-pi, pi], shape ``(...)``.

    Parameters
    ----------
    v_n : numpy.ndarray, shape (..., 3)
        Ground velocity, NED, m/s. Without horizontal speed the track is 0 (north).
    """
    v_n = np.asarray(v_n, float)
    return np.arctan2(v_n[..., 1], v_n[..., 0])


def approach_bearing(v_own_n: np.ndarray, v_intr_n: np.ndarray, course_own: np.ndarray) -> np.ndarray:
    """Direction from which the intruder approaches, relative to the ownship's course, shape ``(...)``.

    The direction of ``v_own - v_intruder`` (horizontal) minus ``course_own``, wrapped to
    (-pi, pi], rad; positive to the right (clockwise seen from above).

    Parameters
    ----------
    v_own_n, v_intr_n : numpy.ndarray, shape (..., 3)
        Ground velocities, NED, m/s.
    course_own : numpy.ndarray, shape (...)
        The ownship's reference direction (its track, or its heading), rad.
    """
    u = np.asarray(v_own_n, float) - np.asarray(v_intr_n, float)
    return wrap_angle(np.arctan2(u[..., 1], u[..., 0]) - course_own)


def in_conflict(s_n: np.ndarray, v_n: np.ndarray, rules: RulesOfTheAir = RULES_OF_THE_AIR) -> np.ndarray:
    """The conflict test of the classification, shape ``(...)``.

    Closing horizontally (``s_h . v_h < 0``), the horizontal CPA within ``rules.look_ahead``,
    its projected miss distance within ``rules.hmd`` and the vertical separation at that time
    (straight-line extrapolation) within ``rules.vertical``.

    Parameters
    ----------
    s_n : numpy.ndarray, shape (..., 3)
        Relative position ``p_intruder - p_own``, NED, m.
    v_n : numpy.ndarray, shape (..., 3)
        Relative velocity ``v_intruder - v_own``, NED, m/s.
    rules : RulesOfTheAir
    """
    s_n, v_n = np.broadcast_arrays(np.asarray(s_n, float), np.asarray(v_n, float))
    closing = s_n[..., 0] * v_n[..., 0] + s_n[..., 1] * v_n[..., 1] < 0.0
    t = time_to_horizontal_cpa(s_n, v_n)
    dz = np.abs(s_n[..., 2] + t * v_n[..., 2])
    return (
        closing & (t <= rules.look_ahead) & (horizontal_miss_distance(s_n, v_n) <= rules.hmd) & (dz <= rules.vertical)
    )


def classify(
    p_own_n: np.ndarray,
    v_own_n: np.ndarray,
    p_intr_n: np.ndarray,
    v_intr_n: np.ndarray,
    rules: RulesOfTheAir = RULES_OF_THE_AIR,
    course_own: np.ndarray | None = None,
    course_intr: np.ndarray | None = None,
) -> np.ndarray:
    """The encounter class seen from the ownship (codes of :class:`EncounterClass`), shape ``(...)``.

    Parameters
    ----------
    p_own_n, v_own_n : numpy.ndarray, shape (..., 3)
        The ownship's position (m) and ground velocity (m/s), NED.
    p_intr_n, v_intr_n : numpy.ndarray, shape (..., 3)
        The intruder's, likewise.
    rules : RulesOfTheAir
    course_own, course_intr : numpy.ndarray, shape (...), optional
        Reference directions, rad: by default the ground tracks (see the module's reasons);
        headings classify by the airframes instead.

    Returns
    -------
    numpy.ndarray of int, shape (...)
    """
    p_own_n, v_own_n, p_intr_n, v_intr_n = np.broadcast_arrays(
        *(np.asarray(x, float) for x in (p_own_n, v_own_n, p_intr_n, v_intr_n))
    )
    conflict = in_conflict(p_intr_n - p_own_n, v_intr_n - v_own_n, rules)
    out = geometry_class(v_own_n, v_intr_n, rules, course_own, course_intr)
    return np.where(conflict, out, EncounterClass.NO_CONFLICT).astype(int)


def geometry_class(
    v_own_n: np.ndarray,
    v_intr_n: np.ndarray,
    rules: RulesOfTheAir = RULES_OF_THE_AIR,
    course_own: np.ndarray | None = None,
    course_intr: np.ndarray | None = None,
) -> np.ndarray:
    """The class the geometry would have if the pair were in conflict, shape ``(...)``.

    :func:`classify` without its conflict test (never :attr:`EncounterClass.NO_CONFLICT`): for
    a caller with its own conflict test, such as the resolution layer, whose kinematic
    trajectories find conflicts that the straight-line test of :func:`in_conflict` does not.

    Parameters
    ----------
    v_own_n, v_intr_n : numpy.ndarray, shape (..., 3)
        Ground velocities, NED, m/s.
    rules : RulesOfTheAir
    course_own, course_intr : numpy.ndarray, shape (...), optional
        Reference directions, rad (see :func:`classify`).

    Returns
    -------
    numpy.ndarray of int, shape (...)
    """
    v_own_n, v_intr_n = np.asarray(v_own_n, float), np.asarray(v_intr_n, float)
    chi_o = track(v_own_n) if course_own is None else np.asarray(course_own, float)
    chi_i = track(v_intr_n) if course_intr is None else np.asarray(course_intr, float)
    head_on = np.abs(wrap_angle(chi_i - chi_o - np.pi)) <= rules.head_on_band
    rear = np.pi - rules.overtaking_sector
    # The two approach bearings (approach_bearing), from one relative velocity u = v_own - v_intr.
    u = v_own_n[..., :2] - v_intr_n[..., :2]
    phi = np.arctan2(u[..., 1], u[..., 0])
    seen_by_own = wrap_angle(phi - chi_o)
    seen_by_intr = wrap_angle(phi + np.pi - chi_i)
    # (Plain ints: numpy converts an IntEnum member slowly, at every call.)
    out = np.where(seen_by_own > 0.0, _CODE[EncounterClass.CONVERGING_RIGHT], _CODE[EncounterClass.CONVERGING_LEFT])
    out = np.where(np.abs(seen_by_intr) > rear, _CODE[EncounterClass.OVERTAKING], out)
    out = np.where(np.abs(seen_by_own) > rear, _CODE[EncounterClass.OVERTAKEN], out)
    return np.where(head_on, _CODE[EncounterClass.HEAD_ON], out)


def role(encounter_class: np.ndarray | int) -> np.ndarray:
    """The ownship's role for class codes (codes of :class:`OwnshipRole`), same shape.

    Parameters
    ----------
    encounter_class : numpy.ndarray of int or int
        Codes of :class:`EncounterClass`.
    """
    table = np.array([int(EncounterClass(k).role) for k in range(len(EncounterClass))])
    return table[np.asarray(encounter_class, int)]
