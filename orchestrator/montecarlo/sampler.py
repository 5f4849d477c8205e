"""The counter-based sampler: encounter ``i`` of seed ``s`` from its own random stream.

Encounter ``i`` of seed ``s`` takes its encounter-level fields (class, wind, counts) from
``numpy.random.default_rng([s, i])`` and participant ``j``'s fields from
``default_rng([s, i, j])``. Each stream gives one vector of uniforms, and each field has its
fixed position in it (:data:`ENCOUNTER_FIELDS`, :data:`PARTICIPANT_FIELDS`), mapped by the
field's inverse CDF (:mod:`.distributions`). So an encounter depends on nothing but
``(s, i)`` and the model: not on the order in which encounters are drawn, the worker, the
machine, or how many encounters come before it; and changing one field's distribution leaves
every other field's values as they were.

A participant whose draw has no closest point of approach (a horizontal relative velocity below
:data:`orchestrator.montecarlo.construct.MIN_RELATIVE_SPEED`, for example a vertical-class
intruder on the ownship's course at its speed) is drawn again from ``default_rng([s, i, j, r])``,
r = 1, 2, ... (at most :data:`MAX_REDRAWS`): the model is conditioned on a defined CPA, and every
other participant keeps its draw.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from orchestrator.montecarlo.model import (
    AIRCRAFT_SPEED_RANGE,
    OWNSHIP_SPEED,
    PAIRWISE_CLASSES,
    Choice,
    EncounterModel,
)

#: Position of each encounter-level field in the encounter's uniform vector.
ENCOUNTER_FIELDS = ("geometry_class", "wind_speed", "wind_from_deg", "intruder_count", "uav_count", "obstacle_count")
#: Position of each participant field in the participant's uniform vector.
PARTICIPANT_FIELDS = (
    "subclass",
    "bearing_deg",
    "intruder_speed",
    "horizontal_miss",
    "vertical_miss",
    "time_to_cpa",
    "vertical_rate",
    "relative_altitude",
    "manoeuvre",
    "manoeuvre_time_fraction",
    "manoeuvre_turn_deg",
    "obstacle_radius",
)
#: Most participants an encounter can have (model ranges of the counts).
MAX_PARTICIPANTS = 16
#: The largest seed and index (64-bit unsigned words of the seed sequence).
MAX_SEED = 2**63 - 1
#: Draws of a participant with no CPA (see the module docstring) before the last one is kept.
MAX_REDRAWS = 100


@dataclass(frozen=True)
class Participant:
    """One other participant of an encounter, relative to the ownship (SI, radians).

    Attributes
    ----------
    kind : {"intruder", "uav", "obstacle"}
        A non-cooperative intruder (a constant-velocity object, or an aircraft on waypoints that
        does not avoid when it manoeuvres), a cooperative UAV (avoids when equipped), a tower.
    subclass : str
        Its pairwise geometry class (``"static"`` for a tower).
    bearing : float
        Its track relative to the ownship's track, rad, positive to the right.
    speed : float
        Airspeed, m/s (0 for a tower).
    horizontal_miss, vertical_miss : float
        At the unequipped CPA, m (signed, see :mod:`.model`).
    time_to_cpa : float
        s.
    vertical_rate : float
        Climb rate, m/s.
    relative_altitude : float
        Its altitude minus the ownship's at t = 0, m.
    manoeuvre : bool
    manoeuvre_time : float
        s (0 without a manoeuvre).
    manoeuvre_turn : float
        rad, positive to the right (0 without a manoeuvre).
    radius : float
        m (a tower's; 0 otherwise).
    """

    kind: str
    subclass: str
    bearing: float
    speed: float
    horizontal_miss: float
    vertical_miss: float
    time_to_cpa: float
    vertical_rate: float
    relative_altitude: float
    manoeuvre: bool
    manoeuvre_time: float
    manoeuvre_turn: float
    radius: float


@dataclass(frozen=True)
class Encounter:
    """Encounter ``index`` of ``seed``: the class, the wind and the participants other than the ownship.

    Attributes
    ----------
    seed, index : int
    geometry_class : str
    wind_speed : float
        m/s.
    wind_from : float
        Direction the wind blows from, rad (0: from north).
    participants : tuple of Participant
    tail_time : float
        s flown after the last CPA.
    """

    seed: int
    index: int
    geometry_class: str
    wind_speed: float
    wind_from: float
    participants: tuple[Participant, ...]
    tail_time: float

    @property
    def stop_time(self) -> float:
        """The last CPA plus the tail, s, rounded up to a multiple of 0.1 s (the communication step)."""
        t = max(p.time_to_cpa for p in self.participants) + self.tail_time
        return math.ceil(round(t * 10.0, 6)) / 10.0

    def to_dict(self) -> dict:
        """JSON-ready."""
        return asdict(self)


def _uniforms(words: list[int], n: int) -> np.ndarray:
    """``n`` uniforms in [0, 1) from the stream of ``default_rng(words)``."""
    return np.random.default_rng(words).random(n)


def check_key(seed: int, index: int) -> None:
    """Seed and index are integers in [0, :data:`MAX_SEED`].

    Raises
    ------
    ValueError
    """
    for name, v in (("seed", seed), ("index", index)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= int(v) <= MAX_SEED:
            raise ValueError(f"{name} = {v!r}: must be an integer within [0, {MAX_SEED}]")


def _participant(model: EncounterModel, u: np.ndarray, kind: str, subclass: str) -> Participant:
    """A participant of the given kind and pairwise class from its uniforms."""
    f = {k: float(x) for k, x in zip(PARTICIPANT_FIELDS, u)}
    if kind == "obstacle":
        return Participant(
            kind, "static", 0.0, 0.0, float(model.horizontal_miss.value(f["horizontal_miss"])), 0.0,
            float(model.time_to_cpa.value(f["time_to_cpa"])), 0.0, 0.0, False, 0.0, 0.0,
            float(model.obstacle_radius.value(f["obstacle_radius"])),
        )  # fmt: skip
    bearing = math.radians(model.bearing_deg[subclass].value(f["bearing_deg"]))
    speed = OWNSHIP_SPEED if kind == "uav" else float(model.intruder_speed[subclass].value(f["intruder_speed"]))
    hmd = float(model.horizontal_miss.value(f["horizontal_miss"]))
    vmd = float(model.vertical_miss.value(f["vertical_miss"]))
    tc = float(model.time_to_cpa.value(f["time_to_cpa"]))
    manoeuvre = kind == "intruder" and subclass != "vertical"
    manoeuvre = manoeuvre and f["manoeuvre"] < model.manoeuvre_probability.value(0.0)
    if subclass == "vertical":
        rel0 = float(model.relative_altitude.value(f["relative_altitude"]))
        rate = (vmd - rel0) / tc
    elif manoeuvre or kind == "uav":
        rate = 0.0  # aircraft on waypoints fly level
        rel0 = vmd
    else:
        rate = float(model.vertical_rate.value(f["vertical_rate"]))
        rel0 = vmd - rate * tc
    if manoeuvre:
        speed = min(max(speed, AIRCRAFT_SPEED_RANGE[0]), AIRCRAFT_SPEED_RANGE[1])
        t_m = tc * float(model.manoeuvre_time_fraction.value(f["manoeuvre_time_fraction"]))
        turn = math.radians(model.manoeuvre_turn_deg.value(f["manoeuvre_turn_deg"]))
    else:
        t_m = turn = 0.0
    return Participant(kind, subclass, bearing, speed, hmd, vmd, tc, rate, rel0, manoeuvre, t_m, turn, 0.0)


def sample_encounter(model: EncounterModel, seed: int, index: int) -> Encounter:
    """Encounter ``index`` of ``seed`` (see the module docstring for the streams).

    Parameters
    ----------
    model : EncounterModel
    seed, index : int
        In [0, :data:`MAX_SEED`].

    Returns
    -------
    Encounter
    """
    check_key(seed, index)
    seed, index = int(seed), int(index)
    e = {k: float(x) for k, x in zip(ENCOUNTER_FIELDS, _uniforms([seed, index], len(ENCOUNTER_FIELDS)))}
    cls = model.geometry_class.value(e["geometry_class"])
    wind = float(model.wind_speed.value(e["wind_speed"]))
    wind_from = math.radians(model.wind_from_deg.value(e["wind_from_deg"]))
    g = model.geometry_class
    pairwise = Choice(
        tuple(c for c in PAIRWISE_CLASSES if c in g.options),
        tuple(w for c, w in zip(g.options, g.weights) if c in PAIRWISE_CLASSES),
    )
    if not pairwise.options or sum(pairwise.weights) <= 0:
        pairwise = Choice(PAIRWISE_CLASSES, (1.0,) * len(PAIRWISE_CLASSES))
    if cls in PAIRWISE_CLASSES:
        plan = [("intruder", cls)]
    elif cls == "multi_intruder":
        plan = [("intruder", None)] * int(model.intruder_count.value(e["intruder_count"]))
    elif cls == "cooperative":
        plan = [("uav", "coop")] * (int(model.uav_count.value(e["uav_count"])) - 1)
    else:
        plan = [("obstacle", "static")] * int(model.obstacle_count.value(e["obstacle_count"]))
    participants = []
    for j, (kind, sub) in enumerate(plan):
        u = _uniforms([seed, index, j], len(PARTICIPANT_FIELDS))
        if sub is None:
            sub = pairwise.value(u[0])
        elif sub == "coop":  # another UAV meets the ownship head-on or crossing, in proportion to those weights
            w = dict(zip(g.options, g.weights))
            hc = (w.get("head_on", 0.0), w.get("crossing", 0.0))
            sub = Choice(("head_on", "crossing"), hc if sum(hc) > 0 else (1.0, 1.0)).value(u[0])
        part = _participant(model, u, kind, sub)
        for r in range(1, MAX_REDRAWS + 1):
            if _has_cpa(Encounter(seed, index, cls, wind, wind_from, (), model.tail_time), part):
                break
            part = _participant(model, _uniforms([seed, index, j, r], len(PARTICIPANT_FIELDS)), kind, sub)
        participants.append(part)
    return Encounter(seed, index, cls, wind, wind_from, tuple(participants), model.tail_time)


def _has_cpa(enc: Encounter, p: Participant) -> bool:
    """The participant's horizontal velocity relative to the ownship defines a CPA (towers always do)."""
    from orchestrator.montecarlo.construct import MIN_RELATIVE_SPEED, ownship_velocity, participant_velocity

    if p.kind == "obstacle":
        return True
    try:
        u = (participant_velocity(enc, p) - ownship_velocity(enc))[:2]
    except ValueError:  # no ground speed in this wind: the construction says so, not the sampler
        return True
    return bool(np.hypot(*u) >= MIN_RELATIVE_SPEED)
