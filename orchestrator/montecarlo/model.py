"""The encounter model: its fields, their default distributions, and overrides from a TOML file.

The geometry is set at the closest point of approach (CPA) an unequipped ownship would have:
each participant is placed so that, flying straight at constant velocity, its horizontal CPA
with the ownship comes at the sampled time with the sampled horizontal and vertical miss
(:mod:`.construct`). The fields (angles in degrees in the file and the model, converted to
radians in the sample; every other quantity SI):

=========================  ==============================================================
field                      meaning
=========================  ==============================================================
``geometry_class``         head_on, crossing, overtaking (the ownship overtakes a slower
                           intruder), overtaken (a faster intruder overtakes the ownship),
                           vertical (an intruder climbs or descends through the ownship's
                           altitude), multi_intruder (2 or more intruders at once),
                           cooperative (2-4 UAVs that all avoid, all equipped or not),
                           static (towers on the ownship's path)
``bearing_deg.<class>``    the intruder's track relative to the ownship's, deg, positive to
                           the right (180: head-on), per pairwise class
``intruder_speed.<class>`` its airspeed, m/s, per pairwise class (the ground speed follows
                           from the wind triangle on its track)
``horizontal_miss``        signed horizontal miss distance at the CPA, m: positive when the
                           intruder passes to the right of the relative velocity; for a
                           tower, the distance from the ownship's path to its surface
``vertical_miss``          intruder altitude minus ownship altitude at the CPA, m
``time_to_cpa``            s from the start
``vertical_rate``          intruder climb rate, m/s (all pairwise classes but vertical)
``relative_altitude``      vertical class: intruder altitude minus ownship altitude at the
                           start, m; its vertical rate then follows from the vertical miss
``manoeuvre_probability``  chance that an intruder (not in the vertical class) turns before
                           the CPA; it is then an aircraft on waypoints, level, at an airspeed
                           clipped into the aircraft's speed band [52, 98] m/s
``manoeuvre_time_fraction`` the turn's time as a fraction of the time to CPA
``manoeuvre_turn_deg``     the turn, deg, positive to the right
``wind_speed``,            one steady wind for every aircraft, m/s, and the direction it
``wind_from_deg``          blows from, deg (0: from north)
``intruder_count``         multi_intruder: how many intruders (each of a pairwise class drawn
                           with the class weights)
``uav_count``              cooperative: how many UAVs, the ownship included (the others of
                           class head_on or crossing, at the ownship's cruise airspeed)
``obstacle_count``,        static: how many towers (vertical cylinders) and their radius, m
``obstacle_radius``
``tail_time``              s flown after the last CPA (a number, not a distribution)
=========================  ==============================================================

A model file overrides any of these; what it does not name keeps its default::

    time_to_cpa = { distribution = "uniform", low = 20.0, high = 30.0 }
    manoeuvre_probability = 0.0
    [bearing_deg]
    head_on = { distribution = "uniform", low = 170.0, high = 190.0 }
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from orchestrator.montecarlo.distributions import (
    Choice,
    Constant,
    Distribution,
    Integer,
    ModelError,
    Normal,
    Uniform,
    parse_distribution,
)

#: The geometry classes of a pairwise encounter (one intruder).
PAIRWISE_CLASSES = ("head_on", "crossing", "overtaking", "overtaken", "vertical")
#: Every geometry class.
GEOMETRY_CLASSES = (*PAIRWISE_CLASSES, "multi_intruder", "cooperative", "static")
#: The ownship: north from the origin at this altitude (m) and airspeed (m/s, the controller's default command).
OWNSHIP_ALTITUDE = 1000.0
OWNSHIP_SPEED = 75.0
#: A manoeuvring intruder is an aircraft: its airspeed is clipped into this band (m/s), inside the
#: controller's default speed band 50..100 m/s.
AIRCRAFT_SPEED_RANGE = (52.0, 98.0)
#: Ranges every value of a field must lie in (checked on the distribution's bounds).
RANGES: dict[str, tuple[float, float]] = {
    "bearing_deg": (-360.0, 360.0),
    "intruder_speed": (10.0, 300.0),
    "horizontal_miss": (-5000.0, 5000.0),
    "vertical_miss": (-2000.0, 2000.0),
    "time_to_cpa": (5.0, 600.0),
    "vertical_rate": (-50.0, 50.0),
    "relative_altitude": (-3000.0, 3000.0),
    "manoeuvre_probability": (0.0, 1.0),
    "manoeuvre_time_fraction": (0.0, 1.0),
    "manoeuvre_turn_deg": (-180.0, 180.0),
    "wind_speed": (0.0, 30.0),
    "wind_from_deg": (-360.0, 360.0),
    "intruder_count": (2, 7),
    "uav_count": (2, 8),
    "obstacle_count": (1, 16),
    "obstacle_radius": (1.0, 1000.0),
}
#: Range of ``tail_time``, s.
TAIL_RANGE = (1.0, 600.0)


def _per_class(**d: Distribution) -> dict[str, Distribution]:
    return dict(d)


@dataclass(frozen=True)
class EncounterModel:
    """The encounter model: one distribution per field (see the module docstring for the meanings)."""

    geometry_class: Choice = Choice(GEOMETRY_CLASSES, (0.15, 0.25, 0.10, 0.10, 0.15, 0.10, 0.10, 0.05))
    bearing_deg: dict[str, Distribution] = field(
        default_factory=lambda: _per_class(
            head_on=Uniform(165.0, 195.0),
            crossing=Uniform(20.0, 160.0, symmetric=True),
            overtaking=Uniform(-30.0, 30.0),
            overtaken=Uniform(-30.0, 30.0),
            vertical=Uniform(-180.0, 180.0),
        )
    )
    intruder_speed: dict[str, Distribution] = field(
        default_factory=lambda: _per_class(
            head_on=Uniform(50.0, 100.0),
            crossing=Uniform(50.0, 100.0),
            overtaking=Uniform(35.0, 55.0),
            overtaken=Uniform(95.0, 130.0),
            vertical=Uniform(50.0, 100.0),
        )
    )
    horizontal_miss: Distribution = Uniform(-500.0, 500.0)
    vertical_miss: Distribution = Uniform(-100.0, 100.0)
    time_to_cpa: Distribution = Uniform(30.0, 50.0)
    vertical_rate: Distribution = Normal(0.0, 1.5, -5.0, 5.0)
    relative_altitude: Distribution = Uniform(150.0, 400.0, symmetric=True)
    manoeuvre_probability: Distribution = Constant(0.1)
    manoeuvre_time_fraction: Distribution = Uniform(0.3, 0.9)
    manoeuvre_turn_deg: Distribution = Uniform(20.0, 90.0, symmetric=True)
    wind_speed: Distribution = Uniform(0.0, 15.0)
    wind_from_deg: Distribution = Uniform(0.0, 360.0)
    intruder_count: Distribution = Integer(2, 3)
    uav_count: Distribution = Integer(2, 4)
    obstacle_count: Distribution = Integer(1, 3)
    obstacle_radius: Distribution = Uniform(30.0, 100.0)
    tail_time: float = 10.0

    def to_toml(self) -> dict:
        """The whole model as a model-file table (every field, so it reloads to the same model)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, dict):
                out[f.name] = {k: d.to_toml() for k, d in v.items()}
            elif isinstance(v, float):
                out[f.name] = v
            else:
                out[f.name] = v.to_toml()
        return out


DEFAULT_MODEL = EncounterModel()


def parse_model(data: dict, source: str = "<memory>") -> EncounterModel:
    """The default model with the fields of ``data`` (a parsed model file) overridden.

    Raises
    ------
    ModelError
        An unknown field or class, or a distribution that :func:`parse_distribution` refuses;
        the message names the file and the field.
    """
    if not isinstance(data, dict):
        raise ModelError(f"{source}: a model file is a TOML table of fields")
    names = {f.name for f in fields(EncounterModel)}
    changes: dict[str, Any] = {}
    for key, value in data.items():
        where = f"{source}: field '{key}'"
        if key not in names:
            raise ModelError(f"{where}: unknown field; allowed: {sorted(names)}")
        if key == "tail_time":
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not (TAIL_RANGE[0] <= value <= TAIL_RANGE[1])
            ):
                raise ModelError(f"{where} = {value!r}: must be a number of seconds within {list(TAIL_RANGE)}")
            changes[key] = float(value)
        elif key == "geometry_class":
            changes[key] = parse_distribution(value, where, 0, 0, GEOMETRY_CLASSES)
        elif key in ("bearing_deg", "intruder_speed"):
            if not isinstance(value, dict):
                raise ModelError(
                    f"{where} = {value!r}: must be a table of distributions by class {list(PAIRWISE_CLASSES)}"
                )
            per = dict(getattr(DEFAULT_MODEL, key))
            for cls, d in value.items():
                if cls not in PAIRWISE_CLASSES:
                    raise ModelError(f"{source}: field '{key}.{cls}': unknown class; allowed: {list(PAIRWISE_CLASSES)}")
                per[cls] = parse_distribution(d, f"{source}: field '{key}.{cls}'", *RANGES[key])
            changes[key] = per
        else:
            dist = parse_distribution(value, where, *RANGES[key])
            if key == "manoeuvre_probability" and not isinstance(dist, Constant):
                raise ModelError(f"{where}: must be a number (the probability), not a distribution")
            if key.endswith("_count") and not isinstance(dist, Integer | Constant):
                raise ModelError(f"{where}: must be an integer distribution or a constant integer")
            if key.endswith("_count") and isinstance(dist, Constant) and dist.value_ != int(dist.value_):
                raise ModelError(f"{where} = {dist.value_!r}: must be an integer")
            changes[key] = dist
    return replace(DEFAULT_MODEL, **changes)


def load_model(path: str | Path | None) -> EncounterModel:
    """The default model, or the default model with the fields of a TOML file overridden.

    Raises
    ------
    ModelError
        Missing, unreadable or invalid file; the message names the file and the field.
    """
    if path is None:
        return DEFAULT_MODEL
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ModelError(f"{p}: no such model file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ModelError(f"{p}: cannot read the model file: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ModelError(f"{p}: not valid TOML: {exc}") from None
    return parse_model(data, str(p))
