"""DO-365 well-clear geometry of one ownship/intruder pair under straight-line extrapolation.

Every function takes the relative state of the intruder with respect to the ownship,

* ``s_n = p_intruder - p_own``, NED, m, shape ``(..., 3)``,
* ``v_n = v_intruder - v_own``, NED, m/s, shape ``(..., 3)`` (ground velocities; in a uniform
  wind the relative velocity over ground and through the air are the same vector),

and broadcasts over the leading axes. Every quantity here is unchanged when the roles are
swapped (``s_n, v_n -> -s_n, -v_n``), so it does not matter which aircraft is the ownship.

Definitions (DO-365, the "DAA well clear" (DWC) of the MOPS for UAS, as implemented by NASA's
DAIDALUS, class ``WCV_TAUMOD`` with the vertical test ``WCV_TCOA``; thresholds of DAIDALUS's
default configuration ``DaidalusParameters``: DTHR 4000 ft, ZTHR 450 ft, TTHR 35 s, TCOA 0 s):

* horizontal range ``r = |s_h|`` and its rate ``r_dot = s_h . v_h / r`` (negative while closing;
  DO-365 calls it the closure rate in ``tau_mod``);
* modified tau ``tau_mod = (DMOD^2 - r^2) / (r r_dot)`` while closing outside DMOD;
* the projected horizontal closest point of approach (CPA) at ``t_cpa = -s_h . v_h / |v_h|^2``
  (not before now) and the horizontal miss distance ``HMD = |s_h + t_cpa v_h|``;
* vertical separation ``|s_z|`` and the time to co-altitude ``t_coa = -s_z / v_z`` while the
  altitudes converge;
* the horizontal well-clear violation: ``r <= DMOD``, or closing with ``0 <= tau_mod <= TTHR``
  and ``HMD <= HMD*``; the vertical one: ``|s_z| <= ZTHR``, or converging with
  ``t_coa <= TCOA`` (DO-365 sets ``TCOA = 0`` for the DWC, so the vertical test is the
  altitude band alone); well clear is lost when both hold.

DAIDALUS tests the horizontal miss distance against DTHR, since the two thresholds are the
same 4000 ft in DO-365; here HMD* is its own field of :class:`WellClearVolume`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: One international foot, m.
FOOT = 0.3048


@dataclass(frozen=True)
class WellClearVolume:
    """Thresholds of a well-clear volume; the defaults are DO-365's DAA well clear (SI units).

    Attributes
    ----------
    dmod : float
        Horizontal distance threshold DMOD (DAIDALUS: DTHR), m; 4000 ft.
    hmd : float
        Horizontal miss distance threshold HMD*, m; 4000 ft.
    tau_mod : float
        Modified-tau threshold (DAIDALUS: TTHR), s.
    z_thr : float
        Vertical distance threshold ZTHR, m; 450 ft (137.16 m).
    t_coa : float
        Time-to-co-altitude threshold TCOA, s; 0 for the DAA well clear.
    """

    dmod: float = 4000.0 * FOOT
    hmd: float = 4000.0 * FOOT
    tau_mod: float = 35.0
    z_thr: float = 450.0 * FOOT
    t_coa: float = 0.0

    def __post_init__(self) -> None:
        for name in ("dmod", "hmd", "tau_mod", "z_thr", "t_coa"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0.0):
                raise ValueError(f"WellClearVolume.{name} = {value!r}: must be finite and >= 0")


@dataclass(frozen=True)
class NmacVolume:
    """The near-mid-air-collision volume: closer than both thresholds at once (SI units).

    Attributes
    ----------
    horizontal : float
        m; 500 ft (152.4 m).
    vertical : float
        m; 100 ft (30.48 m).
    """

    horizontal: float = 500.0 * FOOT
    vertical: float = 100.0 * FOOT

    def violated(self, s_n: np.ndarray) -> np.ndarray:
        """Whether a relative position lies inside the volume (strictly), shape ``(...)``.

        Parameters
        ----------
        s_n : numpy.ndarray, shape (..., 3)
            Relative position, NED, m.
        """
        s_n = np.asarray(s_n, float)
        return (horizontal_range(s_n) < self.horizontal) & (vertical_separation(s_n) < self.vertical)


#: DO-365's DAA well clear (DWC).
DO365_WELL_CLEAR = WellClearVolume()
#: The NMAC volume: 500 ft horizontally, 100 ft vertically.
NMAC = NmacVolume()


def _dot_h(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def horizontal_range(s_n: np.ndarray) -> np.ndarray:
    """Horizontal range ``r = |s_h|``, m, shape ``(...)``.

    Parameters
    ----------
    s_n : numpy.ndarray, shape (..., 3)
        Relative position, NED, m.
    """
    s_n = np.asarray(s_n, float)
    return np.hypot(s_n[..., 0], s_n[..., 1])


def horizontal_range_rate(s_n: np.ndarray, v_n: np.ndarray) -> np.ndarray:
    """Rate of the horizontal range ``r_dot = s_h . v_h / r``, m/s, shape ``(...)``.

    Negative while the aircraft close horizontally. At zero range the rate is undefined
    (the range has a corner there) and 0 is returned.

    Parameters
    ----------
    s_n : numpy.ndarray, shape (..., 3)
        Relative position, NED, m.
    v_n : numpy.ndarray, shape (..., 3)
        Relative velocity, NED, m/s.
    """
    s_n, v_n = np.broadcast_arrays(np.asarray(s_n, float), np.asarray(v_n, float))
    r = horizontal_range(s_n)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(r > 0.0, _dot_h(s_n, v_n) / np.where(r > 0.0, r, 1.0), 0.0)


def modified_tau(s_n: np.ndarray, v_n: np.ndarray, dmod: float = DO365_WELL_CLEAR.dmod) -> np.ndarray:
    """Modified tau ``tau_mod = (DMOD^2 - r^2) / (r r_dot)``, s, shape ``(...)``.

    Conventions where the formula does not apply: 0 inside or on DMOD (``r <= DMOD``: the
    horizontal test is then violated by range alone), and ``+inf`` outside DMOD when the
    range does not decrease (``r_dot >= 0``: no approach is predicted; DAIDALUS returns -1
    there, which its threshold test reads the same way).

    Parameters
    ----------
    s_n : numpy.ndarray, shape (..., 3)
        Relative position, NED, m.
    v_n : numpy.ndarray, shape (..., 3)
        Relative velocity, NED, m/s.
    dmod : float
        DMOD, m.
    """
    s_n, v_n = np.broadcast_arrays(np.asarray(s_n, float), np.asarray(v_n, float))
    r2 = _dot_h(s_n, s_n)
    sv = _dot_h(s_n, v_n)  # = r r_dot
    closing = sv < 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        tau = np.where(closing, (dmod * dmod - r2) / np.where(closing, sv, -1.0), np.inf)
    return np.where(r2 <= dmod * dmod, 0.0, tau)


def time_to_horizontal_cpa(s_n: np.ndarray, v_n: np.ndarray) -> np.ndarray:
    """Time to the horizontal closest point of approach, not before now, s, shape ``(...)``.

    ``t_cpa = max(0, -s_h . v_h / |v_h|^2)``; 0 when the aircraft diverge horizontally or
    have no horizontal relative velocity (the closest point is now).

    Parameters
    ----------
    s_n : numpy.ndarray, shape (..., 3)
        Relative position, NED, m.
    v_n : numpy.ndarray, shape (..., 3)
        Relative velocity, NED, m/s.
    """
    s_n, v_n = np.broadcast_arrays(np.asarray(s_n, float), np.asarray(v_n, float))
    v2 = _dot_h(v_n, v_n)
    moving = v2 > 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(moving, -_dot_h(s_n, v_n) / np.where(moving, v2, 1.0), 0.0)
    return np.maximum(t, 0.0)


def horizontal_miss_distance(s_n: np.ndarray, v_n: np.ndarray) -> np.ndarray:
    """Projected horizontal miss distance ``HMD = |s_h + t_cpa v_h|``, m, shape ``(...)``.

    With :func:`time_to_horizontal_cpa` (never in the past): the current range when the
    aircraft diverge horizontally.

    Parameters
    ----------
    s_n : numpy.ndarray, shape (..., 3)
        Relative position, NED, m.
    v_n : numpy.ndarray, shape (..., 3)
        Relative velocity, NED, m/s.
    """
    s_n, v_n = np.broadcast_arrays(np.asarray(s_n, float), np.asarray(v_n, float))
    t = time_to_horizontal_cpa(s_n, v_n)
    return np.hypot(s_n[..., 0] + t * v_n[..., 0], s_n[..., 1] + t * v_n[..., 1])


def vertical_separation(s_n: np.ndarray) -> np.ndarray:
    """Vertical separation ``|s_z|``, m, shape ``(...)``.

    Parameters
    ----------
    s_n : numpy.ndarray, shape (..., 3)
        Relative position, NED, m.
    """
    return np.abs(np.asarray(s_n, float)[..., 2])


def time_to_co_altitude(s_n: np.ndarray, v_n: np.ndarray) -> np.ndarray:
    """Time until the altitudes are equal, ``t_coa = -s_z / v_z``, s, shape ``(...)``.

    0 at co-altitude (``s_z = 0``); ``+inf`` when the altitudes do not converge
    (``s_z v_z >= 0`` with ``s_z != 0``: diverging, or a constant vertical separation).

    Parameters
    ----------
    s_n : numpy.ndarray, shape (..., 3)
        Relative position, NED, m.
    v_n : numpy.ndarray, shape (..., 3)
        Relative velocity, NED, m/s.
    """
    s_n, v_n = np.broadcast_arrays(np.asarray(s_n, float), np.asarray(v_n, float))
    sz, vz = s_n[..., 2], v_n[..., 2]
    converging = sz * vz < 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(converging, -sz / np.where(converging, vz, 1.0), np.inf)
    return np.where(sz == 0.0, 0.0, t)


def horizontal_violation(s_n: np.ndarray, v_n: np.ndarray, volume: WellClearVolume = DO365_WELL_CLEAR) -> np.ndarray:
    """DO-365's horizontal well-clear violation, shape ``(...)``.

    ``r <= DMOD``, or closing with ``tau_mod <= TTHR`` and ``HMD <= HMD*``.

    Parameters
    ----------
    s_n : numpy.ndarray, shape (..., 3)
        Relative position, NED, m.
    v_n : numpy.ndarray, shape (..., 3)
        Relative velocity, NED, m/s.
    volume : WellClearVolume
    """
    inside = horizontal_range(s_n) <= volume.dmod
    # tau_mod is finite only while closing (or inside DMOD, where it is 0).
    soon = modified_tau(s_n, v_n, volume.dmod) <= volume.tau_mod
    return inside | (soon & (horizontal_miss_distance(s_n, v_n) <= volume.hmd))


def vertical_violation(s_n: np.ndarray, v_n: np.ndarray, volume: WellClearVolume = DO365_WELL_CLEAR) -> np.ndarray:
    """DO-365's vertical well-clear violation, shape ``(...)``.

    ``|s_z| <= ZTHR``, or converging altitudes with ``t_coa <= TCOA``.

    Parameters
    ----------
    s_n : numpy.ndarray, shape (..., 3)
        Relative position, NED, m.
    v_n : numpy.ndarray, shape (..., 3)
        Relative velocity, NED, m/s.
    volume : WellClearVolume
    """
    return (vertical_separation(s_n) <= volume.z_thr) | (time_to_co_altitude(s_n, v_n) <= volume.t_coa)


def well_clear_violation(s_n: np.ndarray, v_n: np.ndarray, volume: WellClearVolume = DO365_WELL_CLEAR) -> np.ndarray:
    """Loss of well clear: the horizontal and the vertical violation at once, shape ``(...)``.

    Parameters
    ----------
    s_n : numpy.ndarray, shape (..., 3)
        Relative position, NED, m.
    v_n : numpy.ndarray, shape (..., 3)
        Relative velocity, NED, m/s.
    volume : WellClearVolume
    """
    return horizontal_violation(s_n, v_n, volume) & vertical_violation(s_n, v_n, volume)
