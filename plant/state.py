"""The single table of the 12-state / 6-input layout used everywhere.

Frames: world NED (x north, y east, z down; altitude = -z), body FRD.
Angles are Z-Y-X (yaw psi, pitch theta, roll phi) Euler angles in radians.

Everything else (dynamics, SDC model, FMU variable tables, master, plots) imports
the names, units and index slices from here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: Version of the state/input layout. Bump whenever the tables below change, so that
#: stored data (e.g. neural-network weights) trained on another layout is rejected.
LAYOUT_VERSION = 1


@dataclass(frozen=True)
class Signal:
    """One scalar signal of the layout.

    Attributes
    ----------
    name : str
        Identifier, also used as FMU variable name.
    unit : str
        SI unit symbol.
    description : str
        Human-readable meaning, with the frame.
    min, max : float
        Physically meaningful range (the FMU variables carry it).
    """

    name: str
    unit: str
    description: str
    min: float = -1e7
    max: float = 1e7


STATES: tuple[Signal, ...] = (
    Signal("p_n_x", "m", "position north of the origin, NED"),
    Signal("p_n_y", "m", "position east of the origin, NED"),
    Signal("p_n_z", "m", "position down from the origin, NED (altitude = -p_n_z)"),
    Signal("v_b_x", "m/s", "velocity w.r.t. ground, body x (forward), FRD", -1e3, 1e3),
    Signal("v_b_y", "m/s", "velocity w.r.t. ground, body y (right), FRD", -1e3, 1e3),
    Signal("v_b_z", "m/s", "velocity w.r.t. ground, body z (down), FRD", -1e3, 1e3),
    Signal("phi", "rad", "roll angle (Z-Y-X Euler)", -math.pi, math.pi),
    Signal("theta", "rad", "pitch angle (Z-Y-X Euler)", -math.pi / 2, math.pi / 2),
    Signal("psi", "rad", "yaw angle (heading, Z-Y-X Euler); outputs wrapped to (-pi, pi]", -2 * math.pi, 2 * math.pi),
    Signal("omega_b_x", "rad/s", "roll rate p, body FRD", -100.0, 100.0),
    Signal("omega_b_y", "rad/s", "pitch rate q, body FRD", -100.0, 100.0),
    Signal("omega_b_z", "rad/s", "yaw rate r, body FRD", -100.0, 100.0),
)

INPUTS: tuple[Signal, ...] = (
    Signal("F_b_x", "N", "applied force (thrust minus brake), body x, FRD; excludes gravity and drag"),
    Signal("F_b_y", "N", "applied side force, body y, FRD"),
    Signal("F_b_z", "N", "applied force (minus lift), body z, FRD"),
    Signal("M_b_x", "N.m", "applied rolling moment, body x, FRD"),
    Signal("M_b_y", "N.m", "applied pitching moment, body y, FRD"),
    Signal("M_b_z", "N.m", "applied yawing moment, body z, FRD"),
)

STATE_NAMES: tuple[str, ...] = tuple(s.name for s in STATES)
INPUT_NAMES: tuple[str, ...] = tuple(s.name for s in INPUTS)
N_X = len(STATES)
N_U = len(INPUTS)

# Index slices into the 12-state vector.
POS = slice(0, 3)  #: p_n, m
VEL = slice(3, 6)  #: v_b, m/s
EUL = slice(6, 9)  #: (phi, theta, psi), rad
RATE = slice(9, 12)  #: omega_b, rad/s
# Index slices into the 6-input vector.
FORCE = slice(0, 3)  #: F_b, N
MOMENT = slice(3, 6)  #: M_b, N m

I_PHI, I_THETA, I_PSI = 6, 7, 8
I_U, I_V, I_W = 3, 4, 5
I_ZD = 2
