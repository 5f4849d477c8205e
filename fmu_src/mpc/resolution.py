"""The resolution layer: from the manoeuvre bands to one well-clear manoeuvre under the rules of the air.

Every sample (:func:`resolve`, or :meth:`ResolutionLayer.step` which keeps the state):

1. **bands** (:func:`fmu_src.mpc.bands.compute_bands`): for each candidate ground track, vertical
   speed and ground speed, the first loss of well clear over the look-ahead, with the ownship's
   kinematic manoeuvre to it and the intruders straight; index 0 of each band is the mission's value
   (the reference the guidance asks for);
2. **conflict**: the mission's trajectory (index 0 of the three bands) loses well clear within the
   look-ahead; the intruder that loses it first is the critical one, and its encounter class and
   the ownship's role (:func:`fmu_src.mpc.encounter.geometry_class`, from the ground tracks, the
   ownship's taken from the mission so that its own resolution does not change the class) are the
   summary;
3. **the rules of the air** for every intruder in conflict:

   * head-on: turn right (the right-hand tracks only);
   * converging from the right, we give way: pass behind it, never crossing its track ahead of it
     (turning right when both sides would);
   * overtaking: pass on the right;
   * converging from the left, or being overtaken: we have the right of way and hold course and
     speed, until the time to loss of well clear falls to :attr:`ResolutionSettings.stand_on_time`
     with the conflict still there and the other not giving way (judged on its manoeuvre: its turn,
     or the line it turned onto, :func:`_others_give_way`): then we act, to either side (an
     overtaken aircraft never by descending; its speed candidates stay in the airspeed band);

4. **the choice**: the kinds in :attr:`ResolutionSettings.priority` (heading, vertical, speed);
   vertical first when the critical intruder climbs or descends through our altitude; for each,
   the free candidate closest to the mission's value on the allowed side, plus
   :attr:`ResolutionSettings.edge_margin` grid steps away from the band edge when those are free too.
   A heading change beyond :attr:`ResolutionSettings.max_track_change` counts as saturated. If the
   rules leave nothing with two or more intruders in conflict, the rules go before well clear: the
   rule-keeping candidate that regains well clear soonest without an NMAC (:func:`_rule_keeping_recovery`).
   Else, or if each of those has an NMAC, the rules yield (any side); if nothing at all is free (well clear is lost, or
   cannot be kept), the **recovery** candidate: the one, without an NMAC, that regains well clear
   soonest (another kind or side must be :attr:`ResolutionSettings.recovery_hysteresis` sooner);
5. **hysteresis** (:class:`ResolutionState`): the kind, the side or sense and the reference being
   flown are kept while that reference is still free (no chasing the band edge back toward the
   mission), then the other candidates of that kind and side first; "clear of conflict" is declared
   only after the mission's trajectory, with the edge margin around it, has been free for
   :attr:`ResolutionSettings.clear_hold`.

See ``docs/daa.md`` for the reasons behind each number.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from fmu_src.mpc.bands import (
    Band,
    Bands,
    BandSettings,
    OwnshipNow,
    OwnshipPerformance,
    compute_bands,
    crosses_ahead,
    horizontal_cpa,
    lowc_turning,
)
from fmu_src.mpc.encounter import RULES_OF_THE_AIR, EncounterClass, OwnshipRole, RulesOfTheAir, geometry_class, role
from fmu_src.mpc.settings import Limits
from fmu_src.mpc.well_clear import horizontal_miss_distance, time_to_horizontal_cpa

__all__ = [
    "Resolution",
    "ResolutionKind",
    "ResolutionLayer",
    "ResolutionSettings",
    "ResolutionState",
    "performance_from_limits",
    "resolve",
    "rules_allow_well_clear",
]


#: A stand-on aircraft takes an intruder whose course has changed this much since first seen as giving way
#: (when its straight line passes on the side the rule asks), rad.
GAVE_WAY_COURSE_CHANGE = math.radians(10.0)


class ResolutionKind(IntEnum):
    """What the resolution changes (a future FMU output ``resolution_kind``)."""

    #: No manoeuvre: fly the mission (no conflict, or standing on with the right of way).
    NONE = 0
    #: A new ground track.
    HEADING = 1
    #: A new vertical speed.
    VERTICAL = 2
    #: A new ground speed along the present track.
    SPEED = 3


@dataclass(frozen=True)
class ResolutionSettings:
    """How the resolution is chosen (SI units, rad).

    Attributes
    ----------
    bands : BandSettings
        Grids, look-ahead and volumes.
    rules : RulesOfTheAir
        The head-on band and the overtaking sector of the classification.
    priority : tuple of ResolutionKind
        The order in which the kinds are tried.
    max_track_change : float
        Largest change of the ground track from the mission's, rad; beyond it the horizontal
        bands count as saturated.
    stand_on_time : float
        With the right of way, hold course and speed until the time to loss of well clear is this
        or less, s.
    clear_hold : float
        The mission's trajectory must be free this long before "clear of conflict", s.
    edge_margin : int
        Grid steps beyond the edge of a band, when free.
    crossing_rate : float
        An intruder whose vertical speed relative to ours exceeds this and that reaches our
        altitude within the look-ahead climbs or descends through our level: vertical goes
        first, m/s.
    recovery_hysteresis : float
        In a recovery, another kind or side must regain well clear this much sooner to be taken, s.
    clear_miss_factor : float
        "Clear of conflict" waits while an intruder still approaches with a miss distance within
        this many HMD* and a vertical separation within this many ZTHR (a cooperating aircraft's
        resolution makes our mission free only while it flies it).
    """

    bands: BandSettings = field(default_factory=BandSettings)
    rules: RulesOfTheAir = RULES_OF_THE_AIR
    priority: tuple[ResolutionKind, ...] = (ResolutionKind.HEADING, ResolutionKind.VERTICAL, ResolutionKind.SPEED)
    max_track_change: float = math.radians(120.0)
    stand_on_time: float = 10.0
    clear_hold: float = 2.0
    edge_margin: int = 1
    crossing_rate: float = 1.0
    recovery_hysteresis: float = 5.0
    clear_miss_factor: float = 2.5

    def __post_init__(self) -> None:
        kinds = [ResolutionKind(k) for k in self.priority]
        if not kinds or len(set(kinds)) != len(kinds) or ResolutionKind.NONE in kinds:
            raise ValueError(
                f"ResolutionSettings.priority = {self.priority!r}: must list HEADING, VERTICAL and/or SPEED, "
                "each at most once"
            )
        if not 0.0 < self.max_track_change <= math.pi:
            raise ValueError(f"ResolutionSettings.max_track_change = {self.max_track_change!r} rad: must be in (0, pi]")
        for name in ("stand_on_time", "clear_hold", "crossing_rate", "recovery_hysteresis", "clear_miss_factor"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0.0):
                raise ValueError(f"ResolutionSettings.{name} = {value!r}: must be finite and >= 0")
        if not (isinstance(self.edge_margin, int) and 0 <= self.edge_margin <= 10):
            raise ValueError(f"ResolutionSettings.edge_margin = {self.edge_margin!r}: must be an integer in [0, 10]")


def performance_from_limits(
    limits: Limits,
    airspeed: float,
    g: float,
    bank_fraction: float = 0.75,
    vertical_accel: float = 1.0,
    accel: float = 1.0,
    latency: float = 1.0,
    altitude_min: float = -math.inf,
    altitude_max: float = math.inf,
) -> OwnshipPerformance:
    """The ownship's performance from the controller's flight-envelope limits.

    Turns bank at ``bank_fraction`` of ``limits.bank_max`` (the guidance's reference turns use 0.75 of
    it, and the rest is the MPC's margin); the vertical rates are ``airspeed sin(climb_angle_max)``.

    Parameters
    ----------
    limits : fmu_src.mpc.settings.Limits
    airspeed : float
        The commanded airspeed, m/s.
    g : float
        Gravity, m/s^2.
    bank_fraction, vertical_accel, accel, latency, altitude_min, altitude_max
        See :class:`fmu_src.mpc.bands.OwnshipPerformance` (m/s^2, s, m).
    """
    vs = airspeed * math.sin(limits.climb_angle_max)
    return OwnshipPerformance(
        bank=bank_fraction * limits.bank_max,
        climb_rate_max=vs,
        descent_rate_max=vs,
        vertical_accel=vertical_accel,
        speed_min=limits.speed_min,
        speed_max=limits.speed_max,
        accel=accel,
        latency=latency,
        altitude_min=altitude_min,
        altitude_max=altitude_max,
        g=g,
    )


#: Recovery candidates whose regain times differ by at most this (s), and then whose changes differ by at most
#: this many grid steps, tie (:func:`_recovery_choice`): far above the last-bit differences of two summation
#: orders (about 1e-12 s), far below a difference that matters (the 0.1 s sample).
RECOVERY_TIE = 1e-6

_STATE_FIELDS = ("active", "kind", "sense", "value", "clearing", "clear_since")


@dataclass
class ResolutionState:
    """What the layer remembers between samples (the hysteresis); a flat array for the FMU state.

    Attributes
    ----------
    active : bool
        A resolution is being flown (from the first manoeuvre to clear of conflict).
    kind : int
        The :class:`ResolutionKind` being flown.
    sense : int
        Its side or sense: heading +1 right, -1 left of the mission's track; vertical +1 climb,
        -1 descend; speed +1 faster, -1 slower; 0 for none.
    value : float
        The reference being flown: ground track (rad), NED vertical speed (m/s) or ground speed (m/s).
    clearing : bool
        The mission's trajectory is free and the clear hold runs since :attr:`clear_since`.
    clear_since : float
        s.
    """

    active: bool = False
    kind: int = int(ResolutionKind.NONE)
    sense: int = 0
    value: float = 0.0
    clearing: bool = False
    clear_since: float = 0.0

    def to_array(self) -> np.ndarray:
        """The state as floats, shape (6,), in the order of the attributes."""
        return np.array([float(getattr(self, f)) for f in _STATE_FIELDS])

    @classmethod
    def from_array(cls, a: np.ndarray | list[float]) -> ResolutionState:
        """Restore :meth:`to_array`; a wrong length or value raises ValueError naming the field."""
        a = np.asarray(a, float).reshape(-1)
        if a.shape != (len(_STATE_FIELDS),):
            raise ValueError(f"ResolutionState array has {a.size} values: needs {len(_STATE_FIELDS)} {_STATE_FIELDS}")
        allowed = {
            "active": (0.0, 1.0),
            "kind": tuple(float(k) for k in ResolutionKind),
            "sense": (-1.0, 0.0, 1.0),
            "clearing": (0.0, 1.0),
        }
        for name, value in zip(_STATE_FIELDS, a):
            if name in allowed and value not in allowed[name]:
                raise ValueError(f"ResolutionState.{name} = {float(value)!r}: allowed {allowed[name]}")
            if not np.isfinite(value):
                raise ValueError(f"ResolutionState.{name} = {float(value)!r}: must be finite")
        return cls(bool(a[0]), int(a[1]), int(a[2]), float(a[3]), bool(a[4]), float(a[5]))


@dataclass(frozen=True)
class Resolution:
    """The layer's answer for one sample (the references for the MPC and the outputs).

    Attributes
    ----------
    conflict : bool
        The mission's trajectory loses well clear within the look-ahead.
    time_to_lowc : float
        When it does, s (``inf``: it does not; 0: well clear is lost now).
    kind : ResolutionKind
    recovery : bool
        No candidate keeps well clear: the reference regains it soonest without an NMAC.
    clear_of_conflict : bool
        No conflict and no resolution in progress: the guidance flies the mission.
    track_ref : float
        Ground track to fly, rad.
    heading_ref : float
        The heading of that track in the wind at the present airspeed, rad.
    vz_ref : float
        NED vertical speed to fly, m/s (positive down).
    altitude_ref : float
        For a vertical resolution, the altitude that ``vz_ref`` reaches at the end of the
        look-ahead, within the altitude limits, m; else the present altitude.
    gs_ref, airspeed_ref : float
        Ground speed along the track to fly and its airspeed, m/s.
    side : int
        +1 right, -1 left of the mission's track, 0 for none.
    encounter_class : int
        :class:`fmu_src.mpc.encounter.EncounterClass` of the critical intruder (NO_CONFLICT if none).
    ownship_role : int
        :class:`fmu_src.mpc.encounter.OwnshipRole` in it.
    standing_on : bool
        In conflict, with the right of way, holding course and speed.
    critical_intruder : int
        Index of the intruder that loses well clear first, -1 if none.
    bands : Bands
        The bands of this sample (for plotting).
    """

    conflict: bool
    time_to_lowc: float
    kind: ResolutionKind
    recovery: bool
    clear_of_conflict: bool
    track_ref: float
    heading_ref: float
    vz_ref: float
    altitude_ref: float
    gs_ref: float
    airspeed_ref: float
    side: int
    encounter_class: int
    ownship_role: int
    standing_on: bool
    critical_intruder: int
    bands: Bands

    def outputs(self) -> dict[str, float]:
        """The scalars as finite floats, for FMU outputs (``time_to_lowc`` capped at the look-ahead)."""
        t = min(self.time_to_lowc, self.bands.look_ahead)
        return {
            "daa_conflict": float(self.conflict),
            "daa_time_to_lowc": t,
            "daa_kind": float(self.kind),
            "daa_recovery": float(self.recovery),
            "daa_clear_of_conflict": float(self.clear_of_conflict),
            "daa_track_ref": self.track_ref,
            "daa_heading_ref": self.heading_ref,
            "daa_vz_ref": self.vz_ref,
            "daa_altitude_ref": self.altitude_ref,
            "daa_gs_ref": self.gs_ref,
            "daa_airspeed_ref": self.airspeed_ref,
            "encounter_class": float(self.encounter_class),
            "ownship_role": float(self.ownship_role),
        }


def _wrap(a: np.ndarray) -> np.ndarray:
    w = np.pi - np.mod(np.pi - np.asarray(a, float), 2.0 * np.pi)
    return np.where(w <= -np.pi, w + 2.0 * np.pi, w)


def _check_inputs(p_own_n, v_own_n, p_intr_n, v_intr_n, wind_n) -> tuple[np.ndarray, ...]:
    """The inputs as arrays of the documented shapes; ValueError naming the argument otherwise."""
    out = []
    for name, x, shape in (
        ("p_own_n", p_own_n, (3,)),
        ("v_own_n", v_own_n, (3,)),
        ("p_intr_n", p_intr_n, (-1, 3)),
        ("v_intr_n", v_intr_n, (-1, 3)),
    ):
        a = np.asarray(x, float)
        if shape == (-1, 3):
            a = a.reshape(-1, 3) if a.size % 3 == 0 and a.ndim <= 2 and (a.ndim < 2 or a.shape[1] == 3) else None
        elif a.shape != shape:
            a = None
        if a is None:
            raise ValueError(f"{name} has shape {np.shape(x)}: expected {shape} (NED, SI units)")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} = {a.tolist()}: must be finite")
        out.append(a)
    if out[2].shape != out[3].shape:
        raise ValueError(f"p_intr_n has {len(out[2])} intruders and v_intr_n {len(out[3])}: they must match")
    w = None
    if wind_n is not None:
        w = np.asarray(wind_n, float)
        if w.shape != (3,) or not np.all(np.isfinite(w)):
            raise ValueError(f"wind_n = {w.tolist()}: expected 3 finite numbers (NED, m/s)")
    out.append(w)
    return tuple(out)


def _pick(values_delta: np.ndarray, ok: np.ndarray, sign: int, margin: int) -> int | None:
    """Index of the ``ok`` candidate with the smallest change of sign ``sign``, moved up to ``margin``
    grid steps away from the band edge while the candidates stay ``ok`` (to the middle of a narrow
    band); None if there is none."""
    sel = np.flatnonzero(ok & (values_delta * sign > 0))
    if sel.size == 0:
        return None
    order = np.flatnonzero(values_delta * sign > 0)
    order = order[np.argsort(values_delta[order] * sign, kind="stable")]  # this side, outward
    run_ok = ok[order]
    start = int(np.argmax(run_ok))  # the first ok one: the band edge
    end = start + (int(np.argmin(run_ok[start:])) if not run_ok[start:].all() else len(run_ok) - start)
    return int(order[start + min(margin, (end - start - 1) // 2)])


def _order(held: int, cost: dict[int, float], default: int) -> list[int]:
    """Sides (or senses) in the order to try: the held one first, then by cost, ties to ``default``."""
    sides = sorted(cost, key=lambda s: (s != held, cost[s], s != default))
    return [s for s in sides if np.isfinite(cost[s]) or s == held]


def resolve(
    t: float,
    p_own_n: np.ndarray,
    v_own_n: np.ndarray,
    p_intr_n: np.ndarray,
    v_intr_n: np.ndarray,
    perf: OwnshipPerformance,
    settings: ResolutionSettings,
    state: ResolutionState,
    wind_n: np.ndarray | None = None,
    track_ref: float | None = None,
    vz_ref: float | None = None,
    gs_ref: float | None = None,
    turn_rate_intr: np.ndarray | None = None,
    course_change_intr: np.ndarray | None = None,
) -> tuple[Resolution, ResolutionState]:
    """One sample of the resolution layer.

    Parameters
    ----------
    t : float
        Time, s (for the clear hold).
    p_own_n, v_own_n : numpy.ndarray, shape (3,)
        The ownship's position (m) and ground velocity (m/s), NED.
    p_intr_n, v_intr_n : numpy.ndarray, shape (I, 3)
        The intruders' positions (m) and ground velocities (m/s), NED.
    perf : OwnshipPerformance
    settings : ResolutionSettings
    state : ResolutionState
        From the previous sample (``ResolutionState()`` at the start); not modified.
    wind_n : numpy.ndarray, shape (3,), optional
        Wind, NED, m/s (None: calm air).
    track_ref, vz_ref, gs_ref : float, optional
        The mission's ground track (rad), NED vertical speed (m/s) and ground speed (m/s), which the
        guidance flies when clear of conflict; by default the present ones.
    turn_rate_intr, course_change_intr : numpy.ndarray, shape (I,), optional
        The intruders' track rates (rad/s, 0 for straight flight) and their course changes since first
        seen (rad), from :class:`fmu_src.mpc.tracks.TrafficTracks`; None: straight, never turned. Only the
        stand-on test uses them (:func:`_others_give_way`).

    Returns
    -------
    (Resolution, ResolutionState)
        The answer and the state for the next sample.

    Raises
    ------
    ValueError
        An input of the wrong shape or not finite (the message names it).
    """
    p_own_n, v_own_n, p_intr_n, v_intr_n, wind_n = _check_inputs(p_own_n, v_own_n, p_intr_n, v_intr_n, wind_n)
    cfg = settings.bands
    own = OwnshipNow.from_velocity(v_own_n, wind_n)
    bands = compute_bands(p_own_n, v_own_n, p_intr_n, v_intr_n, perf, cfg, wind_n, track_ref, vz_ref, gs_ref, False)
    trk, vsb, gsb = bands.track, bands.vertical_speed, bands.ground_speed
    chi_ref, vz_m, gs_m = float(trk.values[0]), float(vsb.values[0]), float(gsb.values[0])
    altitude = -float(p_own_n[2])

    # 2. Conflict on the mission's trajectory, per intruder.
    t_each = np.minimum(np.minimum(trk.t_lowc_each[0], vsb.t_lowc_each[0]), gsb.t_lowc_each[0])  # (I,)
    in_conflict = np.isfinite(t_each)
    conflict = bool(in_conflict.any())
    t_lowc = float(t_each.min()) if conflict else math.inf
    # Classified with the mission's velocity: our own resolution must not change the class.
    v_mission = np.array([gs_m * math.cos(chi_ref), gs_m * math.sin(chi_ref), vz_m])
    if conflict:
        classes = geometry_class(v_mission[None, :], v_intr_n, settings.rules)
        roles = role(classes)
    else:
        classes = roles = np.zeros(len(v_intr_n), int)
    critical = int(np.argmin(t_each)) if conflict else -1
    enc_class = int(classes[critical]) if conflict else int(EncounterClass.NO_CONFLICT)
    own_role = int(roles[critical]) if conflict else int(OwnshipRole.NONE)

    def answer(kind, new_state, chi, vz, gs, side=0, recovery=False, standing_on=False) -> tuple:
        wn, we = own.wind_ne
        ratio = min(max((we * math.cos(chi) - wn * math.sin(chi)) / max(own.airspeed, 1.0), -1.0), 1.0)
        heading = chi - math.asin(ratio)  # the wind triangle: into the cross wind
        air = _airspeed_for(own, chi, gs)
        if kind == ResolutionKind.VERTICAL:
            alt = altitude - vz * cfg.look_ahead
            alt = min(max(alt, perf.altitude_min), perf.altitude_max)
        else:
            alt = altitude
        res = Resolution(
            conflict=conflict,
            time_to_lowc=t_lowc,
            kind=ResolutionKind(kind),
            recovery=recovery,
            clear_of_conflict=not conflict and not new_state.active,
            track_ref=float(_wrap(chi)),
            heading_ref=float(_wrap(heading)),
            vz_ref=float(vz),
            altitude_ref=float(alt),
            gs_ref=float(gs),
            airspeed_ref=float(air),
            side=int(side),
            encounter_class=enc_class,
            ownship_role=own_role,
            standing_on=standing_on,
            critical_intruder=critical,
            bands=bands,
        )
        return res, new_state

    # The clear hold: the mission's trajectory free, with the edge margin around it, for clear_hold
    # seconds ends the resolution (just free is the band edge, where the next sample may differ).
    new = ResolutionState(**{f: getattr(state, f) for f in _STATE_FIELDS})
    if new.active:
        m = settings.edge_margin + 0.5
        clear = (
            not conflict
            and _free_around(trk, chi_ref, m * 2.0 * math.pi / cfg.n_tracks, True)
            and _free_around(vsb, vz_m, m * cfg.vs_step)
            and _free_around(gsb, gs_m, m * cfg.gs_step)
            and not _near_pass_ahead(p_own_n, v_own_n, p_intr_n, v_intr_n, settings)
        )
        if clear:
            if not new.clearing:
                new.clearing, new.clear_since = True, float(t)
            if float(t) - new.clear_since >= settings.clear_hold - 1e-9:
                return answer(ResolutionKind.NONE, ResolutionState(), chi_ref, vz_m, gs_m)
        else:
            new.clearing = False
    elif not conflict:
        return answer(ResolutionKind.NONE, new, chi_ref, vz_m, gs_m)

    # 3. Stand on while we have the right of way and the other still has time to give way, or gives way.
    conflicting_roles = set(roles[in_conflict].tolist())
    if conflict and not new.active and conflicting_roles == {int(OwnshipRole.STAND_ON)}:
        late = in_conflict & (t_each <= settings.stand_on_time)
        if not late.any() or _others_give_way(
            late, p_own_n, v_mission, p_intr_n, v_intr_n, classes, turn_rate_intr, course_change_intr, settings
        ):
            return answer(ResolutionKind.NONE, new, chi_ref, vz_m, gs_m, standing_on=True)
    # Head-on and overtaking: alter course to the right. Converging with the other on our right: pass
    # behind it (right when both would, since the default side is right).
    conflicting_classes = set(classes[in_conflict].tolist())
    must_right = bool(conflicting_classes & {int(EncounterClass.HEAD_ON), int(EncounterClass.OVERTAKING)})
    overtaken = int(EncounterClass.OVERTAKEN) in conflicting_classes
    behind_of = in_conflict & (classes == int(EncounterClass.CONVERGING_RIGHT))
    if behind_of.any():
        ahead = crosses_ahead(trk, p_intr_n[behind_of] - p_own_n, v_intr_n[behind_of], cfg.look_ahead)
        behind_ok = ~ahead.any(axis=1)
    else:
        behind_ok = True

    # 4. The choice.
    d_trk = _wrap(trk.values - chi_ref)
    trk_ok = trk.free & (np.abs(d_trk) <= settings.max_track_change + 1e-9)
    d_vs = vsb.values - vz_m
    d_gs = gsb.values - gs_m
    step = {
        ResolutionKind.HEADING: 2.0 * math.pi / cfg.n_tracks,
        ResolutionKind.VERTICAL: cfg.vs_step,
        ResolutionKind.SPEED: cfg.gs_step,
    }
    vertical_first = _crossing_our_level(p_own_n, v_own_n, p_intr_n, v_intr_n, critical, settings)
    away = _away_sense(p_own_n, p_intr_n, v_intr_n, critical)

    def try_kind(kind: int, rules_apply: bool, held_only: bool = False) -> tuple | None:
        """The candidate of ``kind`` (index, sense), or None; the one being flown while still free."""
        if kind == ResolutionKind.HEADING:
            delta, ok = d_trk, trk_ok & (behind_ok if rules_apply else True)
            senses = [1] if (rules_apply and must_right) else [1, -1]
            default = 1  # right, as the rules of the air do when in doubt
        elif kind == ResolutionKind.VERTICAL:
            delta, ok, default = -d_vs, vsb.free, away  # climbing is a negative NED speed
            senses = [1] if (rules_apply and overtaken) else [1, -1]  # overtaken: never dive out of its way
        else:
            delta, ok, senses, default = d_gs, gsb.free, [1, -1], -1  # slower first: it passes behind
        if not ok.any():
            return None
        held = new.sense if (new.active and new.kind == kind) else 0
        if held_only:
            senses = [held]
        if held in senses:
            # The reference being flown, while it is still free and on its side: no chasing the band edge.
            values = (trk, vsb, gsb)[kind - 1].values
            gap = np.abs(_wrap(values - new.value)) if kind == ResolutionKind.HEADING else np.abs(values - new.value)
            i = int(np.argmin(gap))
            if ok[i] and delta[i] * held > 0 and gap[i] <= 0.5 * step[kind] + 1e-9:
                return int(i), held
        cost = {sense: _best_cost(delta, ok, sense) for sense in senses}
        for sense in _order(held or default, cost, default):
            i = _pick(delta, ok, sense, settings.edge_margin)
            if i is not None:
                return int(i), sense
        return None

    order = [int(k) for k in settings.priority]
    if vertical_first and ResolutionKind.VERTICAL in order:
        order.remove(ResolutionKind.VERTICAL)
        order.insert(0, int(ResolutionKind.VERTICAL))
    if new.active and new.kind in order:  # hysteresis: the kind and sense being flown, while they last
        found = try_kind(new.kind, rules_apply=False, held_only=True)
        if found is not None:
            return _apply(answer, new, new.kind, *found, trk, vsb, gsb, chi_ref, vz_m, gs_m, recovery=False)
    if not conflict:  # the mission's trajectory is free (the clear hold runs): fly it
        return answer(ResolutionKind.NONE, new, chi_ref, vz_m, gs_m)
    relaxed = {
        int(ResolutionKind.HEADING): must_right or bool(behind_of.any()),
        int(ResolutionKind.VERTICAL): overtaken,
    }
    # A candidate that breaks a rule of the air: a left turn head-on or overtaking, a track ahead of a
    # converging intruder on our right, a descent when overtaken (every intruder in conflict at once).
    broken = (
        (must_right & (d_trk < 0.0)) | ~np.broadcast_to(behind_ok, d_trk.shape),
        overtaken & (d_vs > 0.0),
        np.zeros(d_gs.shape, bool),
    )
    held = (new.kind, new.sense) if state.active else (0, 0)
    for rules_apply in (True, False):
        if not rules_apply and int(in_conflict.sum()) >= 2:  # several at once: the rules before well clear
            bands = bands.with_recovery()
            trk, vsb, gsb = bands.track, bands.vertical_speed, bands.ground_speed
            found = _rule_keeping_recovery(bands, d_trk, d_vs, d_gs, settings, state, broken)
            if found is not None:
                new.active = True
                kind, i = found
                s = int(np.sign([d_trk, -d_vs, d_gs][kind - 1][i]))
                return _apply(answer, new, kind, i, s, trk, vsb, gsb, chi_ref, vz_m, gs_m, recovery=True)
        for kind in order:
            if not rules_apply and not relaxed.get(kind, False):
                continue  # the rules did not restrict this kind: nothing new without them
            found = try_kind(kind, rules_apply)
            if found is not None:
                new.active = True
                return _apply(answer, new, kind, *found, trk, vsb, gsb, chi_ref, vz_m, gs_m, recovery=False)
    new.active = True
    # Recovery: the same bands with the end of the violations and the NMACs.
    bands = bands.with_recovery()
    trk, vsb, gsb = bands.track, bands.vertical_speed, bands.ground_speed
    # The rules still pick among recoveries: a candidate that breaks one must regain well clear
    # recovery_hysteresis sooner to be taken.
    kind, i = _recovery_choice(trk, vsb, gsb, d_trk, d_vs, d_gs, settings, held, broken)
    s = int(np.sign([d_trk, -d_vs, d_gs][kind - 1][i]))
    return _apply(answer, new, kind, i, s, trk, vsb, gsb, chi_ref, vz_m, gs_m, recovery=True)


def _rule_keeping_recovery(
    bands: Bands, d_trk, d_vs, d_gs, settings: ResolutionSettings, state: ResolutionState, broken: tuple
) -> tuple[int, int] | None:
    """Several intruders in conflict, and no candidate keeps well clear under every rule of the air at once: the
    candidate, among those that keep every rule, that regains well clear soonest without an NMAC; None when each
    of them enters the NMAC volume (then :func:`resolve` relaxes the rules).

    The rules of all the intruders in conflict are combined (``broken``, one boolean array per kind: a left turn
    with a head-on or an overtaken aircraft among them, a track ahead of any one converging from our right, a
    descent with one overtaking us; a stand-on role restricts nothing), and they go before well clear: a track
    ahead of an aircraft we must give way to is taken only when every rule-keeping candidate ends in an NMAC.
    The choice is :func:`_recovery_choice` over the rule-keeping candidates alone; the reference being flown
    (``state``, when active: its kind, sense and value within half a grid step) is kept while it is one of them,
    without an NMAC, and regains well clear within :attr:`ResolutionSettings.recovery_hysteresis` of the choice,
    so that the reference does not follow the soonest regain from sample to sample. The MPC's keep-out stays
    the hard constraint whatever is chosen here.

    Parameters
    ----------
    bands : Bands
        With the recovery terms (:meth:`Bands.with_recovery`).
    d_trk, d_vs, d_gs : numpy.ndarray
        Each band's candidates less the mission's value (rad, m/s NED, m/s).
    settings : ResolutionSettings
    state : ResolutionState
        The previous sample's.
    broken : tuple of numpy.ndarray of bool

    Returns
    -------
    (kind, index) or None
    """
    cfg = settings.bands
    by_kind = {
        ResolutionKind.HEADING: (bands.track, ~broken[0] & (np.abs(d_trk) <= settings.max_track_change + 1e-9)),
        ResolutionKind.VERTICAL: (bands.vertical_speed, ~broken[1]),
        ResolutionKind.SPEED: (bands.ground_speed, ~broken[2]),
    }
    if not any((b.feasible & keep & ~b.nmac).any() for k, (b, keep) in by_kind.items() if k in settings.priority):
        return None
    trk, vsb, gsb = (dataclasses.replace(b, feasible=b.feasible & keep) for b, keep in by_kind.values())
    kept = tuple(np.zeros(len(b.values), bool) for b, _ in by_kind.values())
    held = (state.kind, state.sense) if state.active else (0, 0)
    kind, i = _recovery_choice(trk, vsb, gsb, d_trk, d_vs, d_gs, settings, held, kept)
    if not state.active or state.kind not in settings.priority:
        return kind, i
    k = ResolutionKind(state.kind)
    band = (trk, vsb, gsb)[k - 1]
    delta = (d_trk, -d_vs, d_gs)[k - 1]
    step = (2.0 * math.pi / cfg.n_tracks, cfg.vs_step, cfg.gs_step)[k - 1]
    gap = np.abs(_wrap(band.values - state.value)) if k == ResolutionKind.HEADING else np.abs(band.values - state.value)
    j = int(np.argmin(gap))
    t_best = float((trk, vsb, gsb)[kind - 1].t_regain[i])
    if (
        band.feasible[j]
        and not band.nmac[j]
        and delta[j] * state.sense > 0.0
        and gap[j] <= 0.5 * step + 1e-9
        and band.t_regain[j] <= t_best + settings.recovery_hysteresis
    ):
        return int(k), j
    return kind, i


def rules_allow_well_clear(
    p_own_n: np.ndarray,
    v_own_n: np.ndarray,
    p_intr_n: np.ndarray,
    v_intr_n: np.ndarray,
    perf: OwnshipPerformance,
    settings: ResolutionSettings,
    wind_n: np.ndarray | None = None,
    track_ref: float | None = None,
    vz_ref: float | None = None,
    gs_ref: float | None = None,
) -> bool:
    """False when two or more intruders are in conflict with the mission's trajectory and no candidate keeps well
    clear of all of them under all their rules of the air at once (the geometry in which :func:`resolve` puts the
    rules before well clear, :func:`_rule_keeping_recovery`); True otherwise.

    The question the suite asks at an aircraft's first sample of a conflict (no resolution in progress): there,
    a loss of well clear is the documented precedence (collision avoidance, then the rules, then well clear), not
    a failure. The arguments are those of :func:`resolve`.
    """
    res, _ = resolve(
        0.0, p_own_n, v_own_n, p_intr_n, v_intr_n, perf, settings, ResolutionState(), wind_n, track_ref, vz_ref, gs_ref
    )
    b = res.bands
    t_each = np.minimum(
        np.minimum(b.track.t_lowc_each[0], b.vertical_speed.t_lowc_each[0]), b.ground_speed.t_lowc_each[0]
    )
    return not (int(np.isfinite(t_each).sum()) >= 2 and res.recovery)


def _others_give_way(
    which, p_own_n, v_mission, p_intr_n, v_intr_n, classes, turn_rate_intr, course_change_intr, settings
) -> bool:
    """Every intruder of ``which`` (in conflict with us standing on, its straight line losing well clear within
    the stand-on time) gives way, judged on its manoeuvre rather than on its straight line:

    * turning (a non-zero track rate): its constant-rate turn, with our mission's velocity held
      (:func:`fmu_src.mpc.bands.lowc_turning`), keeps well clear for longer than the stand-on time (a give-way
      turn toward our tail closes the straight line of its present velocity faster);
    * not turning, but its course has changed by :data:`GAVE_WAY_COURSE_CHANGE` or more since it was first
      seen: its straight line passes on the side the rule asks (behind us for one converging from our left,
      on our right for an overtaker) and no closer than the NMAC radius (nearer, the collision-avoidance layer
      would need us too). A give-way aircraft at its band edge may pass just inside the well-clear volume of
      our mission line; it is its own layer's to correct, not ours.

    An intruder that has neither turned nor is turning has not given way.
    """
    n = len(p_intr_n)
    rate = np.zeros(n) if turn_rate_intr is None else np.asarray(turn_rate_intr, float).reshape(-1)
    change = np.zeros(n) if course_change_intr is None else np.asarray(course_change_intr, float).reshape(-1)
    for name, x in (("turn_rate_intr", rate), ("course_change_intr", change)):
        if x.shape != (n,) or not np.all(np.isfinite(x)):
            raise ValueError(f"{name} = {x.tolist()}: expected {n} finite numbers (rad/s, rad)")
    cfg = settings.bands
    chi = math.atan2(float(v_mission[1]), float(v_mission[0]))
    for i in np.flatnonzero(which):
        rel = p_intr_n[i] - p_own_n
        if rate[i] != 0.0:
            t = lowc_turning(rel[None], v_intr_n[i][None], rate[i : i + 1], v_mission, cfg)
            if not float(t[0]) > settings.stand_on_time:
                return False
            continue
        if not abs(float(change[i])) >= GAVE_WAY_COURSE_CHANGE:
            return False
        _, q = horizontal_cpa(rel, v_intr_n[i] - v_mission)
        qn, qe = float(q[0]), float(q[1])
        along, right = qn * math.cos(chi) + qe * math.sin(chi), -qn * math.sin(chi) + qe * math.cos(chi)
        side_ok = along < 0.0 if classes[i] == int(EncounterClass.CONVERGING_LEFT) else right > 0.0
        if not (side_ok and math.hypot(qn, qe) >= cfg.nmac.horizontal):
            return False
    return True


def _apply(answer, new, kind, i, s, trk, vsb, gsb, chi_ref, vz_m, gs_m, recovery: bool) -> tuple:
    """The answer for candidate ``i`` of ``kind`` on side or sense ``s``, and the state that holds it."""
    chi, vz, gs = chi_ref, vz_m, gs_m
    if kind == ResolutionKind.HEADING:
        chi = new.value = float(trk.values[i])
    elif kind == ResolutionKind.VERTICAL:
        vz = new.value = float(vsb.values[i])
    else:
        gs = new.value = float(gsb.values[i])
    new.kind, new.sense = int(kind), int(s)
    return answer(kind, new, chi, vz, gs, side=s if kind == ResolutionKind.HEADING else 0, recovery=recovery)


def _free_around(band: Band, ref: float, width: float, wrap: bool = False) -> bool:
    """Every feasible candidate within ``width`` of ``ref`` is free (the reference with a margin)."""
    d = np.abs(_wrap(band.values - ref)) if wrap else np.abs(band.values - ref)
    near = d <= width + 1e-9
    return bool((band.free | ~band.feasible)[near].all())


def _best_cost(delta: np.ndarray, ok: np.ndarray, sign: int) -> float:
    """Smallest change of sign ``sign`` among the ``ok`` candidates (inf if none)."""
    sel = ok & (delta * sign > 0)
    return float(np.abs(delta[sel]).min()) if sel.any() else math.inf


def _recovery_choice(
    trk: Band, vsb: Band, gsb: Band, d_trk, d_vs, d_gs, settings, held: tuple[int, int], broken: tuple
) -> tuple[int, int]:
    """The candidate of any kind that regains well clear soonest, without an NMAC if one exists.

    Leaving the kind and sense ``held`` costs :attr:`ResolutionSettings.recovery_hysteresis` seconds
    (noise alone must not flip the side), and so does a candidate that breaks a rule of the air
    (``broken``: one boolean array per kind, track, vertical speed, ground speed). Ties go to the smaller
    change, measured in grid steps, then to the kind earlier in the priority and the candidate earlier in its
    band. Regain times within :data:`RECOVERY_TIE` seconds of the soonest, and then changes within
    :data:`RECOVERY_TIE` grid steps of the smallest, are ties: candidates that regain well clear at the same
    moment (a vertical violation that ends alike for every track and speed) differ only in their last bits,
    which another summation order (the native build's) flips.
    """
    by_kind = {
        ResolutionKind.HEADING: (trk, d_trk, 2.0 * math.pi / settings.bands.n_tracks, broken[0]),
        ResolutionKind.VERTICAL: (vsb, d_vs, settings.bands.vs_step, broken[1]),
        ResolutionKind.SPEED: (gsb, d_gs, settings.bands.gs_step, broken[2]),
    }
    keys, refs = [], []
    for kind in settings.priority:
        band, delta, step, bad = by_kind[ResolutionKind(kind)]
        ok = band.feasible.copy()
        if kind == ResolutionKind.HEADING:
            ok &= np.abs(delta) <= settings.max_track_change + 1e-9
        idx = np.flatnonzero(ok)
        sense = np.sign(-delta[idx] if kind == ResolutionKind.VERTICAL else delta[idx])
        switch = (int(kind) != held[0]) | (sense != held[1]) if held[0] else np.zeros(idx.size, bool)
        t = band.t_regain[idx] + settings.recovery_hysteresis * (np.asarray(switch, float) + bad[idx])
        keys.append(np.stack([band.nmac[idx], t, np.abs(delta[idx]) / step]))
        refs.append(np.stack([np.full(idx.size, int(kind)), idx]))
    key, ref = np.concatenate(keys, axis=1), np.concatenate(refs, axis=1)
    if key.shape[1] == 0:  # nothing feasible at all: hold the mission's track
        return int(ResolutionKind.HEADING), 0
    sel = key[0] == key[0].min()  # without an NMAC, if any
    for row in (1, 2):  # the soonest regain, then the smallest change, each within the tie tolerance
        sel &= key[row] <= key[row][sel].min() + RECOVERY_TIE
    best = int(np.argmax(sel))  # the first of the ties: in the priority's order, then the band's
    return int(ref[0, best]), int(ref[1, best])


def _airspeed_for(own: OwnshipNow, chi: float, gs: float) -> float:
    """Airspeed that flies ground speed ``gs`` on track ``chi`` in the wind, m/s."""
    vx = gs * math.cos(chi) - float(own.wind_ne[0])
    vy = gs * math.sin(chi) - float(own.wind_ne[1])
    return math.hypot(vx, vy)


def _near_pass_ahead(p_own_n, v_own_n, p_intr_n, v_intr_n, settings: ResolutionSettings) -> bool:
    """An intruder still approaches for a near pass: closing horizontally, its closest point within
    the look-ahead, its miss distance within ``clear_miss_factor`` HMD* and its vertical separation
    there within ``clear_miss_factor`` ZTHR (straight lines at the present velocities).

    Such a pass keeps the resolution: the mission's trajectory may be free only because the other
    aircraft is resolving too, and it would turn back as well.
    """
    if not len(p_intr_n):
        return False
    s = p_intr_n - p_own_n
    v = v_intr_n - v_own_n
    vol, k = settings.bands.volume, settings.clear_miss_factor
    t = time_to_horizontal_cpa(s, v)
    closing = s[:, 0] * v[:, 0] + s[:, 1] * v[:, 1] < 0.0
    near = (horizontal_miss_distance(s, v) < k * vol.hmd) & (np.abs(s[:, 2] + t * v[:, 2]) < k * vol.z_thr)
    return bool((closing & near & (t <= settings.bands.look_ahead)).any())


def _crossing_our_level(p_own_n, v_own_n, p_intr_n, v_intr_n, critical: int, settings: ResolutionSettings) -> bool:
    """The critical intruder climbs or descends through our altitude within the look-ahead."""
    if critical < 0:
        return False
    dz = float(p_intr_n[critical, 2] - p_own_n[2])
    dvz = float(v_intr_n[critical, 2] - v_own_n[2])
    if abs(dvz) <= settings.crossing_rate:
        return False
    t_co = -dz / dvz
    return 0.0 <= t_co <= settings.bands.look_ahead


def _away_sense(p_own_n, p_intr_n, v_intr_n, critical: int) -> int:
    """The vertical sense that stays on our side of the intruder's vertical path: +1 climb, -1 descend.

    Climb when it is below us, descend when above; at co-altitude, away from its vertical motion
    (climb from a descending intruder); climb when level too.
    """
    if critical < 0:
        return 1
    dz = float(p_intr_n[critical, 2] - p_own_n[2])  # NED: positive, the intruder is below
    if abs(dz) > 1.0:
        return 1 if dz > 0 else -1
    return -1 if float(v_intr_n[critical, 2]) < 0.0 else 1


class ResolutionLayer:
    """The resolution layer with its state, for the controller.

    Parameters
    ----------
    perf : OwnshipPerformance
    settings : ResolutionSettings
    """

    def __init__(self, perf: OwnshipPerformance, settings: ResolutionSettings | None = None) -> None:
        self.perf = perf
        self.settings = ResolutionSettings() if settings is None else settings
        self.state = ResolutionState()

    def step(
        self,
        t: float,
        p_own_n: np.ndarray,
        v_own_n: np.ndarray,
        p_intr_n: np.ndarray,
        v_intr_n: np.ndarray,
        wind_n: np.ndarray | None = None,
        track_ref: float | None = None,
        vz_ref: float | None = None,
        gs_ref: float | None = None,
        turn_rate_intr: np.ndarray | None = None,
        course_change_intr: np.ndarray | None = None,
    ) -> Resolution:
        """One sample (:func:`resolve`); the state moves on."""
        res, self.state = resolve(
            t,
            p_own_n,
            v_own_n,
            p_intr_n,
            v_intr_n,
            self.perf,
            self.settings,
            self.state,
            wind_n,
            track_ref,
            vz_ref,
            gs_ref,
            turn_rate_intr,
            course_change_intr,
        )
        return res

    def reset(self) -> None:
        """Forget the resolution in progress."""
        self.state = ResolutionState()

    def get_state(self) -> list[float]:
        """Hidden state, JSON-serialisable."""
        return self.state.to_array().tolist()

    def set_state(self, s: list[float]) -> None:
        """Restore :meth:`get_state`."""
        self.state = ResolutionState.from_array(s)
