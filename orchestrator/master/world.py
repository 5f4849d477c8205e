"""What the avoiding controllers see: every aircraft and object, and each controller's obstacle slots.

At each communication point :meth:`World.update` takes the aircraft positions and
velocities from the plant outputs and moves the intruders and obstacles along their
constant velocities; :meth:`World.slots` fills one controller's obstacle-slot inputs
(:data:`OBSTACLE_INPUTS`, laid out by :mod:`fmu_src.mpc.slots`) with its nearest
visible objects.
"""

from __future__ import annotations

import numpy as np

from fmu_src.mpc.slots import (
    COL_ACTIVE,
    COL_KIND,
    COL_P,
    COL_RADIUS,
    COL_V,
    KIND_CYLINDER,
    KIND_SPHERE,
    MAX_OBSTACLES,
    N_OBS_FIELDS,
    slot_input_names,
)
from orchestrator.scenario import Scenario

#: Controller inputs that carry the obstacle slots, slot-major, in the column order of
#: :func:`fmu_src.mpc.avoidance.parse_obstacles`.
OBSTACLE_INPUTS = slot_input_names()


class World:
    """Everything an avoiding controller may see, at one communication point.

    Parameters
    ----------
    scenario : Scenario
        Its aircraft come first (in order), then its objects (intruders and obstacles).

    Attributes
    ----------
    p, v : numpy.ndarray
        Shape (n_aircraft + n_objects, 3): positions (m) and velocities (m/s), NED.
    radius : numpy.ndarray
        Shape (n_aircraft + n_objects,): m, 0 for an aircraft.
    kind : numpy.ndarray
        Shape (n_aircraft + n_objects,): slot kind (``KIND_SPHERE`` for an aircraft).
    visible : list of numpy.ndarray
        Per aircraft, the indices of what it sees (its ``sees`` list, default everything but itself).
    moving : numpy.ndarray of bool
        Shape (n_aircraft + n_objects,): an aircraft or an intruder (traffic a sensor must detect),
        not a static obstacle.
    detection_range : numpy.ndarray
        Shape (n_aircraft,): each aircraft's detection range for traffic, m (inf: any range).
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.names = [a.name for a in scenario.aircraft] + [o.name for o in scenario.objects]
        n = len(self.names)
        self.p = np.zeros((n, 3))
        self.v = np.zeros((n, 3))
        self.radius = np.array([0.0] * len(scenario.aircraft) + [o.radius for o in scenario.objects])
        self.kind = np.array(
            [KIND_SPHERE] * len(scenario.aircraft)
            + [KIND_CYLINDER if o.kind == "cylinder" else KIND_SPHERE for o in scenario.objects]
        )
        self._obj_v = np.array([o.velocity_ned for o in scenario.objects], float).reshape(-1, 3)
        self._obj_p0 = np.array([o.position_ned for o in scenario.objects], float).reshape(-1, 3)
        n_ac = len(scenario.aircraft)
        # Who sees whom: by name, default everything but oneself.
        self.visible = []
        for i, ac in enumerate(scenario.aircraft):
            seen = [k for k in range(n) if k != i] if ac.sees is None else [self.names.index(nm) for nm in ac.sees]
            self.visible.append(np.array(seen, int))
        self.n_ac = n_ac
        self.moving = np.array([True] * n_ac + [o.role == "intruder" for o in scenario.objects], bool)
        self.detection_range = np.array([ac.detection_range for ac in scenario.aircraft], float)

    @property
    def object_positions(self) -> np.ndarray:
        """Positions of the intruders and obstacles, shape (n_objects, 3), NED, m (a view)."""
        return self.p[self.n_ac :]

    def update(self, t: float, plant_outputs: list[np.ndarray], p_idx: np.ndarray, v_idx: np.ndarray) -> None:
        """Positions and velocities of every aircraft and object at time ``t``.

        Parameters
        ----------
        t : float
            s.
        plant_outputs : list of numpy.ndarray
            The outputs of each aircraft's plant, in scenario order.
        p_idx, v_idx : numpy.ndarray
            Shape (3,): indices of the NED position and velocity among the plant outputs.
        """
        for i, y in enumerate(plant_outputs):
            self.p[i] = y[p_idx]
            self.v[i] = y[v_idx]
        self.p[self.n_ac :] = self._obj_p0 + t * self._obj_v
        self.v[self.n_ac :] = self._obj_v

    def slots(self, i: int) -> np.ndarray:
        """Obstacle-slot input values of aircraft ``i``: its nearest visible objects, flattened.

        The distance is to the object's surface, horizontal for a cylinder. Traffic (aircraft and
        intruders) beyond the aircraft's detection range (3-D, to the centre) is not seen. Returns
        shape (MAX_OBSTACLES * N_OBS_FIELDS,), in the order of :data:`OBSTACLE_INPUTS`; unused slots
        are zero.
        """
        seen = self.visible[i]
        if np.isfinite(self.detection_range[i]):
            far = np.linalg.norm(self.p[seen] - self.p[i], axis=1) > self.detection_range[i]
            seen = seen[~(far & self.moving[seen])]
        d = self.p[seen] - self.p[i]
        d[self.kind[seen] == KIND_CYLINDER, 2] = 0.0
        dist = np.linalg.norm(d, axis=1) - self.radius[seen]
        chosen = seen[np.argsort(dist)[:MAX_OBSTACLES]]
        out = np.zeros((MAX_OBSTACLES, N_OBS_FIELDS))
        m = len(chosen)
        out[:m, COL_ACTIVE] = 1.0
        out[:m, COL_KIND] = self.kind[chosen]
        out[:m, COL_P : COL_P + 3] = self.p[chosen]
        out[:m, COL_V : COL_V + 3] = self.v[chosen]
        out[:m, COL_RADIUS] = self.radius[chosen]
        return out.ravel()
