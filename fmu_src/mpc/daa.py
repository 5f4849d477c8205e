"""The remain-well-clear stage of a controller sample: traffic from the slots, the resolution, the references.

Between the guidance (the mission's heading and altitude commands) and the references of the
MPC, this stage hands the moving traffic of the obstacle slots to the resolution layer
(:mod:`fmu_src.mpc.resolution`, DO-365's well-clear volume and the rules of the air) and, while a
resolution is flown, replaces the mission's command of its kind: the heading (the track's heading
in the wind, held straight), the altitude (the vertical resolution's target) or the speed. The MPC
keeps the hard keep-out (:mod:`fmu_src.mpc.avoidance`) over its own horizon: the well-clear
objective never relaxes it.

Traffic is every sphere slot moving faster than :data:`TRAFFIC_SPEED_MIN` (aircraft and
intruders; a static balloon or a tower is an obstacle, kept out of but not "well clear" of).
A data problem in the layer (it raises ``ValueError`` on a non-finite input) never raises here:
the mission's commands are flown and a message says why.

The reported class and role (the FMU outputs ``encounter_class``, ``ownship_role``) are those of
the first sample of a conflict, held until it ends: the layer classifies with the mission's
velocity, and the guidance's line of sight back to the leg turns while the aircraft resolves, which
would otherwise relabel a head-on as converging halfway through the manoeuvre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fmu_src.mpc.avoidance import Obstacles
from fmu_src.mpc.bands import BandSettings
from fmu_src.mpc.encounter import EncounterClass, OwnshipRole
from fmu_src.mpc.resolution import (
    Resolution,
    ResolutionKind,
    ResolutionLayer,
    ResolutionSettings,
    performance_from_limits,
)
from fmu_src.mpc.settings import DaaSettings, Limits
from fmu_src.mpc.tracks import TrafficTracks
from fmu_src.mpc.well_clear import WellClearVolume

#: A sphere slot moving faster than this is traffic, m/s.
TRAFFIC_SPEED_MIN = 1.0


@dataclass
class DaaCommands:
    """The guidance's commands after the resolution, and what the stage reports (FMU outputs).

    Attributes
    ----------
    psi_cmd : float
        Heading to fly, rad.
    z_target : float
        Target down position, NED, m.
    speed : float or None
        Speed reference (airspeed in airspeed mode, else ground speed), m/s; None: the mission's.
    straight : bool
        A heading resolution is flown: the references hold ``psi_cmd`` (the mission's turns ahead
        are not followed).
    conflict : bool
    time_to_lowc : float
        s, capped at the look-ahead.
    kind : int
        :class:`fmu_src.mpc.resolution.ResolutionKind`.
    encounter_class, ownship_role : int
        :class:`fmu_src.mpc.encounter.EncounterClass` and :class:`~fmu_src.mpc.encounter.OwnshipRole`
        of the critical intruder.
    messages : list of str
    """

    psi_cmd: float
    z_target: float
    speed: float | None = None
    straight: bool = False
    conflict: bool = False
    time_to_lowc: float = 0.0
    kind: int = int(ResolutionKind.NONE)
    encounter_class: int = int(EncounterClass.NO_CONFLICT)
    ownship_role: int = int(OwnshipRole.NONE)
    messages: list[str] = field(default_factory=list)


def traffic(obs: Obstacles) -> np.ndarray:
    """Indices into ``obs`` of the moving traffic: sphere slots faster than :data:`TRAFFIC_SPEED_MIN`."""
    speed = np.linalg.norm(obs.v, axis=1) if obs.count else np.zeros(0)
    return np.flatnonzero(~obs.cylinder & (speed > TRAFFIC_SPEED_MIN))


class DaaStage:
    """The remain-well-clear stage (see the module's description).

    Parameters
    ----------
    settings : DaaSettings
    limits : Limits
        The envelope the resolution's manoeuvres must fit.
    speed_cmd : float
        The commanded speed, m/s.
    speed_air : bool
        The speed command is airspeed (``speed_mode`` 0), else ground speed.
    g : float
        Gravity, m/s^2.
    """

    def __init__(self, settings: DaaSettings, limits: Limits, speed_cmd: float, speed_air: bool, g: float) -> None:
        self.enabled = settings.enabled
        self.look_ahead = settings.look_ahead
        self.speed_air = speed_air
        volume = WellClearVolume(dmod=settings.dmod, hmd=settings.hmd, tau_mod=settings.tau_mod, z_thr=settings.z_thr)
        self.layer = ResolutionLayer(
            performance_from_limits(limits, speed_cmd, g),
            ResolutionSettings(bands=BandSettings(look_ahead=settings.look_ahead, volume=volume)),
        )
        self._held: tuple[int, int] | None = None  # (class, role) of the conflict in progress
        self.tracks = TrafficTracks()  # the traffic of the last sample, with its track rates

    def step(
        self,
        t: float,
        v_n: np.ndarray,
        psi: float,
        psi_cmd: float,
        z_target: float,
        p_n_z: float,
        obs: Obstacles,
        wind_n: np.ndarray | None,
    ) -> DaaCommands:
        """The commands of this sample.

        Parameters
        ----------
        t : float
            s.
        v_n : numpy.ndarray, shape (3,)
            Ground velocity, NED, m/s.
        psi : float
            Heading, rad.
        psi_cmd, z_target : float
            The guidance's heading (rad) and target down position (NED, m).
        p_n_z : float
            The aircraft's down position, NED, m (the slots' positions are relative to the aircraft).
        obs : Obstacles
            This sample's usable slots.
        wind_n : numpy.ndarray, shape (3,), or None
            NED, m/s.
        """
        out = DaaCommands(psi_cmd, z_target, time_to_lowc=self.look_ahead)
        if not self.enabled:
            return out
        idx = traffic(obs)
        if not idx.size:  # no traffic: no resolution, and no conflict whose class is held
            self.reset()
            return out
        # The mission's ground track: the commanded heading less the crab the aircraft flies now.
        chi = math.atan2(float(v_n[1]), float(v_n[0]))
        track_ref = psi_cmd - (psi - chi)
        p_own = np.array([0.0, 0.0, p_n_z])
        p_intr = obs.p[idx] + np.array([0.0, 0.0, p_n_z])
        # The same aircraft over the samples (the slot order is the host's), for their track rates and
        # course changes; kept only when the layer takes the sample (a non-finite input is its to name).
        tracks, rates, changes = self.tracks, None, None
        if np.isfinite(obs.p[idx]).all() and np.isfinite(obs.v[idx]).all() and np.isfinite(v_n).all():
            tracks = self.tracks.update(t, obs.p[idx], obs.v[idx], v_n)
            rates, changes = tracks.turn_rates(), tracks.course_changes()
        try:
            res = self.layer.step(
                t,
                p_own,
                v_n,
                p_intr,
                obs.v[idx],
                wind_n,
                track_ref=track_ref,
                turn_rate_intr=rates,
                course_change_intr=changes,
            )
        except ValueError as exc:  # a non-finite input: fly the mission, never raise in the FMU
            out.messages.append(f"t = {t:.3f} s: detect and avoid skipped this sample: {exc}")
            return out
        self.tracks = tracks
        return self._apply(res, out)

    def _apply(self, res: Resolution, out: DaaCommands) -> DaaCommands:
        """``out`` with the commands of the resolution ``res`` and its report."""
        out.conflict = res.conflict
        out.time_to_lowc = min(res.time_to_lowc, self.look_ahead)
        out.kind = int(res.kind)
        if not res.conflict:
            self._held = None
        elif self._held is None:
            self._held = (int(res.encounter_class), int(res.ownship_role))
        if self._held is not None:
            out.encounter_class, out.ownship_role = self._held
        if res.kind == ResolutionKind.HEADING:
            out.psi_cmd, out.straight = res.heading_ref, True
        elif res.kind == ResolutionKind.VERTICAL:
            out.z_target = -res.altitude_ref
        elif res.kind == ResolutionKind.SPEED:
            out.speed = res.airspeed_ref if self.speed_air else res.gs_ref
        return out

    def get_state(self) -> dict:
        """Hidden state (the resolution's hysteresis, the held class and role, the traffic tracks),
        JSON-serialisable."""
        return {
            "layer": self.layer.get_state(),
            "held": None if self._held is None else list(self._held),
            "tracks": self.tracks.get_state(),
        }

    def set_state(self, s: dict) -> None:
        """Restore :meth:`get_state`."""
        self.layer.set_state(s["layer"])
        held = s["held"]
        self._held = None if held is None else (int(EncounterClass(held[0])), int(OwnshipRole(held[1])))
        self.tracks.set_state(s["tracks"])

    def reset(self) -> None:
        """Forget the resolution in progress."""
        self.layer.reset()
        self._held = None
        self.tracks.reset()
