"""Keep-out constraints for obstacles, intruders and other aircraft.

Every active slot is kept out of by a vertical cylinder. A sphere slot (a moving intruder
or another aircraft, radius 0, or a round obstacle) of radius ``r`` has the keep-out
``|d_h| < r + c_h and |d_z| < r + c_v``, a finite cylinder with the horizontal clearance
``c_h`` (the safety distance plus the margin) and the vertical clearance ``c_v`` (the safety
height plus the margin), where ``d`` is the aircraft's position relative to the centre. A
cylinder slot (a tower, a no-fly column) has infinite height: ``|d_h| < r + c_h``. A finite
cylinder, not a sphere, because a sphere's horizontal radius shrinks with the vertical
offset: with 70-117 m of vertical separation a 150 m sphere let the horizontal miss fall
inside the 152.4 m NMAC radius.

The centres are predicted along the horizon at constant velocity. At every node ``j`` the
keep-out is linearised about the previous plan's position ``pbar_j``: the half-space of
the face the linearisation point is furthest outside of, in units of that face's
clearance (the side, or the top or bottom)::

    side:        n_ij' p_j >= n_ij' o_ij + r_i + c_h,  n_ij = [d_h / |d_h|, 0]
    top/bottom:  s z_j >= s o_z + r_i + c_v,           s = sign(d_z)

which is convex, exact for the plan itself, and the same as the earlier horizontal
normal at co-altitude. Near-symmetric encounters (the plan heading at the obstacle with a
lateral offset below ``band`` times the keep-out radius) are resolved by shifting the
linearisation point to the right of the track, so the aircraft passes the obstacle on
its left, as the rules of the air have both aircraft of a head-on encounter turn
right; the plan can then never stall on the centreline.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from fmu_src.mpc.settings import AvoidanceSettings
from fmu_src.mpc.slots import (
    COL_ACTIVE,
    COL_KIND,
    COL_P,
    COL_RADIUS,
    COL_V,
    COLUMN_RANGES,
    KIND_CYLINDER,
    KIND_SPHERE,
    MAX_OBSTACLES,
    N_OBS_FIELDS,
    REAL_COLUMNS,
)

if TYPE_CHECKING:
    from fmu_src.mpc.kernels import Kernels

#: Accepted ranges of the Real columns of a slot, in column order.
_COL_MIN = np.array([COLUMN_RANGES[c][0] for c in REAL_COLUMNS])
_COL_MAX = np.array([COLUMN_RANGES[c][1] for c in REAL_COLUMNS])
#: Turns column 2 of the position-attitude Jacobian, ``e_z x (R v) = [-v_e, v_n]``, read in reverse
#: row order, into the horizontal track ``[v_n, v_e]``.
_FLIP = np.array([1.0, -1.0])


@dataclass
class Obstacles:
    """The active obstacle slots, relative to the aircraft's horizontal position.

    Attributes
    ----------
    slot : numpy.ndarray, shape (K,)
        Slot index of each active obstacle.
    cylinder : numpy.ndarray of bool, shape (K,)
    p : numpy.ndarray, shape (K, 3)
        Centre, NED, m, relative to the aircraft.
    v : numpy.ndarray, shape (K, 3)
        Velocity, NED, m/s.
    radius : numpy.ndarray, shape (K,)
    """

    slot: np.ndarray
    cylinder: np.ndarray
    p: np.ndarray
    v: np.ndarray
    radius: np.ndarray

    @property
    def count(self) -> int:
        """Number of active obstacles."""
        return len(self.slot)

    def predict(self, tau: np.ndarray) -> np.ndarray:
        """Centres at the times ``tau`` (constant velocity), shape (len(tau), K, 3)."""
        return self.p[None, :, :] + tau[:, None, None] * self.v[None, :, :]


def parse_obstacles(raw: np.ndarray | None, p0_n: np.ndarray) -> tuple[Obstacles, list[str]]:
    """Active, finite slots of the raw input array.

    Parameters
    ----------
    raw : numpy.ndarray, shape (MAX_OBSTACLES, 9), optional
        Rows ``[active, kind, p_n (3), v_n (3), radius]``.
    p0_n : numpy.ndarray, shape (3,)
        Aircraft position, subtracted.

    Returns
    -------
    (Obstacles, list of str)
        The usable slots and a warning for every active slot with bad data (ignored).
    """
    msgs: list[str] = []
    if raw is None:
        e = np.zeros(0)
        return Obstacles(e.astype(int), e.astype(bool), np.zeros((0, 3)), np.zeros((0, 3)), e), msgs
    raw = np.asarray(raw, float).reshape(MAX_OBSTACLES, N_OBS_FIELDS)
    real = raw[:, COL_P:]
    active = raw[:, COL_ACTIVE] > 0.5
    kind = raw[:, COL_KIND]
    known_kind = (kind == KIND_SPHERE) | (kind == KIND_CYLINDER)  # NaN compares False, silently
    in_range = ((real >= _COL_MIN) & (real <= _COL_MAX)).all(axis=1)  # NaN fails too
    good = in_range & known_kind
    for i in np.flatnonzero(active & ~good):
        if not known_kind[i]:
            why = f"unknown kind {kind[i]!r} (allowed {KIND_SPHERE} or {KIND_CYLINDER})"
        else:
            c = int(np.flatnonzero(~((real[i] >= _COL_MIN) & (real[i] <= _COL_MAX)))[0])
            why = f"obs{i}_{REAL_COLUMNS[c]} = {real[i, c]!r} outside [{_COL_MIN[c]:g}, {_COL_MAX[c]:g}]"
        msgs.append(f"obstacle slot {i} ignored: {why}")
    idx = np.flatnonzero(active & good)
    rows = raw[idx]
    p_n, v_n = rows[:, COL_P : COL_P + 3] - p0_n, rows[:, COL_V : COL_V + 3]
    return Obstacles(idx, rows[:, COL_KIND] == KIND_CYLINDER, p_n, v_n, rows[:, COL_RADIUS]), msgs


def separation(p_plan: np.ndarray, obs: Obstacles, o_pred: np.ndarray) -> np.ndarray:
    """Distance from planned positions to each obstacle's surface.

    Parameters
    ----------
    p_plan : numpy.ndarray, shape (N, 3)
    o_pred : numpy.ndarray, shape (N, K, 3)
        Predicted centres at the same nodes.

    Returns
    -------
    numpy.ndarray, shape (N, K), m (negative inside).
    """
    d = p_plan[:, None, :] - o_pred
    if obs.cylinder.any():
        d[:, obs.cylinder, 2] = 0.0
    return np.sqrt((d * d).sum(axis=2)) - obs.radius[None, :]


def keepout_excess(
    d_n: np.ndarray, radius: np.ndarray, cylinder: np.ndarray, clear_h: float, clear_v: float
) -> np.ndarray:
    """How far outside each object's keep-out cylinder a relative position is, m (negative inside).

    Parameters
    ----------
    d_n : numpy.ndarray, shape (..., K, 3)
        Position relative to the objects' centres, NED, m.
    radius : numpy.ndarray, shape (K,)
        The objects' radii, m.
    cylinder : numpy.ndarray of bool, shape (K,)
        True for an infinite cylinder (no top).
    clear_h, clear_v : float
        Horizontal and vertical clearance beyond the radius, m.

    Returns
    -------
    numpy.ndarray, shape (..., K)
        ``max(|d_h| - (r + clear_h), |d_z| - (r + clear_v))``, the first term alone for an
        infinite cylinder: the distance outside the keep-out along the face it is nearest to
        leaving by (inside, the negative of the smaller depth).
    """
    d_n = np.asarray(d_n, float)
    h = np.sqrt(d_n[..., 0] ** 2 + d_n[..., 1] ** 2) - (radius + clear_h)
    v = np.where(cylinder, -np.inf, np.abs(d_n[..., 2]) - (radius + clear_v))
    return np.maximum(h, v)


def keepout_rows(
    p_lin: np.ndarray,
    track_n: np.ndarray,
    obs: Obstacles,
    o_pred: np.ndarray,
    clearance: float,
    clearance_v: float,
    band: float,
    kernels: Kernels | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Linearised keep-out half-spaces at every node.

    Parameters
    ----------
    p_lin : numpy.ndarray, shape (N, 3)
        Linearisation positions (previous plan), same frame as the obstacles.
    track_n : numpy.ndarray, shape (N, 2)
        Horizontal direction of travel at each node (need not be unit).
    obs : Obstacles
    o_pred : numpy.ndarray, shape (N, K, 3)
    clearance : float
        Horizontal clearance: safety distance plus margin, m.
    clearance_v : float
        Vertical clearance of a sphere slot's keep-out: safety height plus margin, m.
    band : float
        Right-of-way band as a fraction of the keep-out radius.
    kernels : fmu_src.mpc.kernels.Kernels, optional
        Compute the same rows in C.

    Returns
    -------
    normals : numpy.ndarray, shape (N, K, 3)
    lower : numpy.ndarray, shape (N, K)
        ``n' p >= lower``.
    """
    if kernels is not None:
        return kernels.keepout_rows(p_lin, track_n, obs.cylinder, obs.radius, o_pred, clearance, clearance_v, band)
    d = p_lin[:, None, :] - o_pred
    r_keep = obs.radius[None, :] + clearance  # (1, K)
    h_keep = obs.radius[None, :] + clearance_v
    # The face the linearisation point is furthest outside of, in units of its clearance (an
    # infinite cylinder has no top): the top or bottom only when strictly further out.
    d_h = np.sqrt(d[:, :, 0] ** 2 + d[:, :, 1] ** 2)
    top = (~obs.cylinder[None, :]) & (np.abs(d[:, :, 2]) * r_keep > d_h * h_keep)
    d[:, :, 2] = 0.0
    t = track_n / np.maximum(np.sqrt((track_n * track_n).sum(axis=1, keepdims=True)), 1e-9)
    right = np.empty_like(t)  # (N, 2)
    right[:, 0], right[:, 1] = -t[:, 1], t[:, 0]
    dx, dy = d[:, :, 0], d[:, :, 1]
    along = dx * t[:, 0:1] + dy * t[:, 1:2]
    lateral = dx * right[:, 0:1] + dy * right[:, 1:2]
    tie = (along < 0.0) & (np.abs(lateral) < band * r_keep)
    if tie.any():
        shift = np.where(tie, band * r_keep - lateral, 0.0)
        d[:, :, 0:2] += shift[:, :, None] * right[:, None, :]
    norm = np.sqrt((d * d).sum(axis=2, keepdims=True))
    degenerate = norm[..., 0] < 1e-6
    n = d / np.maximum(norm, 1e-9)
    if degenerate.any():
        n[degenerate] = np.concatenate(
            [np.broadcast_to(right[:, None, :], d.shape[:2] + (2,)), np.zeros(d.shape[:2] + (1,))], axis=2
        )[degenerate]
    lower = (n * o_pred).sum(axis=2) + r_keep
    if top.any():
        s = np.sign(p_lin[:, None, 2] - o_pred[:, :, 2])
        n[top] = 0.0
        n[..., 2][top] = s[top]
        lower[top] = (s * o_pred[:, :, 2] + h_keep)[top]
    return n, lower


@dataclass
class Encounter:
    """The obstacles of one sample, as the keep-out stage sees them.

    Attributes
    ----------
    obstacles : Obstacles
        Usable active slots, positions relative to the aircraft.
    centres : numpy.ndarray, shape (N, K, 3)
        Their centres predicted at nodes 1..N, m.
    messages : list of str
        One warning per active slot that was ignored.
    """

    obstacles: Obstacles
    centres: np.ndarray
    messages: list[str]


@dataclass
class SeparationReport:
    """How close the plan comes to the obstacles (FMU outputs).

    Attributes
    ----------
    min_separation : float
        Smallest predicted distance to an active slot's surface, m (1e9 without one).
    critical_slot : int
        Slot of that distance, -1 without one.
    avoidance_active : bool
        A keep-out cylinder is binding (within 1 m) or violated in the plan.
    """

    min_separation: float = 1e9
    critical_slot: int = -1
    avoidance_active: bool = False


class KeepoutStage:
    """The obstacle and keep-out stage of a controller sample.

    Reads the obstacle slots, predicts the obstacles over the grid, writes the linearised
    keep-out rows into the QP and reports the plan's separation.

    Parameters
    ----------
    settings : AvoidanceSettings
    tau : numpy.ndarray, shape (N,)
        Node times 1..N of the prediction grid, s.
    kernels : Kernels, optional
        Compute the rows in C.
    """

    def __init__(self, settings: AvoidanceSettings, tau: np.ndarray, kernels: Kernels | None = None) -> None:
        self.enabled = settings.enabled
        self.clearance = settings.clearance
        self.clearance_v = settings.clearance_vertical
        self.band = settings.right_of_way_band
        self.tau, self.kernels = tau, kernels
        N = len(tau)
        self._none = (np.zeros((N, MAX_OBSTACLES, 3)), np.full((N, MAX_OBSTACLES), -np.inf))

    def observe(self, raw: np.ndarray | None, p_n: np.ndarray) -> Encounter:
        """The usable slots of ``raw`` (MAX_OBSTACLES, 9) relative to the aircraft at ``p_n`` (NED, m)."""
        obs, msgs = parse_obstacles(raw, p_n)
        return Encounter(obs, obs.predict(self.tau), msgs)

    def rows(self, enc: Encounter, plan: np.ndarray, J_plan: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Keep-out rows of every slot along the linearisation plan (inactive rows without avoidance).

        Parameters
        ----------
        enc : Encounter
        plan : numpy.ndarray, shape (N + 1, 12)
            Linearisation plan, positions relative to the aircraft.
        J_plan : numpy.ndarray, shape (N + 1, 3, 3)
            Position-attitude Jacobians along it; column 2 is ``d(R v)/dpsi``, the track direction.

        Returns
        -------
        normals : numpy.ndarray, shape (N, MAX_OBSTACLES, 3)
        lower : numpy.ndarray, shape (N, MAX_OBSTACLES)
            ``-inf`` for an inactive row.
        """
        obs = enc.obstacles
        if not (self.enabled and obs.count):
            return self._none
        track = J_plan[1:, 1::-1, 2] * _FLIP
        n, lo = keepout_rows(
            plan[1:, 0:3], track, obs, enc.centres, self.clearance, self.clearance_v, self.band, self.kernels
        )
        normals, lower = self._none[0].copy(), self._none[1].copy()
        normals[:, obs.slot], lower[:, obs.slot] = n, lo
        return normals, lower

    def report(self, enc: Encounter, X: np.ndarray) -> SeparationReport:
        """Separation of the plan ``X`` (N + 1, 12; positions relative to the aircraft) from the obstacles."""
        obs = enc.obstacles
        if not obs.count:
            return SeparationReport()
        sep = separation(X[1:, 0:3], obs, enc.centres)
        j, k = np.unravel_index(np.argmin(sep), sep.shape)
        d = X[1:, None, 0:3] - enc.centres
        excess = keepout_excess(d, obs.radius, obs.cylinder, self.clearance, self.clearance_v)
        return SeparationReport(float(sep[j, k]), int(obs.slot[k]), bool(self.enabled and excess.min() <= 1.0))
