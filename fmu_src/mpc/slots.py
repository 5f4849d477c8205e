"""The obstacle-slot layout: the one definition of what the controller is told about traffic.

The controller FMU has :data:`MAX_OBSTACLES` slots. Each is one row of
:data:`SLOT_COLUMNS` (the FMU inputs ``obs<i>_<column>``): whether it is in use, its
kind, the centre (NED, m), the velocity (NED, m/s) and the radius (m, 0 for an aircraft).
The variable table, the avoidance stage, the master and the SSP export all import it.
"""

from __future__ import annotations

#: Number of obstacle slots of the controller FMU.
MAX_OBSTACLES = 8

#: Columns of one slot row, in order (FMU inputs ``obs<i>_<column>``).
SLOT_COLUMNS = ("active", "kind", "p_n_x", "p_n_y", "p_n_z", "v_n_x", "v_n_y", "v_n_z", "radius")
#: Number of columns of a slot row.
N_OBS_FIELDS = len(SLOT_COLUMNS)
#: Column indices: in-use flag, kind, first centre column, first velocity column, radius.
COL_ACTIVE, COL_KIND, COL_P, COL_V, COL_RADIUS = 0, 1, 2, 5, 8
#: The Real columns (2..8), whose values are checked against :data:`COLUMN_RANGES`.
REAL_COLUMNS = SLOT_COLUMNS[COL_P:]

#: Slot kinds (column ``kind``).
KIND_SPHERE, KIND_CYLINDER = 0, 1
#: What each kind means, as the model description states it.
OBSTACLE_KINDS = {
    KIND_SPHERE: "sphere or moving intruder (kept out of by a finite vertical cylinder)",
    KIND_CYLINDER: "vertical cylinder (infinite height)",
}

#: Accepted range of each Real column (the FMU inputs' min and max): positions in m,
#: velocities in m/s, radius in m. A slot with a value outside is ignored, with a message.
COLUMN_RANGES: dict[str, tuple[float, float]] = {
    "p_n_x": (-1e7, 1e7),
    "p_n_y": (-1e7, 1e7),
    "p_n_z": (-1e7, 1e7),
    "v_n_x": (-1e4, 1e4),
    "v_n_y": (-1e4, 1e4),
    "v_n_z": (-1e4, 1e4),
    "radius": (0.0, 1e7),
}


def slot_input_names(n_slots: int = MAX_OBSTACLES) -> tuple[str, ...]:
    """The FMU input names of the slots, slot-major: ``obs0_active, obs0_kind, ..., obs7_radius``."""
    return tuple(f"obs{i}_{c}" for i in range(n_slots) for c in SLOT_COLUMNS)
