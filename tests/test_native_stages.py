"""The controller's stages in C (issue 15) held equal to the Python that defines them.

``fmu_src/export/native/{guidance,gate,protection,wind,daa}.c`` are compiled once per module into a
shared library (the compiler of :func:`fmu_src.mpc.kernels.find_c_compiler`, the native build's
flags but with visible symbols) and called with ctypes. Each function is compared with
:mod:`fmu_src.mpc.guidance`, :mod:`fmu_src.mpc.gate`, :mod:`fmu_src.mpc.protection`,
:mod:`fmu_src.mpc.wind` and :class:`fmu_src.mpc.daa.DaaStage` on seeded random inputs and on the
calls the Python controller made in
two real closed-loop flights (the library controller flying :class:`plant.integrators.RigidBodyPlant`):
a mission in wind with fly-by, tight, fly-over and last-waypoint turns, and the glitch fuzz of
``tests/glitch_fuzz.py`` with head-on intruders.

Tolerance: bit-identical (``==`` on every double, NaN equal to NaN, and equal message text)
everywhere but inside the plan check (``gate_plan_violation``), whose stacked matrix products numpy
hands to BLAS in an order of its own (measured: about two in three entries differ in the last bit
from a sequential sum); there the verdicts and messages are held equal, the residuals being compared only
through them. Bit-identity holds because the C does the operations of the Python in its order
(``-ffp-contract=off``), with CPython's correctly rounded ``math.hypot``, Python's float modulo and
``**`` (libm's ``pow``), numpy's pairwise sum of nine, and numpy's OpenBLAS order for ``R @ v``
(``matvec3_numpy``) reproduced.
"""

from __future__ import annotations

import ctypes
import dataclasses
import math
import re
import subprocess
from pathlib import Path

import glitch_fuzz as gf
import numpy as np
import pytest

from fmu_src.export.native_build import CFLAGS
from fmu_src.fmi.config import build_controller, controller_config
from fmu_src.mpc import controller as controller_mod
from fmu_src.mpc import daa as daa_mod
from fmu_src.mpc import gate as gate_mod
from fmu_src.mpc import guidance as guid_mod
from fmu_src.mpc import protection as prot_mod
from fmu_src.mpc import settings as settings_mod
from fmu_src.mpc import tracks as tracks_mod
from fmu_src.mpc import wind as wind_mod
from fmu_src.mpc.avoidance import Obstacles
from fmu_src.mpc.kernels import find_c_compiler
from plant.integrators import RigidBodyPlant
from plant.params import AirframeParams
from plant.state import N_X, STATES

NATIVE = Path(__file__).resolve().parent.parent / "fmu_src" / "export" / "native"
SOURCES = ("guidance.c", "gate.c", "protection.c", "wind.c", "rigid_body.c", "pyrepr.c", "daa.c")
HEADERS = ("guidance.h", "gate.h", "protection.h", "wind.h", "daa.h")
P = AirframeParams()
DP = ctypes.POINTER(ctypes.c_double)
MSG = 512
#: Bytes reserved for one C stage struct (WaypointGuidance is about 1.1 kB).
OPAQUE = 8192
GUID_STATE_LEN, GATE_STATE_LEN = 20, 36


class GuidanceConfig(ctypes.Structure):
    _fields_ = [
        (n, ctypes.c_double)
        for n in (
            "speed_cmd",
            "acceptance_radius",
            "los_distance",
            "bank_turn",
            "climb_angle_max",
            "g",
            "heading_gain",
            "altitude_gain",
            "bank_ref_max",
        )
    ]


class GuidTurn(ctypes.Structure):
    _fields_ = [
        ("angle", ctypes.c_double),
        ("radius", ctypes.c_double),
        ("anticipation", ctypes.c_double),
        ("fly_by", ctypes.c_int),
        ("passing_distance", ctypes.c_double),
    ]


class Airframe(ctypes.Structure):
    _fields_ = [
        *((n, ctypes.c_double) for n in ("mass", "J_xx", "J_yy", "J_zz", "g", "rho", "CdA_x", "CdA_y", "CdA_z")),
        ("u_min", ctypes.c_double * 6),
        ("u_max", ctypes.c_double * 6),
    ]


class EnvelopeLimits(ctypes.Structure):
    _fields_ = [
        (n, ctypes.c_double)
        for n in (
            "speed_min",
            "speed_max",
            "bank_max",
            "pitch_max",
            "climb_angle_max",
            "stall_speed",
            "stall_margin",
            "vs_climb_max",
            "vs_descent_max",
        )
    ]


class DaaConfig(ctypes.Structure):
    """daa.h DaaConfig."""

    _fields_ = [
        *((n, ctypes.c_double) for n in ("dmod", "hmd", "tau_mod", "z_thr", "t_coa", "nmac_horizontal")),
        *((n, ctypes.c_double) for n in ("nmac_vertical", "look_ahead", "vs_step", "gs_step", "piece_dt")),
        ("n_tracks", ctypes.c_int),
        *((n, ctypes.c_double) for n in ("bank", "climb_rate_max", "descent_rate_max", "vertical_accel")),
        *((n, ctypes.c_double) for n in ("speed_min", "speed_max", "accel", "latency", "altitude_min")),
        *((n, ctypes.c_double) for n in ("altitude_max", "g", "head_on_band", "overtaking_sector")),
        ("priority", ctypes.c_int * 3),
        ("n_priority", ctypes.c_int),
        *((n, ctypes.c_double) for n in ("max_track_change", "stand_on_time", "clear_hold")),
        ("edge_margin", ctypes.c_int),
        *((n, ctypes.c_double) for n in ("crossing_rate", "recovery_hysteresis", "clear_miss_factor")),
    ]


class DaaCommands(ctypes.Structure):
    """daa.h DaaCommands."""

    _fields_ = [
        ("psi_cmd", ctypes.c_double),
        ("z_target", ctypes.c_double),
        ("has_speed", ctypes.c_int),
        ("speed", ctypes.c_double),
        ("straight", ctypes.c_int),
        ("conflict", ctypes.c_int),
        ("time_to_lowc", ctypes.c_double),
        *((n, ctypes.c_int) for n in ("kind", "encounter_class", "ownship_role", "has_message")),
        ("message", ctypes.c_char * 1024),
    ]


def _ptr(a: np.ndarray):
    return a.ctypes.data_as(DP)


def _arr(x, n: int | None = None) -> np.ndarray:
    a = np.ascontiguousarray(np.asarray(x, float).ravel())
    assert n is None or a.size == n
    return a


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    """The stages compiled into one shared library, with the warnings as errors."""
    cc = find_c_compiler()
    if cc is None:
        pytest.skip("no C compiler (the native stages need C99 and libm)")
    return compile_stages(cc, tmp_path_factory.mktemp("native_stages") / "stages.so")


def compile_stages(cc: list[str], out: Path) -> ctypes.CDLL:
    """:data:`SOURCES` compiled with the native build's flags (symbols visible, warnings as errors) into
    ``out``, loaded, with the signatures of the functions these tests call (also used by
    ``benchmarks/native.py``)."""
    flags = [f for f in CFLAGS if f != "-fvisibility=hidden"]
    cmd = [*cc, *flags, "-Werror", "-pedantic", "-I.", "-o", str(out), *SOURCES, "-lm"]
    r = subprocess.run(cmd, cwd=NATIVE, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    L = ctypes.CDLL(str(out))
    c_int, c_double, c_char_p, c_void_p, size_t = (
        ctypes.c_int,
        ctypes.c_double,
        ctypes.c_char_p,
        ctypes.c_void_p,
        ctypes.c_size_t,
    )
    sig = {
        "wrap_angle": (c_double, [c_double]),
        "turn_radius": (c_double, [c_double] * 4),
        "turn_geometry": (None, [DP, DP, DP, c_int, c_double, ctypes.POINTER(GuidTurn)]),
        "mission_turns": (c_int, [DP, DP, ctypes.POINTER(c_int), c_int, c_double, ctypes.POINTER(GuidTurn)]),
        "rate_limited_response": (None, [c_double, DP, c_int, c_double, c_double, DP, DP]),
        "guidance_init": (
            c_int,
            [
                c_void_p,
                DP,
                c_int,
                ctypes.POINTER(GuidanceConfig),
                DP,
                c_double,
                ctypes.POINTER(c_int),
                c_char_p,
                size_t,
            ],
        ),
        "guidance_update": (None, [c_void_p, DP, DP]),
        "guidance_commands": (None, [c_void_p, DP, DP, c_double, DP, DP, DP]),
        "guidance_path_ahead": (c_int, [c_void_p, DP, DP, DP, c_int, DP, DP, DP]),
        "guidance_references": (None, [c_void_p, DP, c_double, c_double, DP, c_int, DP, DP, DP, DP]),
        "guidance_get_state": (None, [c_void_p, DP]),
        "guidance_set_state": (c_int, [c_void_p, DP, c_char_p, size_t]),
        "measurement_problem": (c_int, [DP, c_char_p, size_t]),
        "gate_init": (None, [c_void_p, ctypes.POINTER(Airframe), c_int]),
        "gate_reset": (None, [c_void_p]),
        "gate_check": (c_int, [c_void_p, c_double, DP, c_char_p, size_t]),
        "gate_plan_violation": (c_int, [c_void_p, DP, DP, DP, DP, DP, c_int, c_char_p, size_t]),
        "gate_get_state": (None, [c_void_p, DP]),
        "gate_set_state": (c_int, [c_void_p, DP, c_char_p, size_t]),
        "protection_name": (c_char_p, [c_int]),
        "envelope_bounds": (None, [ctypes.POINTER(EnvelopeLimits), c_int, DP, DP, DP]),
        "recovery_funnel": (None, [c_int, DP, DP, DP, DP]),
        "protection_init": (None, [c_void_p, ctypes.POINTER(Airframe), ctypes.POINTER(EnvelopeLimits), c_double]),
        "protection_command": (c_int, [c_void_p, DP, DP, DP, DP, DP, ctypes.POINTER(c_int)]),
        "body_wind": (None, [DP, c_int, DP, DP]),
        "wind_problem": (c_int, [DP, c_int, c_char_p, size_t]),
        "py_float_repr": (c_char_p, [c_double, c_char_p]),
        "daa_init": (None, [c_void_p, ctypes.POINTER(DaaConfig), c_int, c_int]),
        "daa_reset": (None, [c_void_p]),
        "daa_step": (
            None,
            [c_void_p, c_double, DP, c_double, c_double, c_double, c_double, c_int, DP, DP,
             ctypes.POINTER(c_int), DP, ctypes.POINTER(DaaCommands)],
        ),  # fmt: skip
        "daa_get_state": (None, [c_void_p, DP]),
        "daa_set_state": (c_int, [c_void_p, DP, c_char_p, size_t]),
    }
    for name, (res, args) in sig.items():
        f = getattr(L, name)
        f.restype, f.argtypes = res, args
    return L


# --- Python <-> C helpers -------------------------------------------------------------------------


def c_airframe(p: AirframeParams = P) -> Airframe:
    a = Airframe(*(getattr(p, n) for n in ("mass", "J_xx", "J_yy", "J_zz", "g", "rho", "CdA_x", "CdA_y", "CdA_z")))
    a.u_min[:] = p.u_min.tolist()
    a.u_max[:] = p.u_max.tolist()
    return a


def c_guid_cfg(c: guid_mod.GuidanceConfig) -> GuidanceConfig:
    return GuidanceConfig(*(getattr(c, f[0]) for f in GuidanceConfig._fields_))


def c_limits(lim: settings_mod.Limits) -> EnvelopeLimits:
    return EnvelopeLimits(*(getattr(lim, f[0]) for f in EnvelopeLimits._fields_))


def guidance_state_array(s: dict, n_wp: int) -> np.ndarray:
    """The Python guidance's get_state() in the C layout (guidance.h GUID_S_*)."""
    a = np.zeros(GUID_STATE_LEN)
    a[0] = s["index"]
    a[1:4], a[4:7] = s["start"], s["leg_start"]
    a[7], a[8], a[9] = float(s["complete"]), s["final_course"], s["final_z"]
    arc = s["arc"]
    if arc is not None:
        a[10] = 1.0
        a[11:13], a[13], a[14] = arc["centre"], arc["radius"], arc["direction"]
        a[15:17], a[17] = arc["exit"], arc["course_out"]
    a[18], a[19] = s["wind_speed"], n_wp
    return a


def gate_state_array(s: dict) -> np.ndarray:
    """The Python gate's get_state() in the C layout (gate.h GATE_S_*)."""
    a = np.zeros(GATE_STATE_LEN)
    if s["ref_x"] is not None:
        a[0], a[1:13] = 1.0, s["ref_x"]
    a[13:16], a[16], a[17], a[18] = s["ref_v_n"], s["ref_t"], float(s["trusted"]), s["held"]
    a[19], a[20], a[21] = s["turn"], s["last_w"], s["last_t"]
    if s["prev_x"] is not None:
        a[22], a[23:35] = 1.0, s["prev_x"]
    a[35] = s["prev_t"]
    return a


class CGuidance:
    """A WaypointGuidance in C, driven like the Python one."""

    def __init__(self, lib, wp, cfg, start, heading0, fly_over=None) -> None:
        self.lib = lib
        self.buf = (ctypes.c_double * (OPAQUE // 8))()
        self.wp = np.ascontiguousarray(np.asarray(wp, float).reshape(-1, 3))
        self.n = len(self.wp)
        fo = None if fly_over is None else (ctypes.c_int * max(self.n, 1))(*[int(bool(f)) for f in fly_over])
        msg = ctypes.create_string_buffer(MSG)
        rc = lib.guidance_init(
            self.buf, _ptr(self.wp), self.n, c_guid_cfg(cfg), _ptr(_arr(start, 3)), float(heading0), fo, msg, MSG
        )
        assert rc == 0, msg.value

    def update(self, p, wind=None) -> None:
        self.lib.guidance_update(self.buf, _ptr(_arr(p, 3)), None if wind is None else _ptr(_arr(wind, 3)))

    def commands(self, p, v, psi) -> tuple[float, float, float]:
        out = [ctypes.c_double() for _ in range(3)]
        self.lib.guidance_commands(self.buf, _ptr(_arr(p, 3)), _ptr(_arr(v, 3)), float(psi), *map(ctypes.byref, out))
        return tuple(o.value for o in out)

    def path_ahead(self, p, v, tau, wind=None) -> tuple[np.ndarray, np.ndarray, int]:
        tau = _arr(tau)
        hc, tr = np.empty(len(tau)), np.empty(len(tau))
        w = None if wind is None else _ptr(_arr(wind, 3))
        fast = self.lib.guidance_path_ahead(
            self.buf, _ptr(_arr(p, 3)), _ptr(_arr(v, 3)), _ptr(tau), len(tau), w, _ptr(hc), _ptr(tr)
        )
        return hc, tr, fast

    def references(self, x0, psi_cmd, z_t, tau, ahead=None, speed=None) -> np.ndarray:
        tau = _arr(tau)
        ref = np.empty((len(tau), N_X))
        hc = tr = None
        if ahead is not None:
            hc, tr = _arr(ahead.heading_change), _arr(ahead.turn_rate)
        self.lib.guidance_references(
            self.buf,
            _ptr(_arr(x0, N_X)),
            float(psi_cmd),
            float(z_t),
            _ptr(tau),
            len(tau),
            None if hc is None else _ptr(hc),
            None if tr is None else _ptr(tr),
            None if speed is None else ctypes.byref(ctypes.c_double(float(speed))),
            _ptr(ref),
        )
        return ref

    def state(self) -> np.ndarray:
        s = np.empty(GUID_STATE_LEN)
        self.lib.guidance_get_state(self.buf, _ptr(s))
        return s

    def set_state(self, s: np.ndarray) -> tuple[int, str]:
        msg = ctypes.create_string_buffer(MSG)
        rc = self.lib.guidance_set_state(self.buf, _ptr(_arr(s, GUID_STATE_LEN)), msg, MSG)
        return rc, msg.value.decode()


class CGate:
    """A MeasurementGate in C."""

    def __init__(self, lib, max_hold: int, airframe: AirframeParams = P) -> None:
        self.lib = lib
        self.buf = (ctypes.c_double * (OPAQUE // 8))()
        lib.gate_init(self.buf, c_airframe(airframe), max_hold)

    def check(self, t: float, x) -> tuple[str, str]:
        msg = ctypes.create_string_buffer(MSG)
        v = self.lib.gate_check(self.buf, float(t), _ptr(_arr(x, N_X)), msg, MSG)
        return ("accept", "reject", "jump")[v], msg.value.decode()

    def state(self) -> np.ndarray:
        s = np.empty(GATE_STATE_LEN)
        self.lib.gate_get_state(self.buf, _ptr(s))
        return s

    def set_state(self, s) -> tuple[int, str]:
        msg = ctypes.create_string_buffer(MSG)
        rc = self.lib.gate_set_state(self.buf, _ptr(_arr(s, GATE_STATE_LEN)), msg, MSG)
        return rc, msg.value.decode()


class CProtection:
    """An EnvelopeProtection in C."""

    def __init__(self, lib, airframe: AirframeParams, limits: settings_mod.Limits, Ts: float) -> None:
        self.lib = lib
        self.buf = (ctypes.c_double * (OPAQUE // 8))()
        lib.protection_init(self.buf, c_airframe(airframe), c_limits(limits), Ts)

    def command(self, x, u, wind, d_hat) -> tuple[np.ndarray, tuple[str, ...]]:
        out = np.empty(6)
        act = (ctypes.c_int * 4)()
        w = None if wind is None else _ptr(_arr(wind, 3))
        n = self.lib.protection_command(
            self.buf, _ptr(_arr(x, N_X)), _ptr(_arr(u, 6)), w, _ptr(_arr(d_hat, 6)), _ptr(out), act
        )
        return out, tuple(self.lib.protection_name(act[i]).decode() for i in range(n))


def c_measurement_problem(lib, x) -> str | None:
    msg = ctypes.create_string_buffer(MSG)
    return msg.value.decode() if lib.measurement_problem(_ptr(_arr(x, N_X)), msg, MSG) else None


def c_wind_problem(lib, w) -> str | None:
    msg = ctypes.create_string_buffer(MSG)
    w = _arr(w)
    return msg.value.decode() if lib.wind_problem(_ptr(w), len(w), msg, MSG) else None


def same_bits(a, b) -> bool:
    """Equal as doubles, NaN included (bit-identical but for the NaN payload and the zero sign)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return a.shape == b.shape and bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))


# --- constants and tables -------------------------------------------------------------------------


def _defines() -> dict[str, str]:
    out = {}
    for h in HEADERS:
        for m in re.finditer(r"^#define (\w+) (\S+)\s*$", (NATIVE / h).read_text(), re.M):
            out[m.group(1)] = m.group(2)
    return out


def test_constants_and_state_table_are_the_pythons(lib) -> None:
    """Every constant the C stages define equals the Python's (exact doubles), and so does the state table."""
    d = _defines()
    expected = {
        "GUID_MAX_WAYPOINTS": settings_mod.MAX_WAYPOINTS,
        "GUID_TURN_BANK_FRACTION": guid_mod.TURN_BANK_FRACTION,
        "GUID_FLYBY_MAX_TURN": guid_mod.FLYBY_MAX_TURN,
        "GUID_CRAB_MAX": guid_mod.CRAB_MAX,
        "GATE_N_X": N_X,
        "GATE_COS_THETA_MIN": gate_mod.COS_THETA_MIN,
        "GATE_HOLD_TIME": gate_mod.GATE_HOLD_TIME,
        "GATE_FLOOR_POSITION": gate_mod.FLOOR_POSITION,
        "GATE_FLOOR_VELOCITY": gate_mod.FLOOR_VELOCITY,
        "GATE_FLOOR_ATTITUDE": gate_mod.FLOOR_ATTITUDE,
        "GATE_FLOOR_RATE": gate_mod.FLOOR_RATE,
        "PROT_PLAN_MARGIN_AIRSPEED": prot_mod.PLAN_MARGIN[0],
        "PROT_PLAN_MARGIN_BANK": prot_mod.PLAN_MARGIN[1],
        "PROT_PLAN_MARGIN_PITCH": prot_mod.PLAN_MARGIN[2],
        "PROT_PLAN_MARGIN_VS": prot_mod.PLAN_MARGIN[3],
        "PROT_BRAKING_FRACTION": prot_mod.BRAKING_FRACTION,
        "PROT_MIN_PITCH_AUTHORITY": prot_mod.MIN_PITCH_AUTHORITY,
        "WIND_MAX": settings_mod.WIND_MAX,
        "WIND_SPEED_AIR": wind_mod.SPEED_AIR,
        "WIND_SPEED_GROUND": wind_mod.SPEED_GROUND,
    }
    for key in ("bank", "pitch", "vs", "airspeed"):
        expected[f"PROT_COMMAND_MARGIN_{key.upper()}"] = prot_mod.COMMAND_MARGIN[key]
        expected[f"PROT_RECOVER_BAND_{key.upper()}"] = prot_mod.RECOVER_BAND[key]
    for name, value in expected.items():
        assert name in d, f"{name} is not #defined in {HEADERS}"
        assert float(d[name]) == float(value), (name, d[name], value)
    names = (ctypes.c_char_p * N_X).in_dll(lib, "gate_state_names")
    units = (ctypes.c_char_p * N_X).in_dll(lib, "gate_state_units")
    lo = (ctypes.c_double * N_X).in_dll(lib, "gate_state_min")
    hi = (ctypes.c_double * N_X).in_dll(lib, "gate_state_max")
    for i, s in enumerate(STATES):
        assert (names[i].decode(), units[i].decode(), lo[i], hi[i]) == (s.name, s.unit, s.min, s.max)


def test_float_repr_and_wrap_angle(lib) -> None:
    """Python's float repr (in the messages) and wrap_angle, on random and edge values."""
    rng = np.random.default_rng(1)
    vals = np.concatenate(
        [
            rng.normal(size=2000) * 10.0 ** rng.uniform(-20, 20, 2000),
            [0.0, -0.0, 1e16, 1e15, 9999999999999998.0, 1e-4, 1e-5, 0.1, 75.0, 1e300, 5e-324, math.pi],
            [math.inf, -math.inf, math.nan],
        ]
    )
    buf = ctypes.create_string_buffer(40)
    for v in vals.tolist():
        assert lib.py_float_repr(v, buf).decode() == repr(v)
    angles = np.concatenate(
        [
            rng.uniform(-50, 50, 5000),
            [math.pi, -math.pi, 3 * math.pi, -3 * math.pi, 2 * math.pi, 0.0, -0.0, 1e-300, 1e6, -1e6],
            math.pi + np.arange(-5, 6) * 2e-16,
            -math.pi + np.arange(-5, 6) * 2e-16,
        ]
    )
    for a in angles.tolist():
        assert same_bits(lib.wrap_angle(a), guid_mod.wrap_angle(a)), a


# --- guidance ---------------------------------------------------------------------------------------


def _random_cfg(rng) -> guid_mod.GuidanceConfig:
    return guid_mod.GuidanceConfig(
        speed_cmd=float(rng.uniform(30, 120)),
        acceptance_radius=float(rng.uniform(20, 400)),
        los_distance=float(rng.uniform(100, 1500)),
        bank_turn=float(rng.uniform(0.2, 1.0)),
        climb_angle_max=float(rng.uniform(0.05, 0.3)),
        g=9.80665,
        heading_gain=float(rng.uniform(0.1, 1.0)),
        altitude_gain=float(rng.uniform(0.02, 0.2)),
        bank_ref_max=float(rng.uniform(1.0, 1.4)),
    )


def test_turn_geometry_mission_turns_and_responses(lib) -> None:
    """turn_radius, turn_geometry, mission_turns and rate_limited_response on random inputs: bit for bit."""
    rng = np.random.default_rng(2)
    for _ in range(300):
        m = int(rng.integers(0, 8))
        start = rng.normal(size=3) * 3000
        wp = rng.normal(size=(m, 3)) * 10.0 ** rng.uniform(1, 4)
        fo = rng.random(m) < 0.3
        radius = guid_mod.turn_radius(float(rng.uniform(30, 100)), float(rng.uniform(-30, 30)), 0.5, 9.81)
        assert lib.turn_radius(75.0, -12.0, 0.6, 9.81) == guid_mod.turn_radius(75.0, -12.0, 0.6, 9.81)
        py = guid_mod.mission_turns(start, wp, fo, radius)
        out = (GuidTurn * max(m, 1))()
        fo_c = (ctypes.c_int * max(m, 1))(*fo.astype(int).tolist())
        n = lib.mission_turns(_ptr(_arr(start[:2])), _ptr(np.ascontiguousarray(wp)), fo_c, m, radius, out)
        assert n == len(py)
        for t_py, t_c in zip(py, out[:n]):
            got = (t_c.angle, t_c.radius, t_c.anticipation, bool(t_c.fly_by), t_c.passing_distance)
            assert got == (t_py.angle, t_py.radius, t_py.anticipation, t_py.fly_by, t_py.passing_distance)
    tau = np.concatenate([[0.1], 0.1 + np.cumsum(rng.uniform(0.05, 2.0, 29))])
    y, yd = np.empty(30), np.empty(30)
    for _ in range(300):
        delta, gain, rate = (
            float(rng.normal() * 10 ** rng.uniform(-3, 3)),
            float(rng.uniform(0.01, 2)),
            float(rng.uniform(0.01, 20)),
        )
        lib.rate_limited_response(delta, _ptr(tau), 30, gain, rate, _ptr(y), _ptr(yd))
        with np.errstate(over="ignore"):  # numpy evaluates both branches of its where
            py_y, py_yd = guid_mod.rate_limited_response(delta, tau, gain, rate)
        assert same_bits(y, py_y) and same_bits(yd, py_yd)


class _Recorder:
    """Records the Python guidance's calls in a flight: the constructor's arguments, then every
    update, commands, path_ahead and references call with its arguments, result and state after."""

    def __init__(self, monkeypatch) -> None:
        self.inits: list[tuple] = []
        self.calls: list[tuple] = []
        cls = guid_mod.WaypointGuidance
        rec = self
        orig = {n: getattr(cls, n) for n in ("__init__", "update", "commands", "path_ahead", "references")}

        def init(self, waypoints_n, cfg, start_n, heading0, fly_over=None):
            orig["__init__"](self, waypoints_n, cfg, start_n, heading0, fly_over)
            rec.inits.append((self, np.array(waypoints_n, float), cfg, np.array(start_n, float), heading0, fly_over))

        def wrap(name):
            def f(self, *args):
                out = orig[name](self, *args)
                copies = tuple(np.array(a, float) if isinstance(a, np.ndarray) else a for a in args)
                kept = out  # the caller edits the references it gets: keep a copy
                if isinstance(out, np.ndarray):
                    kept = out.copy()
                elif isinstance(out, guid_mod.PathAhead):
                    kept = guid_mod.PathAhead(out.heading_change.copy(), out.turn_rate.copy())
                rec.calls.append((self, name, copies, kept, guidance_state_array(self.get_state(), len(self.wp))))
                return out

            return f

        monkeypatch.setattr(cls, "__init__", init)
        for n in ("update", "commands", "path_ahead", "references"):
            monkeypatch.setattr(cls, n, wrap(n))


def _replay_guidance(lib, rec: _Recorder) -> dict[str, int]:
    """Drive a C guidance with the recorded calls; every result and every state after a call equal."""
    c_of = {}
    counts = {"update": 0, "commands": 0, "path_ahead": 0, "fast": 0, "references": 0, "arc": 0, "switch": 0}
    for g, wp, cfg, start, heading0, fly_over in rec.inits:
        c_of[id(g)] = CGuidance(lib, wp, cfg, start, heading0, fly_over)
    last_index = {}
    for g, name, args, out, state_after in rec.calls:
        c = c_of[id(g)]
        counts[name] += 1
        if name == "update":
            c.update(*args)
        elif name == "commands":
            assert c.commands(*args) == out
        elif name == "path_ahead":
            hc, tr, fast = c.path_ahead(*args)
            assert same_bits(hc, out.heading_change) and same_bits(tr, out.turn_rate)
            counts["fast"] += fast
        else:
            assert same_bits(c.references(*args), out)
        s = c.state()
        assert same_bits(s, state_after), (name, s, state_after)
        counts["arc"] += int(s[10] == 1.0)
        if name == "update" and last_index.get(id(g), 0) != s[0]:
            counts["switch"] += 1
        last_index[id(g)] = s[0]
    return counts


def _mission_params(wps, fly_over) -> dict:
    v: dict = {"wp_count": len(wps)}
    for i, (n, e, d) in enumerate(wps):
        v[f"wp{i:02d}_n_x"], v[f"wp{i:02d}_n_y"], v[f"wp{i:02d}_n_z"] = n, e, d
        v[f"wp{i:02d}_fly_over"] = int(fly_over[i])
    return v


def test_guidance_over_a_closed_loop_mission_in_wind(lib, monkeypatch) -> None:
    """The library controller flies a mission in a 15 m/s wind through the Python plant; the C guidance,
    fed the same calls, gives the same commands, path ahead, references and state at every sample:
    fly-by arcs, tight turns on short legs, a fly-over waypoint, a descent and a climb, and the last
    waypoint with the course held after it."""
    rec = _Recorder(monkeypatch)
    wps = [
        (800.0, 0.0, -1000.0),
        (800.0, 1200.0, -1000.0),  # 90 degrees on legs shorter than the anticipation: a tighter arc
        (1100.0, 1500.0, -1030.0),  # a short leg, and a descent
        (1200.0, 2200.0, -1030.0),  # fly-over
        (700.0, 2600.0, -1000.0),  # the last, and a climb
    ]
    fly_over = [False, False, False, True, False]
    wind = np.array([9.0, -12.0, 0.0])
    ctrl = build_controller(_mission_params(wps, fly_over))
    x0 = np.zeros(N_X)
    x0[2], x0[3] = -1000.0, 75.0
    plant = RigidBodyPlant(P, x0, wind_n=wind)
    obs = np.zeros((8, 9))
    steps, done = 0, None
    while steps < 900 and (done is None or steps < done + 30):  # 3 s on the last course after the mission
        r = ctrl.step(steps * 0.1, plant.x, obs, wind)
        plant.step(r.u, 0.1)
        assert r.status == 0
        steps += 1
        if done is None and ctrl.guidance.complete:
            done = steps
    assert ctrl.guidance.complete  # the whole mission was flown
    counts = _replay_guidance(lib, rec)
    assert counts["update"] == steps and counts["references"] == steps
    assert counts["switch"] == len(wps)  # every waypoint sequenced, each on its own sample
    assert counts["arc"] > 100  # samples flown on a fly-by arc
    assert 0 < counts["fast"] < counts["path_ahead"]  # both the straight fast path and turns ahead


def _kinematic_flight(g, rng, steps: int, wind) -> None:
    """A point mass at the commanded airspeed in the wind, turning towards the guidance's heading command
    by at most 0.15 rad and climbing by at most 3 m per 1 s step."""
    p = np.array(g.start, float)
    psi = float(rng.uniform(-math.pi, math.pi))
    V = g.cfg.speed_cmd
    tau = np.concatenate([[0.1], 0.1 + np.cumsum(np.geomspace(0.1, 2.5, 29))])
    for _ in range(steps):
        v_n = np.array([V * math.cos(psi), V * math.sin(psi), 0.0]) + (0 if wind is None else wind)
        g.update(p, wind)
        psi_cmd, z_t, _ = g.commands(p, v_n, psi)
        ahead = g.path_ahead(p, v_n, tau, wind)
        x0 = np.zeros(N_X)
        x0[2], x0[3], x0[8] = p[2], V, psi
        g.references(x0, psi_cmd, z_t - p[2], tau, ahead)
        psi += max(-0.15, min(0.15, float(guid_mod.wrap_angle(psi_cmd - psi))))
        p = p + 1.0 * v_n
        p[2] += max(-3.0, min(3.0, z_t - p[2]))


def test_guidance_on_random_missions(lib, monkeypatch) -> None:
    """30 random missions (random legs from 50 m to 8 km, fly-over flags, winds, settings) flown by a
    point mass under the guidance, with and without wind: the C guidance equal at every call, through
    fly-by arcs, turns over 120 degrees, fly-overs, and waypoints reached far off the leg (flown to
    directly until the aircraft is back near the leg)."""
    rec = _Recorder(monkeypatch)
    arcs = {"entered": 0, "direct": 0}  # the fly-by turns started on the arc, and the samples flown direct-to
    orig_start_arc = guid_mod.WaypointGuidance._start_arc
    orig_direct_to = guid_mod.WaypointGuidance.direct_to

    def start_arc(self, i, t, e_line):
        orig_start_arc(self, i, t, e_line)
        arcs["entered"] += self.arc is not None

    def direct_to(self, p_n):
        out = orig_direct_to(self, p_n)
        arcs["direct"] += out
        return out

    monkeypatch.setattr(guid_mod.WaypointGuidance, "_start_arc", start_arc)
    monkeypatch.setattr(guid_mod.WaypointGuidance, "direct_to", direct_to)
    rng = np.random.default_rng(3)
    for i in range(30):
        m = int(rng.integers(0, 7))
        start = np.array([*rng.normal(size=2) * 500, -1000.0])
        wp = np.cumsum(
            rng.normal(size=(m, 3)) * [10.0 ** rng.uniform(1.7, 3.9), 10.0 ** rng.uniform(1.7, 3.9), 20.0], 0
        )
        wp += start
        fo = (rng.random(m) < 0.3).tolist() if rng.random() < 0.7 else None
        wind = None if i % 3 == 0 else np.array([*rng.normal(size=2) * 10, 0.0])
        g = guid_mod.WaypointGuidance(wp, _random_cfg(rng), start, float(rng.uniform(-3, 3)), fo)
        _kinematic_flight(g, rng, 150, wind)
    counts = _replay_guidance(lib, rec)
    assert counts["update"] == 30 * 150 and counts["arc"] > 100 and counts["switch"] > 30
    assert arcs["entered"] >= 5 and arcs["direct"] >= 50, arcs


def test_hypot_is_pythons(lib) -> None:
    """The guidance's hypot (seen as the wind speed it sizes the turns for) is CPython's math.hypot, bit
    for bit, on 50,000 random winds from subnormal to 1e300 (libm's hypot differs in about 0.5 %)."""
    rng = np.random.default_rng(11)
    g = CGuidance(lib, np.zeros((0, 3)), _random_cfg(rng), np.zeros(3), 0.0)
    w = rng.normal(size=(50000, 3)) * 10.0 ** rng.uniform(-310, 300, (50000, 1))
    w[:50, 1] = 0.0
    w[50:100] = [[0.0, -0.0, 0.0], [math.inf, 1.0, 0.0], [1.0, -math.inf, 0.0], [math.nan, 1.0, 0.0]] * 12 + [
        [5e-324, 5e-324, 0.0],
        [1.7e308, 1.7e308, 0.0],
    ]
    s = np.empty(GUID_STATE_LEN)
    for row in w:
        g.update(np.zeros(3), row)
        lib.guidance_get_state(g.buf, _ptr(s))
        assert same_bits(s[18], math.hypot(row[0], row[1])), row


def test_guidance_state_round_trip_and_refusals(lib) -> None:
    """get_state / set_state: a state set into a fresh guidance flies on identically; bad states are
    refused with the field, the value and what is allowed, and leave the guidance unchanged."""
    rng = np.random.default_rng(4)
    cfg = _random_cfg(rng)
    wp = np.array([[3000.0, 0.0, -1000.0], [3000.0, 3000.0, -1000.0], [0.0, 3000.0, -1000.0]])
    start = np.array([0.0, 0.0, -1000.0])
    a = CGuidance(lib, wp, cfg, start, 0.0)
    py = guid_mod.WaypointGuidance(wp, cfg, start, 0.0)
    p = start.copy()
    for k in range(300):  # along the legs, into the arcs
        p = np.array([min(3000.0, 15.0 * k), max(0.0, 15.0 * k - 3000.0), -1000.0]) + [5.0, -5.0, 0.0]
        a.update(p, [3.0, 4.0, 0.0])
        py.update(p, np.array([3.0, 4.0, 0.0]))
        if k in (100, 197, 205, 260):
            s = a.state()
            assert same_bits(s, guidance_state_array(py.get_state(), 3))
            b = CGuidance(lib, wp, cfg, np.zeros(3), 1.0)
            assert b.set_state(s) == (0, "")
            for q in (p, p + [40.0, 60.0, 0.0], p + [200.0, 400.0, 0.0]):
                a2 = CGuidance(lib, wp, cfg, np.zeros(3), 1.0)
                a2.set_state(s)
                a2.update(q)
                b.update(q)
                assert same_bits(a2.state(), b.state()) and a2.commands(q, [75, 0, 0], 0.1) == b.commands(
                    q, [75, 0, 0], 0.1
                )
    s = a.state()
    for i, bad, words in [
        (0, 4.0, "index = 4; allowed: an integer from 0 to the number of waypoints"),
        (0, 1.5, "index = 1.5"),
        (7, 0.5, "complete = 0.5; allowed: 0 or 1"),
        (3, math.nan, "start[2] = nan; allowed: a finite number"),
        (19, 5.0, "waypoint count = 5; allowed: the guidance's own waypoint count"),
    ]:
        t = s.copy()
        t[i] = bad
        rc, msg = a.set_state(t)
        assert rc == -1 and msg.startswith("guidance state: ") and words in msg, msg
        assert same_bits(a.state(), s)
    t = s.copy()
    t[10], t[13] = 1.0, -2.0
    assert a.set_state(t) == (-1, "guidance state: arc.radius = -2; allowed: > 0")
    msg = ctypes.create_string_buffer(MSG)
    buf = (ctypes.c_double * (OPAQUE // 8))()
    too_many = np.zeros((17, 3))
    rc = lib.guidance_init(buf, _ptr(too_many), 17, c_guid_cfg(cfg), _ptr(start), 0.0, None, msg, MSG)
    assert rc == -1 and msg.value.decode() == "guidance: 17 waypoints; allowed 0 .. 16"


# --- the glitch fuzz: gate, measurement checks, protection, guidance --------------------------------


@pytest.fixture(scope="module")
def fuzz_record():
    """The Python controller's gate, measurement checks, protections and guidance in a glitch-fuzzed
    closed-loop flight (tests/glitch_fuzz.py, 50 bursts, head-on intruders), recorded call by call."""
    mp = pytest.MonkeyPatch()
    rec = {"problem": [], "check": [], "protect": [], "gates": [], "prots": []}
    orig_problem = controller_mod.measurement_problem

    def problem(x):
        out = orig_problem(x)
        rec["problem"].append((np.array(x, float), out))
        return out

    mp.setattr(controller_mod, "measurement_problem", problem)
    orig_check = gate_mod.MeasurementGate.check
    orig_cmd = prot_mod.EnvelopeProtection.command

    def check(self, t, x):
        out = orig_check(self, t, x)
        rec["check"].append((self, float(t), np.array(x, float), out, gate_state_array(self.get_state())))
        return out

    def command(self, x, u, wind_n, d_hat):
        out = orig_cmd(self, x, u, wind_n, d_hat)
        w = None if wind_n is None else np.array(wind_n, float)
        rec["protect"].append((self, np.array(x, float), np.array(u, float), w, np.array(d_hat, float), out))
        return out

    mp.setattr(gate_mod.MeasurementGate, "check", check)
    mp.setattr(prot_mod.EnvelopeProtection, "command", command)
    guid = _Recorder(mp)
    try:
        gf.fly(gf.LibraryDriver, 50, 21)
    finally:
        mp.undo()
    rec["guidance"] = guid
    return rec


def test_measurement_problem_on_the_glitch_set(lib, fuzz_record) -> None:
    """measurement_problem on every measurement of the fuzzed flight and on 3000 glitches drawn by
    glitch_fuzz.draw_glitch: the same verdict and message text."""
    rng = np.random.default_rng(5)
    cases = [x for x, _ in fuzz_record["problem"]]
    base = np.zeros(N_X)
    base[2], base[3] = -1000.0, 75.0
    for _ in range(3000):
        x = base + rng.normal(size=N_X) * 0.1
        gf.draw_glitch(rng)(x, np.zeros((8, 9)))
        cases.append(x)
    kinds = set()
    for x in cases:
        py = gate_mod.measurement_problem(x)
        assert c_measurement_problem(lib, x) == py
        kinds.add(None if py is None else py.split(" input")[0] + (" theta" if "singular" in py else ""))
    assert kinds == {None, "non-finite", "out-of-envelope", "out-of-envelope theta"}
    assert sum(p is not None for _, p in fuzz_record["problem"]) > 20


def test_gate_verdicts_messages_and_state_in_the_fuzzed_flight(lib, fuzz_record) -> None:
    """The C gate, fed the measurements the Python gate judged in the fuzzed flight, gives the same
    verdicts and messages and holds the same state after each; every state round-trips."""
    gates = {}
    verdicts = {"accept": 0, "reject": 0, "jump": 0}
    for g, t, x, out, state_after in fuzz_record["check"]:
        if id(g) not in gates:
            gates[id(g)] = CGate(lib, g.max_hold)
        c = gates[id(g)]
        assert c.check(t, x) == out, (t, out)
        assert same_bits(c.state(), state_after)
        verdicts[out[0]] += 1
        fresh = CGate(lib, g.max_hold)
        assert fresh.set_state(c.state()) == (0, "") and same_bits(fresh.state(), state_after)
    # (no hold outlasts the gate's 9 samples here: test_gate_on_random_jumps has the jumps)
    assert verdicts["accept"] > 400 and verdicts["reject"] > 20, verdicts


def test_gate_on_random_jumps(lib) -> None:
    """A gate fed random flights with random jumps of every component (attitude, rates, velocity,
    position; times forward, equal and backward): the same verdicts, messages and states."""
    rng = np.random.default_rng(6)
    py, c = gate_mod.MeasurementGate(P, 9), CGate(lib, 9)
    x = np.zeros(N_X)
    x[2], x[3] = -1000.0, 75.0
    t = 0.0
    seen = set()
    for k in range(4000):
        t += float(rng.choice([0.1, 0.1, 0.1, 0.0, -0.1, 0.7]))
        x = x.copy()
        x[:3] += 7.5 * rng.normal(size=3)
        x[3:6] += rng.normal(size=3)
        x[6:9] = np.clip(x[6:9] + 0.03 * rng.normal(size=3), [-3.1, -1.5, -6.2], [3.1, 1.5, 6.2])
        x[9:] = 0.5 * rng.normal(size=3)
        meas = x.copy()
        if rng.random() < 0.15:
            sl = [slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)][int(rng.integers(0, 4))]
            meas[sl] += rng.normal(size=3) * [500.0, 40.0, 1.0, 5.0][sl.start // 3]
            meas[6:9] = np.clip(meas[6:9], [-3.1, -1.5, -6.2], [3.1, 1.5, 6.2])
        out = py.check(t, meas)
        assert c.check(t, meas) == out, (k, out)
        assert same_bits(c.state(), gate_state_array(py.get_state()))
        seen.add(out[0] + ":" + out[1].split(" ")[0])
    assert {"accept:", "reject:attitude", "reject:NED", "reject:position", "jump:NED"} <= seen, seen
    assert any(s.startswith("reject:omega_b") for s in seen), seen
    s = c.state()
    for i, bad, text in [
        (18, 10.0, "gate state: held = 10; allowed: an integer from 0 to the gate's max_hold"),
        (17, 2.0, "gate state: trusted = 2; allowed: 0 or 1"),
        (5, math.inf, "gate state: ref_x[4] = inf; allowed: a finite number"),
    ]:
        t_ = s.copy()
        t_[i] = bad
        assert c.set_state(t_) == (-1, text)
        assert same_bits(c.state(), s)
    lib.gate_reset(c.buf)
    py.reset()
    assert same_bits(c.state(), gate_state_array(py.get_state()))


def test_plan_violation(lib) -> None:
    """gate_plan_violation against MeasurementGate.plan_violation on random plans that keep their
    model, and on ones broken in one component: the same verdict and message."""
    rng = np.random.default_rng(7)
    py = gate_mod.MeasurementGate(P, 9)
    c = CGate(lib, 9)
    n, m = 30, 11
    names = set()
    for trial in range(200):
        Ad = np.eye(12) + 0.05 * rng.normal(size=(n, 12, 12))
        Bd = 0.05 * rng.normal(size=(n, 12, 6))
        e = rng.normal(size=(n, 12))
        U = rng.normal(size=(n, 6))
        X = np.empty((n + 1, 12))
        X[0] = rng.normal(size=12) * 100
        for k in range(n):
            X[k + 1] = Ad[k] @ X[k] + Bd[k] @ U[k] + e[k]
        if trial % 2:
            X[int(rng.integers(1, m + 1)), int(rng.integers(0, 12))] += float(rng.choice([-1, 1]) * rng.uniform(3, 30))
        want = py.plan_violation(Ad, Bd, e, X, U, m)
        msg = ctypes.create_string_buffer(MSG)
        got = lib.gate_plan_violation(c.buf, *(_ptr(np.ascontiguousarray(a)) for a in (Ad, Bd, e, X, U)), m, msg, MSG)
        assert (msg.value.decode() if got else None) == want
        if want:
            names.add(want.split(" in ")[1].split(" ")[0])
    assert len(names) >= 8  # breaks found in most components


def test_protection_in_the_fuzzed_flight_and_on_random_inputs(lib, fuzz_record) -> None:
    """EnvelopeProtection.command: the protected command and the active protections, bit for bit, on
    every call of the fuzzed flight and on 6000 random states, commands, winds and disturbances
    (including states beyond the limits, where the recovery bands decide)."""
    prots = {}
    active_seen: set = set()
    for p, x, u, w, d, out in fuzz_record["protect"]:
        if id(p) not in prots:
            prots[id(p)] = CProtection(lib, p.airframe, p.limits, p.Ts)
        got_u, got_a = prots[id(p)].command(x, u, w, d)
        assert same_bits(got_u, out.u) and got_a == out.active
        active_seen |= set(got_a)
    assert len(fuzz_record["protect"]) > 400 and {"bank", "pitch"} <= active_seen, active_seen
    rng = np.random.default_rng(8)
    limits = settings_mod.Limits(
        speed_min=55.0,
        speed_max=95.0,
        bank_max=0.8,
        pitch_max=0.5,
        climb_angle_max=0.2,
        stall_speed=35.0,
        stall_margin=1.2,
        vs_climb_max=8.0,
        vs_descent_max=8.0,
    )
    py = prot_mod.EnvelopeProtection(P, limits, 0.1)
    c = CProtection(lib, P, limits, 0.1)
    orders = set()
    for k in range(6000):
        x = np.zeros(N_X)
        x[3:6] = [rng.uniform(40, 110), rng.normal() * 5, rng.normal() * 5]
        x[6] = rng.uniform(-1.0, 1.0) if k % 4 else rng.uniform(-3.1, 3.1)
        x[7] = rng.uniform(-0.65, 0.65) if k % 5 else rng.uniform(-1.5, 1.5)
        x[8] = rng.uniform(-6, 6)
        x[9:] = rng.normal(size=3) * [0.6, 0.4, 0.3]
        u = rng.uniform(P.u_min * 1.3, P.u_max * 1.3)
        w = None if k % 3 == 0 else rng.normal(size=3) * [15, 15, 2]
        d = rng.normal(size=6) * 0.05 * (P.u_max - P.u_min)
        want = py.command(x, u, w, d)
        got_u, got_a = c.command(x, u, w, d)
        assert same_bits(got_u, want.u) and got_a == want.active, (k, got_a, want.active)
        orders.add(got_a)
    assert {"airspeed", "vs", "bank", "pitch"} <= set().union(*orders)
    assert ("vs", "airspeed") in {o[-2:] for o in orders if len(o) >= 2} or any(
        o.index("vs") < o.index("airspeed") for o in orders if "vs" in o and "airspeed" in o
    )


def test_envelope_bounds(lib) -> None:
    """envelope_bounds with and without the body-x wind: bit for bit."""
    rng = np.random.default_rng(9)
    for k in range(50):
        lim = settings_mod.Limits(*rng.uniform(1, 100, 9).tolist())
        n = int(rng.integers(1, 40))
        wbx = None if k % 2 else rng.normal(size=n) * 10
        lo, hi = np.empty((n, 4)), np.empty((n, 4))
        lib.envelope_bounds(c_limits(lim), n, None if wbx is None else _ptr(wbx), _ptr(lo), _ptr(hi))
        want = prot_mod.envelope_bounds(lim, n, wbx)
        assert same_bits(lo, want[0]) and same_bits(hi, want[1])


def test_recovery_funnel(lib) -> None:
    """recovery_funnel on measured quantities inside, at and far beyond the bands of random bounds: bit for bit."""
    rng = np.random.default_rng(19)
    widened = 0
    for k in range(60):
        n = int(rng.integers(1, 40))
        lo = rng.uniform(-20, 0, (n, 4))
        hi = rng.uniform(10, 40, (n, 4))
        y0 = [rng.uniform(0, 10, 4), lo[0] - prot_mod.FUNNEL_BAND, rng.normal(size=4) * [60.0, 3.0, 2.0, 40.0]][k % 3]
        tau = np.cumsum(rng.uniform(0.1, 2.0, n))
        want = prot_mod.recovery_funnel(lo, hi, y0, tau)
        if k % 3 == 0:  # within the bounds: nothing moves
            assert same_bits(want[0], lo) and same_bits(want[1], hi)
        got_lo, got_hi = lo.copy(), hi.copy()
        lib.recovery_funnel(n, _ptr(_arr(y0, 4)), _ptr(tau), _ptr(got_lo), _ptr(got_hi))
        assert same_bits(got_lo, want[0]) and same_bits(got_hi, want[1])
        widened += int(np.any(want[0] != lo) or np.any(want[1] != hi))
    assert 10 < widened <= 40  # the far cases widened


def test_body_wind_and_wind_problem(lib) -> None:
    """body_wind on random attitudes and winds; wind_problem's verdicts and messages on good, non-finite
    and out-of-range winds."""
    rng = np.random.default_rng(10)
    for _ in range(50):
        k = int(rng.integers(1, 40))
        eul = np.ascontiguousarray(rng.uniform(-4, 4, (k, 3)))
        w = rng.normal(size=3) * 20
        out = np.empty((k, 3))
        lib.body_wind(_ptr(eul), k, _ptr(w), _ptr(out))
        assert same_bits(out, wind_mod.body_wind(eul, w))
    cases = [rng.normal(size=3) * 10.0 ** rng.uniform(0, 3) for _ in range(300)]
    cases += [np.array(v) for v in ([1.0, math.nan, 0.0], [math.inf, 0, 0], [-0.0, 150.0, -150.0], [0, 0, 150.0001])]
    cases += [np.array([1.0, 2.0]), np.array([1.0, 2.0, 3.0, 4.0])]
    verdicts = set()
    for w in cases:
        want = wind_mod.wind_problem(w)
        assert c_wind_problem(lib, w) == want
        verdicts.add(None if want is None else want.split(" m/s is ")[1][:6])
    assert verdicts == {None, "not th", "beyond"}


def test_protection_in_a_closed_loop_at_a_tight_envelope(lib, monkeypatch) -> None:
    """The mission in wind flown at a tight envelope (bank 0.3 rad, pitch 0.06 rad, airspeed 73 to 77 m/s,
    vertical speed 0.8 m/s), where the command layer cuts the plan's commands and some solves fail into
    the recovery law: every protected command and active list of the Python, bit for bit in C."""
    calls = []
    orig = prot_mod.EnvelopeProtection.command

    def command(self, x, u, wind_n, d_hat):
        out = orig(self, x, u, wind_n, d_hat)
        calls.append((self, *(None if a is None else np.array(a, float) for a in (x, u, wind_n, d_hat)), out))
        return out

    monkeypatch.setattr(prot_mod.EnvelopeProtection, "command", command)
    wps = [(800.0, 0.0, -1000.0), (800.0, 1200.0, -1000.0), (1100.0, 1500.0, -1030.0)]
    params = _mission_params(wps, [False] * 3)
    params.update(
        bank_max=0.3, pitch_max=0.06, speed_min=73.0, speed_max=77.0, stall_speed=30.0, vs_climb_max=0.8,
        vs_descent_max=0.8,
    )  # fmt: skip
    wind = np.array([9.0, -12.0, 0.0])
    ctrl = build_controller(params)
    x0 = np.zeros(N_X)
    x0[2], x0[3] = -1000.0, 75.0
    plant = RigidBodyPlant(P, x0, wind_n=wind)
    statuses = set()
    for k in range(300):
        r = ctrl.step(k * 0.1, plant.x, np.zeros((8, 9)), wind)
        plant.step(r.u, 0.1)
        statuses.add(int(r.status))
    c = CProtection(lib, ctrl.protection.airframe, ctrl.protection.limits, ctrl.protection.Ts)
    active = set()
    for p, x, u, w, d, out in calls:
        assert p is ctrl.protection
        got_u, got_a = c.command(x, u, w, d)
        assert same_bits(got_u, out.u) and got_a == out.active
        active |= set(got_a)
    assert len(calls) == 300 and {"airspeed", "bank", "pitch"} <= active, active
    assert {0, 3} <= statuses  # solved samples and the recovery law, both protected


# --- remain well clear (daa.py over resolution.py, bands.py, encounter.py) -----------------------------

#: The DAA stage's references and times agree within this (s, rad, m, m/s); see test_daa_stage_on_random_encounters.
DAA_TOLERANCE = 1e-9


def c_daa_config(stage: daa_mod.DaaStage) -> DaaConfig:
    """The C configuration of the Python stage's layer (its performance and settings, field by field)."""
    perf, st = stage.layer.perf, stage.layer.settings
    b, vol, rules = st.bands, st.bands.volume, st.rules
    cfg = DaaConfig(
        *(getattr(vol, n) for n in ("dmod", "hmd", "tau_mod", "z_thr", "t_coa")),
        b.nmac.horizontal,
        b.nmac.vertical,
        *(getattr(b, n) for n in ("look_ahead", "vs_step", "gs_step", "piece_dt", "n_tracks")),
        *(getattr(perf, f[0]) for f in DaaConfig._fields_[12:23]),
        rules.head_on_band,
        rules.overtaking_sector,
    )
    kinds = [int(k) for k in st.priority]
    cfg.priority[:] = kinds + [0] * (3 - len(kinds))
    cfg.n_priority = len(kinds)
    for name in ("max_track_change", "stand_on_time", "clear_hold", "edge_margin", "crossing_rate"):
        setattr(cfg, name, getattr(st, name))
    cfg.recovery_hysteresis, cfg.clear_miss_factor = st.recovery_hysteresis, st.clear_miss_factor
    return cfg


#: Doubles of the C stage's state (daa.h DAA_STATE_LEN): the resolution's six, the held class (three), the tracks.
DAA_STATE_LEN = 9 + tracks_mod.STATE_LEN


def daa_state_array(s: dict) -> np.ndarray:
    """The Python stage's get_state() in the C layout (daa.h DAA_S_*)."""
    held = s["held"]
    return np.array([*s["layer"], *([0.0, 0.0, 0.0] if held is None else [1.0, *held]), *s["tracks"]], float)


class CDaa:
    """A DaaStage in C, driven like the Python one."""

    def __init__(self, lib, stage: daa_mod.DaaStage) -> None:
        self.lib = lib
        self.buf = (ctypes.c_double * (OPAQUE // 8))()
        lib.daa_init(self.buf, c_daa_config(stage), int(stage.enabled), int(stage.speed_air))

    def step(self, t, v_n, psi, psi_cmd, z_target, p_n_z, obs: Obstacles, wind) -> DaaCommands:
        out = DaaCommands()
        n = obs.count
        p, v = _arr(obs.p if n else np.zeros(3)), _arr(obs.v if n else np.zeros(3))
        cyl = (ctypes.c_int * max(n, 1))(*[int(bool(c)) for c in obs.cylinder])
        w = None if wind is None else _ptr(_arr(wind, 3))
        args = (float(t), _ptr(_arr(v_n, 3)), float(psi), float(psi_cmd), float(z_target), float(p_n_z))
        self.lib.daa_step(self.buf, *args, n, _ptr(p), _ptr(v), cyl, w, ctypes.byref(out))
        return out

    def state(self) -> np.ndarray:
        s = np.empty(DAA_STATE_LEN)
        self.lib.daa_get_state(self.buf, _ptr(s))
        return s

    def set_state(self, s) -> tuple[int, str]:
        msg = ctypes.create_string_buffer(MSG)
        rc = self.lib.daa_set_state(self.buf, _ptr(_arr(s, DAA_STATE_LEN)), msg, MSG)
        return rc, msg.value.decode()


def _daa_stage(speed_air: bool = True, **daa) -> daa_mod.DaaStage:
    c = controller_config({})
    settings = dataclasses.replace(c.daa, **daa)
    return daa_mod.DaaStage(settings, c.limits, c.mission.speed_cmd, speed_air, c.airframe.g)


def _compare_daa(got: DaaCommands, py: daa_mod.DaaCommands, where) -> tuple[int, int]:
    """Discrete outputs and messages equal, the references within DAA_TOLERANCE; (bit-identical, compared) floats."""
    assert (got.conflict, got.kind, got.encounter_class, got.ownship_role, got.straight) == (
        int(py.conflict),
        py.kind,
        py.encounter_class,
        py.ownship_role,
        int(py.straight),
    ), where
    assert bool(got.has_speed) == (py.speed is not None), where
    pairs = [(got.psi_cmd, py.psi_cmd), (got.z_target, py.z_target), (got.time_to_lowc, py.time_to_lowc)]
    if py.speed is not None:
        pairs.append((got.speed, py.speed))
    for a, b in pairs:
        assert abs(a - b) <= DAA_TOLERANCE * max(1.0, abs(b)), (where, pairs)
    messages = [got.message.decode()] if got.has_message else []
    assert messages == py.messages, where
    return sum(a == b for a, b in pairs), len(pairs)


def _obstacles(p, v, cylinder=None) -> Obstacles:
    p, v = np.asarray(p, float).reshape(-1, 3), np.asarray(v, float).reshape(-1, 3)
    n = len(p)
    cyl = np.zeros(n, bool) if cylinder is None else np.asarray(cylinder, bool)
    return Obstacles(np.arange(n), cyl, p, v, np.full(n, 50.0))


#: Track of an intruder relative to ours (rad) and its speed (m/s), per geometry.
def _intruder_velocity(rng, kind: str, chi_o: float) -> np.ndarray:
    deg = math.radians
    d, speed, vz = 0.0, 75.0, 0.0
    if kind == "head_on":
        d = math.pi + rng.uniform(-deg(12), deg(12))
    elif kind == "from_right":
        d = -rng.uniform(deg(30), deg(150))
    elif kind == "from_left":
        d = rng.uniform(deg(30), deg(150))
    elif kind == "overtaking":
        d, speed = rng.uniform(-deg(10), deg(10)), rng.uniform(35.0, 55.0)
    elif kind == "overtaken":
        d, speed = rng.uniform(-deg(10), deg(10)), rng.uniform(95.0, 115.0)
    elif kind == "vertical":
        d, vz = rng.uniform(-math.pi, math.pi), rng.choice([-1.0, 1.0]) * rng.uniform(4.0, 10.0)
    else:  # "diverging" and the rest
        d = rng.uniform(-math.pi, math.pi)
    chi = chi_o + d
    return np.array([speed * math.cos(chi), speed * math.sin(chi), vz])


def _random_encounter(rng, kinds: list[str], wind: np.ndarray | None):
    """Own state and the obstacles of one sample: intruders of ``kinds`` meeting us at a projected CPA."""
    psi = rng.uniform(-math.pi, math.pi)
    v_air = 75.0 * np.array([math.cos(psi), math.sin(psi), 0.0])
    v_air[2] = rng.choice([0.0, rng.uniform(-3.0, 3.0)])
    v_n = v_air + (0.0 if wind is None else wind)
    chi_o = math.atan2(v_n[1], v_n[0])
    p, v = [], []
    for kind in kinds:
        vi = _intruder_velocity(rng, kind, chi_o)
        T = rng.uniform(20.0, 130.0)
        miss = np.array([*(rng.uniform(0.0, 900.0) * np.array([1, 0]) @ np.eye(2)), rng.uniform(-120.0, 120.0)])
        ang = rng.uniform(-math.pi, math.pi)
        miss[:2] = miss[0] * np.array([math.cos(ang), math.sin(ang)])
        sign = -1.0 if kind == "diverging" else 1.0
        p.append(v_n * T + miss - vi * T * sign)
        v.append(vi)
    # now and then a static obstacle and a slow balloon: obstacles, not traffic
    extra = rng.integers(0, 3)
    for k in range(int(extra)):
        p.append(rng.uniform(-3000, 3000, 3) * [1, 1, 0.05])
        v.append([0.0, 0.0, 0.0] if k == 0 else [0.5, 0.3, 0.0])
    cyl = [False] * len(kinds) + [bool(rng.integers(0, 2)) for _ in range(int(extra))]
    psi_cmd = psi + rng.uniform(-0.3, 0.3)
    p_n_z = -1000.0 + rng.uniform(-200.0, 200.0)
    z_target = p_n_z + rng.choice([0.0, rng.uniform(-60.0, 60.0)])
    return v_n, psi, psi_cmd, z_target, p_n_z, _obstacles(p, v, cyl)


GEOMETRIES = ["head_on", "from_right", "from_left", "overtaking", "overtaken", "vertical", "diverging"]


def test_daa_constants_are_the_pythons(lib) -> None:
    """daa.h's constants and codes, and the controller's generated DAA settings, equal the Python's."""
    from fmu_src.export.native_build import _daa_constants
    from fmu_src.mpc import bands as bands_mod
    from fmu_src.mpc import resolution as res_mod
    from fmu_src.mpc.encounter import EncounterClass, OwnshipRole
    from fmu_src.mpc.resolution import ResolutionKind
    from fmu_src.mpc.slots import MAX_OBSTACLES

    d = _defines()
    assert float(d["DAA_TRAFFIC_SPEED_MIN"]) == daa_mod.TRAFFIC_SPEED_MIN
    assert float(d["DAA_A_MIN"]) == bands_mod._A_MIN and float(d["DAA_VZ_MIN"]) == bands_mod._VZ_MIN
    assert float(d["DAA_RECOVERY_TIE"]) == res_mod.RECOVERY_TIE
    assert int(d["DAA_MAX_INTRUDERS"]) == MAX_OBSTACLES
    from fmu_src.mpc import resolution as res_mod

    for name, value in (("GATE_MIN", tracks_mod.GATE_MIN), ("GATE_ACCEL", tracks_mod.GATE_ACCEL),
                        ("MAX_GAP", tracks_mod.MAX_GAP), ("RATE_TAU", tracks_mod.RATE_TAU),
                        ("SPEED_MIN", tracks_mod.TRACK_SPEED_MIN), ("TURN_RATE_MIN", tracks_mod.TURN_RATE_MIN)):
        assert float(d[f"DAA_TRK_{name}"]) == value, name
    assert int(d["DAA_TRK_FIELDS"]) * tracks_mod.MAX_TRACKS + 2 == tracks_mod.STATE_LEN
    assert tracks_mod.MAX_TRACKS == MAX_OBSTACLES
    assert float(d["DAA_GAVE_WAY_COURSE_CHANGE"]) == res_mod.GAVE_WAY_COURSE_CHANGE
    text = (NATIVE / "daa.h").read_text()
    for enum, prefix in ((ResolutionKind, "KIND"), (EncounterClass, "CLASS"), (OwnshipRole, "ROLE")):
        for k in enum:
            assert re.search(rf"DAA_{prefix}_{k.name} = {int(k)}\b", text), (prefix, k)
    # the controller's configuration (ctrl_init, from the generated defines) is the stage's own, field by field
    stage = _daa_stage()
    cfg, lines = c_daa_config(stage), dict(line.split()[1:3] for line in _daa_constants())
    for name in ("T_COA", "NMAC_HORIZONTAL", "NMAC_VERTICAL", "VS_STEP", "GS_STEP", "PIECE_DT", "HEAD_ON_BAND"):
        assert float(lines[f"DAA_{name}"]) == getattr(cfg, name.lower()), name
    assert int(lines["DAA_N_TRACKS"]) == cfg.n_tracks and int(lines["DAA_EDGE_MARGIN"]) == cfg.edge_margin
    assert float(lines["DAA_BANK_FRACTION"]) * controller_config({}).limits.bank_max == cfg.bank


def test_daa_stage_on_random_encounters(lib, monkeypatch) -> None:
    """The C stage against DaaStage.step on 600 seeded one-sample encounters: head-on, converging from either
    side, overtaking, overtaken, vertical, diverging, one to four intruders among static obstacles, calm air and
    wind, airspeed and ground-speed mode. Kind, class, role, conflict and straight are equal, and the heading,
    altitude and speed references and the time to loss of well clear agree within 1e-9 (measured:
    bit-identical; the C does the Python's operations in its order). About a quarter of the samples have no
    free candidate and take the recovery (the soonest regain of well clear without an NMAC)."""
    from fmu_src.mpc import resolution as res_mod

    recoveries = []
    choice = res_mod._recovery_choice
    monkeypatch.setattr(res_mod, "_recovery_choice", lambda *a: recoveries.append(1) or choice(*a))
    rng = np.random.default_rng(2026)
    seen_kinds, seen_classes, exact, total = set(), set(), 0, 0
    stages = {air: _daa_stage(air) for air in (True, False)}
    for k in range(600):
        n = int(rng.choice([1, 1, 1, 2, 3, 4]))
        kinds = [GEOMETRIES[int(i)] for i in rng.integers(0, len(GEOMETRIES), n)]
        wind = None if k % 3 == 0 else rng.uniform(-20.0, 20.0, 3) * [1, 1, 0.1]
        v_n, psi, psi_cmd, z_target, p_n_z, obs = _random_encounter(rng, kinds, wind)
        py = stages[bool(k % 2)]
        py.reset()
        c = CDaa(lib, py)
        t = float(k)
        want = py.step(t, v_n, psi, psi_cmd, z_target, p_n_z, obs, wind)
        got = c.step(t, v_n, psi, psi_cmd, z_target, p_n_z, obs, wind)
        e, m = _compare_daa(got, want, (k, kinds))
        assert same_bits(c.state(), daa_state_array(py.get_state())), k
        exact, total = exact + e, total + m
        seen_kinds.add(want.kind)
        seen_classes.add(want.encounter_class)
    print(f"DAA stage, 600 samples: {exact} of {total} references bit-identical")
    assert seen_kinds == {0, 1, 2, 3} and seen_classes == set(range(6)), (seen_kinds, seen_classes)
    assert len(recoveries) >= 100
    assert exact == total


def _fly_encounter(
    lib, intruders, wind, steps: int, speed_air: bool = True, restore_at: int | None = None, unseen: range = range(0)
):
    """A kinematic ownship flies the Python stage's commands (turn at 3 deg/s, climb at 5 m/s, 1 m/s^2) for
    ``steps`` samples of 1 s among straight intruders ``[(p_rel, v)]``; the C stage gets the same inputs.
    Every sample's outputs and hidden state are compared; at ``restore_at`` the C stage is rebuilt from a
    copy of its state; over the samples ``unseen`` the slots are empty (the traffic drops out). Returns the
    kinds and whether a conflict was seen and ended."""
    py = _daa_stage(speed_air)
    c = CDaa(lib, py)
    psi, V, z = 0.0, 75.0, -1000.0
    z_cmd = z
    p_own = np.array([0.0, 0.0, z])
    p_i = [np.asarray(p, float) + p_own for p, _ in intruders]
    v_i = [np.asarray(v, float) for _, v in intruders]
    kinds, conflicts = [], []
    w = np.zeros(3) if wind is None else np.asarray(wind, float)
    crab = 0.0 if wind is None else -math.asin((w[1] * 1.0 - w[0] * 0.0) / 75.0)  # the mission's leg is north
    for k in range(steps):
        if restore_at is not None and k == restore_at:
            s = c.state()
            c = CDaa(lib, py)
            assert c.set_state(s) == (0, "")
        v_n = np.array([V * math.cos(psi), V * math.sin(psi), 0.0]) + w
        v_n[2] = float(np.clip(z_cmd - p_own[2], -5.0, 5.0))
        obs = _obstacles([p - p_own for p in p_i], v_i) if k not in unseen else _obstacles([], [])
        args = (float(k), v_n, psi, crab, -1000.0, float(p_own[2]), obs, wind)
        want = py.step(*args)
        got = c.step(*args)
        _compare_daa(got, want, k)
        assert same_bits(c.state(), daa_state_array(py.get_state())), k
        kinds.append(want.kind)
        conflicts.append(want.conflict)
        # fly the commands
        psi += float(np.clip(guid_mod.wrap_angle(want.psi_cmd - psi), -math.radians(3), math.radians(3)))
        z_cmd = want.z_target
        V += float(np.clip((want.speed if want.speed is not None else 75.0) - V, -1.0, 1.0))
        p_own = p_own + v_n
        p_i = [p + v for p, v in zip(p_i, v_i)]
    return kinds, conflicts


@pytest.mark.parametrize(
    "name, intruders, wind",
    [
        ("head_on", [([9000.0, 150.0, 0.0], [-75.0, 0.0, 0.0])], None),
        ("from_right", [([4500.0, 4500.0, 0.0], [0.0, -75.0, 0.0])], None),
        ("from_left", [([4500.0, -4500.0, 0.0], [0.0, 75.0, 0.0])], [0.0, 12.0, 0.0]),
        ("overtaken", [([-2500.0, 50.0, 0.0], [105.0, 0.0, 0.0])], None),
        ("climbing", [([6000.0, 0.0, 400.0], [-60.0, 0.0, -6.0])], None),
        ("three", [([9000.0, 150.0, 0.0], [-75.0, 0.0, 0.0]), ([4500.0, 4500.0, 30.0], [0.0, -75.0, 0.0]),
                   ([-2500.0, 50.0, 0.0], [105.0, 0.0, 0.0])], [8.0, -15.0, 0.0]),
    ],
)  # fmt: skip
def test_daa_stage_sequences_hold_the_hysteresis_as_python(lib, name, intruders, wind) -> None:
    """Closed kinematic encounters of 200 samples: the resolution is taken, held (hysteresis on kind, side and
    reference), the class and role held, clear of conflict declared after the clear hold; C equal to Python at
    every sample, also after a mid-resolution restore of the C stage's state."""
    kinds, conflicts = _fly_encounter(lib, intruders, wind, 200, speed_air=name != "three", restore_at=70)
    assert any(conflicts), name
    if name not in ("from_left", "overtaken"):  # (with the right of way the stage may stand on throughout)
        assert any(kinds), name
    assert not conflicts[-1], name  # resolved inside the 200 s


def _fly_manoeuvring(lib, intruders, steps: int, dt: float, seed: int, restore_at: int | None = None) -> list:
    """Like :func:`_fly_encounter`, every ``dt`` s, but the intruders ``[(p_rel, track, speed, turns)]`` turn at
    the rates of ``turns`` (``[(t_on, t_off, rate)]``, rad/s) and their slots are shuffled at every sample among a
    static tower (the C stage must associate them as the Python does). Returns the Python's outputs."""
    rng = np.random.default_rng(seed)
    py = _daa_stage()
    c = CDaa(lib, py)
    psi, z = 0.0, -1000.0
    p_own = np.array([0.0, 0.0, z])
    p_i = [np.asarray(p, float) + p_own for p, *_ in intruders]
    chi_i = [float(chi) for _, chi, *_ in intruders]
    tower = p_own + np.array([3000.0, 2500.0, 0.0])
    outs = []
    for k in range(steps):
        t = dt * k
        if restore_at is not None and k == restore_at:
            st = c.state()
            c = CDaa(lib, py)
            assert c.set_state(st) == (0, "")
        v_i = [speed * np.array([math.cos(ch), math.sin(ch), 0.0]) for ch, (_, _, speed, _) in zip(chi_i, intruders)]
        v_n = np.array([75.0 * math.cos(psi), 75.0 * math.sin(psi), 0.0])
        rows = [(p - p_own, v, False) for p, v in zip(p_i, v_i)] + [(tower - p_own, np.zeros(3), True)]
        rows = [rows[j] for j in rng.permutation(len(rows))]
        obs = _obstacles([r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows])
        args = (t, v_n, psi, 0.0, -1000.0, float(p_own[2]), obs, None)
        want = py.step(*args)
        got = c.step(*args)
        _compare_daa(got, want, k)
        assert same_bits(c.state(), daa_state_array(py.get_state())), k
        outs.append(want)
        psi += float(np.clip(guid_mod.wrap_angle(want.psi_cmd - psi), -math.radians(3) * dt, math.radians(3) * dt))
        p_own = p_own + v_n * dt
        for j, (_, _, _, turns) in enumerate(intruders):
            p_i[j] = p_i[j] + v_i[j] * dt
            chi_i[j] += dt * sum(rate for t_on, t_off, rate in turns if t_on <= t < t_off)
    return outs


@pytest.mark.parametrize(
    "name, intruders, holds",
    [
        # from our left, turning right toward our tail (a give-way turn) and then straight: we stand on
        ("gives_way", [([4500.0, -4500.0, 0.0], 0.5 * math.pi, 75.0, [(2.0, 9.0, math.radians(5.0))])], True),
        # from our left, 1200 m ahead of us on its line, turning right onto us: not giving way, we act
        ("turns_onto_us", [([5200.0, -4000.0, 0.0], 0.5 * math.pi, 75.0, [(2.0, 40.0, math.radians(1.5))])], False),
        # the same give-way turn beside a straight head-on intruder: we turn right for that one
        ("two", [([4500.0, -4500.0, 0.0], 0.5 * math.pi, 75.0, [(2.0, 9.0, math.radians(5.0))]),
                 ([9000.0, 300.0, 0.0], math.pi, 75.0, [])], False),
    ],
)  # fmt: skip
def test_daa_stage_with_turning_intruders_as_python(lib, monkeypatch, name, intruders, holds) -> None:
    """Intruders that turn, their slots shuffled at every sample, 0.5 s samples: the C stage's outputs and state
    (the tracks' positions, velocities, rates and first courses included) equal the Python's bit for bit at every
    sample, also after a restore of the C state mid-turn; the stand-on judgement of the manoeuvre is taken (a
    turning intruder on its turn, a turned one on its line) and decides as the rules say."""
    from fmu_src.mpc import resolution as res_mod

    judged = []
    judge = res_mod._others_give_way
    monkeypatch.setattr(res_mod, "_others_give_way", lambda *a: judged.append(judge(*a)) or judged[-1])
    outs = _fly_manoeuvring(lib, intruders, 160, 0.5, seed=len(name), restore_at=13)
    conflict = [o for o in outs if o.conflict]
    assert conflict, name
    if name != "two":  # the stand-on test met the manoeuvre, and judged it as the rule says
        assert holds in judged and all(o.ownship_role == 1 for o in conflict), (name, judged)
    moved = any(o.kind != 0 for o in outs)
    assert moved != holds, (name, judged)


def test_daa_stage_drops_the_held_class_with_the_traffic_as_python(lib) -> None:
    """The traffic leaves the slots mid-resolution for 3 samples and comes back: C equal to Python at every
    sample (the resolution and the held class end with the traffic, and the new conflict is classified anew)."""
    intruders = [([9000.0, 150.0, 0.0], [-75.0, 0.0, 0.0])]
    kinds, conflicts = _fly_encounter(lib, intruders, None, 120, unseen=range(20, 23))
    assert any(kinds[:20]) and not any(conflicts[20:23]) and any(conflicts[23:])


def test_daa_stage_skips_non_finite_inputs_with_the_python_message(lib) -> None:
    """A non-finite own velocity or altitude, intruder position or velocity, or wind: the mission's commands,
    and the Python's message; the state is untouched."""
    rng = np.random.default_rng(5)
    cases = 0
    for k in range(40):
        wind = rng.uniform(-10, 10, 3)
        v_n, psi, psi_cmd, z_target, p_n_z, obs = _random_encounter(rng, ["head_on", "from_right"], wind)
        bad = [math.nan, math.inf, -math.inf][k % 3]
        which = k % 5
        if which == 0:
            v_n = v_n.copy()
            v_n[k % 3] = bad
        elif which == 1:
            p_n_z = bad
        elif which == 2:
            obs.p[k % 2, k % 3] = bad
        elif which == 3:
            obs.v[k % 2, k % 3] = math.inf  # (a NaN speed is no traffic)
        else:
            wind = wind.copy()
            wind[k % 3] = bad
        py = _daa_stage()
        c = CDaa(lib, py)
        want = py.step(1.5, v_n, psi, psi_cmd, z_target, p_n_z, obs, wind)
        got = c.step(1.5, v_n, psi, psi_cmd, z_target, p_n_z, obs, wind)
        _compare_daa(got, want, k)
        assert got.has_message and "detect and avoid skipped this sample" in got.message.decode(), k
        assert same_bits(c.state(), np.zeros(DAA_STATE_LEN))
        cases += 1
    assert cases == 40


def test_daa_state_round_trip_and_refusals(lib) -> None:
    """get_state / set_state round trip, and a bad state refused with the field, the value and what is allowed."""
    c = CDaa(lib, _daa_stage())
    good = np.zeros(DAA_STATE_LEN)
    good[:9] = [1.0, 1.0, -1.0, 0.7, 1.0, 12.5, 1.0, 2.0, 2.0]
    assert c.set_state(good) == (0, "") and same_bits(c.state(), good)
    for i, value, text in [
        (0, 0.5, "detect and avoid active = 0.5: allowed the integers 0 .. 1"),
        (1, 4.0, "detect and avoid kind = 4.0: allowed the integers 0 .. 3"),
        (2, 2.0, "detect and avoid sense = 2.0: allowed the integers -1 .. 1"),
        (3, math.nan, "detect and avoid value = nan: must be finite"),
        (7, 6.0, "detect and avoid held class = 6.0: allowed the integers 0 .. 5"),
        (8, -1.0, "detect and avoid held role = -1.0: allowed the integers 0 .. 3"),
        (9, 9.0, "detect and avoid traffic tracks count = 9.0: allowed the integers 0 .. 8"),
        (9, 1.5, "detect and avoid traffic tracks count = 1.5: allowed the integers 0 .. 8"),
        (10, math.inf, "detect and avoid traffic tracks entry 1 = inf: must be finite"),
    ]:
        bad = good.copy()
        bad[i] = value
        rc, msg = c.set_state(bad)
        assert rc == -1 and msg == f"controller state: {text}", msg
        assert same_bits(c.state(), good)  # unchanged
    # one track: its flags must be 0 or 1; unused rows are not read
    one = good.copy()
    one[9:12] = [1.0, 3.5, 100.0]
    one[11 + 7] = 1.0
    assert c.set_state(one) == (0, "") and same_bits(c.state(), one)
    for col, what in ((7, "has-rate flag"), (9, "has-first-course flag")):
        bad = one.copy()
        bad[11 + col] = 0.5
        rc, msg = c.set_state(bad)
        want = f"controller state: detect and avoid traffic track 0 {what} = 0.5: allowed the integers 0 .. 1"
        assert rc == -1 and msg == want, msg
        assert same_bits(c.state(), one)


@pytest.mark.parametrize(
    "variant",
    [
        {"priority": (3,)},  # speed only: the speed band and its senses
        {"priority": (2, 1), "edge_margin": 0},
        {"priority": (3, 2, 1), "edge_margin": 3, "stand_on_time": 30.0},
        {"n_tracks": 90, "vs_step": 1.0, "gs_step": 2.0, "piece_dt": 2.0, "look_ahead": 60.0},
    ],
)
def test_daa_stage_with_other_layer_settings(lib, variant: dict) -> None:
    """The C takes every setting of the layer from its configuration: other priorities (speed first, vertical
    first), edge margins, stand-on times, grids, chords and look-ahead, on 120 random encounters each; the
    same outputs and state as the Python, bit for bit."""
    from fmu_src.mpc.resolution import ResolutionKind

    band_keys = {"n_tracks", "vs_step", "gs_step", "piece_dt", "look_ahead"}
    rng = np.random.default_rng(len(str(variant)))
    seen = set()
    for k in range(120):
        py = _daa_stage(bool(k % 2), **({"look_ahead": variant["look_ahead"]} if "look_ahead" in variant else {}))
        st = py.layer.settings
        bands = dataclasses.replace(st.bands, **{n: v for n, v in variant.items() if n in band_keys})
        kinds = tuple(ResolutionKind(v) for v in variant.get("priority", st.priority))
        rest = {n: v for n, v in variant.items() if n not in band_keys and n != "priority"}
        py.layer.settings = dataclasses.replace(st, bands=bands, priority=kinds, **rest)
        c = CDaa(lib, py)
        n = int(rng.choice([1, 2, 3]))
        geom = [GEOMETRIES[int(i)] for i in rng.integers(0, len(GEOMETRIES), n)]
        wind = None if k % 3 else rng.uniform(-15.0, 15.0, 3) * [1, 1, 0]
        v_n, psi, psi_cmd, z_target, p_n_z, obs = _random_encounter(rng, geom, wind)
        for j in range(3):  # three samples: the second and third hold (or leave) the first one's resolution
            obs.p[:] += (obs.v - v_n) * (0.0 if j == 0 else 1.0)  # one second on
            want = py.step(float(k + j), v_n, psi, psi_cmd, z_target, p_n_z, obs, wind)
            got = c.step(float(k + j), v_n, psi, psi_cmd, z_target, p_n_z, obs, wind)
            e, m = _compare_daa(got, want, (variant, k, j))
            assert e == m and same_bits(c.state(), daa_state_array(py.get_state())), (variant, k, j)
            seen.add(want.kind)
    allowed = {0, *variant.get("priority", (1, 2, 3))}
    assert seen <= allowed and len(seen) >= 2, seen


#: The DAA stage's inputs at t = 1.5 s of the Monte Carlo encounter where the two builds parted (issue 15:
#: benchmarks/native_agreement.py ISSUE_MODEL, seed 9, index 3; a crossing intruder that manoeuvres, 8 m/s of
#: wind), recorded from the pythonfmu run: the ownship climbs out of its vertical resolution, well clear is lost.
MC_TIE_SAMPLE = {
    "t": 1.5,
    "v_n": [81.84597233481706, 6.573727576617924, -6.989980529199551],
    "psi": -0.0042456212736190786,
    "psi_cmd": -0.08938432768872584,
    "z_target": -1000.0,
    "p_n_z": -1005.3314934513808,
    "p": [[49.417307475596445, -306.81415182561386, 11.32029871049383]],
    "v": [[62.7306858393523, 53.451929088219146, 3.611179744196197]],
    "wind": [7.580660385951581, 2.5560884399535997, 0.0],
    # No traffic tracks (recorded before they existed): the resolution is active, so the stand-on judgement
    # that reads them does not enter, and the sample's decision is the recovery's alone.
    "state": {"layer": [1.0, 2.0, 1.0, -6.5, 0.0, 0.0], "held": [3, 1], "tracks": [0.0] * tracks_mod.STATE_LEN},
}


def _mc_tie_step(lib, eps: float, rng, monkeypatch=None):
    """The sample of MC_TIE_SAMPLE, its inputs scaled by (1 + eps N(0, 1)) each, through the Python stage and
    the C stage (both from the recorded state): (Python's DaaCommands, C's, the Python Resolution)."""
    from fmu_src.mpc import resolution as res_mod

    s = MC_TIE_SAMPLE

    def f(a):
        return np.asarray(a, float) * (1.0 + eps * rng.standard_normal(np.shape(a)))

    args = (s["t"], f(s["v_n"]), float(f(s["psi"])), float(f(s["psi_cmd"])), s["z_target"], float(f(s["p_n_z"])))
    obs = _obstacles(f(s["p"]), f(s["v"]))
    wind = f(s["wind"])
    py = _daa_stage()
    py.set_state(s["state"])
    c = CDaa(lib, py)
    assert c.set_state(daa_state_array(py.get_state())) == (0, "")
    seen = []
    if monkeypatch is not None:
        resolve = res_mod.resolve
        monkeypatch.setattr(res_mod, "resolve", lambda *a: seen.append(resolve(*a)) or seen[-1])
    want = py.step(*args, obs, wind)
    got = c.step(*args, obs, wind)
    _compare_daa(got, want, eps)
    assert same_bits(c.state(), daa_state_array(py.get_state())), eps
    assert (got.psi_cmd, got.z_target) == (want.psi_cmd, want.z_target)  # bit-identical
    return want, got, (seen[0][0] if seen else None)


def test_daa_recovery_tie_of_the_monte_carlo_encounter_is_decided_alike(lib, monkeypatch) -> None:
    """The sample where the native and the pythonfmu controller parted (MC_TIE_SAMPLE): well clear is lost and
    the recovery runs, and every feasible track and speed candidate regains well clear at the same moment (the
    vertical violation ends alike for all of them): their regain times lie within 1e-12 s of each other, so only
    the last bits decided, and a 1e-15 relative change of the inputs picked 12 different candidates in 100.
    With the tie rule (resolution.RECOVERY_TIE) the recovery takes the smallest change among the ties, the
    mission's own track (the zero change of the first kind in the priority); C and Python are bit-identical on
    the sample and on 30 copies perturbed by 1e-13 to 1e-10 relative, and every copy takes that candidate."""
    from fmu_src.mpc.resolution import ResolutionKind

    rng = np.random.default_rng(15)
    want, _, res = _mc_tie_step(lib, 0.0, rng, monkeypatch)
    trk, gsb = res.bands.track, res.bands.ground_speed
    assert res.recovery and res.conflict and res.time_to_lowc == 0.0 and res.kind == ResolutionKind.HEADING
    for band in (trk, gsb):  # the tie: one regain time for every feasible candidate of the two bands
        t = band.t_regain[band.feasible]
        assert t.size >= 50 and 0.0 < t.min() and t.max() - t.min() <= 1e-12, (t.min(), t.max())
    assert res.track_ref == pytest.approx(float(trk.values[0]), abs=1e-15)  # the mission's track
    assert want.kind == ResolutionKind.HEADING and want.psi_cmd == res.heading_ref
    for k in range(30):
        eps = [1e-13, 1e-12, 1e-11, 1e-10][k % 4]
        other, _, _ = _mc_tie_step(lib, eps, rng)
        assert other.kind == want.kind and abs(other.psi_cmd - want.psi_cmd) <= 1e-7, (k, eps, other.psi_cmd)


def test_daa_stage_puts_the_rules_of_several_intruders_first_as_python(lib, monkeypatch) -> None:
    """Several intruders in conflict and no manoeuvre free under all their rules at once (the rule-keeping recovery,
    ``resolution._rule_keeping_recovery``): the C stage against DaaStage.step on 120 seeded one-sample encounters of
    two to four intruders (head-on, from either side, overtaken, in calm air and wind), and flown over 120 samples
    of 1 s through the shipped three_intruders geometry (the reference held from sample to sample, the C stage
    restored from its state on the way). Discrete outputs equal, references and state bit-identical, and the
    rule-keeping choice taken in both sets."""
    from fmu_src.mpc import resolution as res_mod

    taken = []
    keep = res_mod._rule_keeping_recovery
    monkeypatch.setattr(res_mod, "_rule_keeping_recovery", lambda *a: taken.append(keep(*a)) or taken[-1])
    rng = np.random.default_rng(14)
    stages = {air: _daa_stage(air) for air in (True, False)}
    exact = total = 0
    for k in range(120):
        n = int(rng.integers(2, 5))
        kinds = [str(g) for g in rng.choice(["head_on", "from_right", "from_left", "overtaken"], n)]
        wind = None if k % 3 == 0 else rng.uniform(-15.0, 15.0, 3) * [1, 1, 0.0]
        v_n, psi, psi_cmd, z_target, p_n_z, obs = _random_encounter(rng, kinds, wind)
        py = stages[bool(k % 2)]
        py.reset()
        c = CDaa(lib, py)
        want = py.step(float(k), v_n, psi, psi_cmd, z_target, p_n_z, obs, wind)
        got = c.step(float(k), v_n, psi, psi_cmd, z_target, p_n_z, obs, wind)
        e, m = _compare_daa(got, want, (k, kinds))
        assert same_bits(c.state(), daa_state_array(py.get_state())), k
        exact, total = exact + e, total + m
    one_sample = sum(x is not None for x in taken)
    print(f"rule-keeping recovery taken in {one_sample} of 120 samples, {exact} of {total} references bit-identical")
    assert one_sample >= 10, one_sample
    assert exact == total
    taken.clear()
    three = [([9000.0, 0.0, 0.0], [-75.0, 0.0, 0.0]), ([5250.0, -4900.0, 0.0], [0.0, 70.0, 0.0]),
             ([3750.0, 3250.0, 0.0], [0.0, -65.0, 0.0])]  # fmt: skip
    kinds, conflicts = _fly_encounter(lib, three, None, 120, restore_at=20)
    print(f"three_intruders flown: the rule-keeping recovery taken in {sum(x is not None for x in taken)} samples")
    assert sum(x is not None for x in taken) >= 5 and any(conflicts) and any(kinds)
