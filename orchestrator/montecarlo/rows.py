"""One store row per encounter and run: the sampled parameters and the run's metrics as flat scalar columns.

The metrics are those of ``uavmpc run`` (:func:`orchestrator.metrics.run_metrics`):

* over every pair with an aircraft that avoids when equipped (:func:`orchestrator.metrics.encounter_metrics`,
  ``avoiding``: the ownship, a cooperating UAV; the same pairs in the unequipped run, where ``avoiding``
  is the declaration, so that the two runs are paired; a pair of two intruders, a manoeuvring one being an
  aircraft declared ``avoid = false``, is nobody's to resolve and is left out):
  ``min_separation`` (3-D, m), ``nmac``, ``loss_of_separation`` and ``loss_of_well_clear`` (any
  such pair; well clear is DO-365's, for the pairs of two moving participants), ``nmac_pairs``,
  ``los_pairs``, ``lowc_pairs``, ``time_well_clear_violated`` (the longest, s),
  ``min_tau_mod`` (s), ``min_horizontal_miss`` (m, over the moving pairs);
* ``worst_*``: every scalar of the pair with the smallest separation (its class as seen by
  the ownship, who gave way, the miss at the horizontal CPA, ...);
* ``own_*``: every scalar of the ownship's aircraft metrics (speed statistics, one level of
  nested statistics flattened as ``own_speed_cruise_mean``, solver statuses as JSON), and
  ``own_extra_path``: the path flown minus the progress along the northbound leg, m (0 for a
  straight flight at the end of the run; the avoidance's cost is its difference between the
  equipped and the unequipped run of the encounter), ``own_speed_dev_max``: the largest
  ``|airspeed - speed_cmd|`` after the start's transient (the speed band of
  :func:`orchestrator.flight_path.speed_band`, from ``SPEED_SKIP`` s on: the plant starts
  with its ground velocity along its heading, which in a wind is not the trimmed airspeed), m/s;
* ``pairs_json``: every pair's metrics, as JSON.

Sampled columns (``p0_*`` of the first participant, the others in ``sample_json``) are SI with
angles in radians, as :class:`~orchestrator.montecarlo.sampler.Participant`. The worker adds
``worker`` (``host:pid`` of the process that flew the run).
"""

from __future__ import annotations

import json
import math

import numpy as np

from orchestrator.montecarlo.construct import initial_geometry
from orchestrator.montecarlo.sampler import Encounter

#: The key of a row: encounter ``idx`` of ``seed``, flown with (1) or without (0) avoidance.
KEY = ("seed", "idx", "equipped")


def _scalar(v: object) -> bool:
    return v is None or isinstance(v, (bool, int, float, str))


def _clean(v: object) -> object:
    """A value for SQLite: bools stay bools (stored 0/1), non-finite floats become None."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, np.generic):
        return v.item()
    return v


def _json_default(v: object) -> object:
    """NumPy scalars (the metrics' flags and distances) as Python scalars."""
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"cannot write {type(v).__name__} as JSON")


def sample_columns(enc: Encounter) -> dict:
    """The sampled parameters: encounter fields, the first participant's (``p0_*``) and all as JSON."""
    p = enc.participants[0]
    out: dict = {
        "geometry_class": enc.geometry_class,
        "n_participants": len(enc.participants),
        "stop_time": enc.stop_time,
        "wind_speed": enc.wind_speed,
        "wind_from": enc.wind_from,
    }
    out.update({f"p0_{k}": v for k, v in enc.to_dict()["participants"][0].items()})
    try:
        rng, brg = initial_geometry(enc, p)
    except ValueError:  # no CPA: the run fails and says why
        rng = brg = None
    out["p0_initial_range"], out["p0_initial_bearing"] = rng, brg
    out["sample_json"] = json.dumps(enc.to_dict()["participants"])
    return out


def metric_columns(m: dict, own_p_n: np.ndarray, own: str = "own") -> dict:
    """The run's metrics as flat columns (see the module docstring).

    Parameters
    ----------
    m : dict
        :func:`orchestrator.metrics.run_metrics` of the run.
    own_p_n : numpy.ndarray, shape (n, 3)
        The ownship's positions, NED, m.
    own : str
        The ownship's name.
    """
    # Only the pairs an equipped aircraft is part of: two intruders that meet are the same in both runs.
    pairs = [p for p in m["pairs"] if p["avoiding"]]
    moving = [p for p in pairs if "time_well_clear_violated" in p]
    out: dict = {
        "min_separation": min((p["min_separation"] for p in pairs), default=None),
        "nmac": any(p["nmac"] for p in pairs),
        "loss_of_separation": any(p["loss_of_separation"] for p in pairs),
        "loss_of_well_clear": any(p["time_well_clear_violated"] > 0 for p in moving),
        "nmac_pairs": sum(p["nmac"] for p in pairs),
        "los_pairs": sum(p["loss_of_separation"] for p in pairs),
        "lowc_pairs": sum(p["time_well_clear_violated"] > 0 for p in moving),
        "time_well_clear_violated": max((p["time_well_clear_violated"] for p in moving), default=None),
        "min_tau_mod": min((p["min_tau_mod"] for p in moving if p["min_tau_mod"] is not None), default=None),
        "min_horizontal_miss": min((p["horizontal_miss_distance"] for p in moving), default=None),
        "wall_time": m["wall_time"],
        "real_time_factor": m["real_time_factor"],
    }
    worst = min(pairs, key=lambda p: p["min_separation"], default=None)
    for k, v in (worst or {}).items():
        out[f"worst_{k}"] = ",".join(v) if isinstance(v, list) else v
    a = m["aircraft"][own]
    for k, v in a.items():
        if _scalar(v):
            out[f"own_{k}"] = v
        elif isinstance(v, dict) and k == "status_counts":
            out["own_status_counts"] = json.dumps(v)
        elif isinstance(v, dict) and all(_scalar(x) for x in v.values()):
            out.update({f"own_{k}_{kk}": x for kk, x in v.items()})
    path = float(np.sum(np.linalg.norm(np.diff(own_p_n, axis=0), axis=1)))
    out["own_extra_path"] = path - float(own_p_n[-1, 0] - own_p_n[0, 0])
    dev = a.get("airspeed_max_dev_percent")
    out["own_speed_dev_max"] = None if dev is None else dev * a["speed_cmd"] / 100.0
    out["pairs_json"] = json.dumps(m["pairs"], default=_json_default)
    return {k: _clean(v) for k, v in out.items()}
