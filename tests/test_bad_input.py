"""Malformed scenarios and damaged weight files: one error line, exit code 2, no traceback.

Every case is generated here, deterministically (fixed seeds): each field of a valid
scenario with wrong types, out-of-range, non-finite, huge and negative values; names
that would escape the results folder; bad encodings, nesting, truncation, unknown keys;
and weight files that are truncated, empty, bit-flipped, bare ``.npy``, decompression
bombs, with wrong shapes, non-finite or huge values, or pickled object arrays.

The bulk goes through the CLI in-process (``orchestrator.cli.main`` and
``fmu_src.export.main`` with stderr captured); a few real subprocesses prove the same end
to end. Each case asserts: exit code 2, exactly one line on stderr that names the file
(and the field, where there is one), no "Traceback", and nothing built or written.
"""

from __future__ import annotations

import copy
import gzip
import io
import json
import math
import os
import subprocess
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fmu_src import export as fmu_build
from fmu_src.mpc.nn import DEFAULT_WEIGHTS, LIMITS, NnModel, NnWeightsError
from orchestrator import cli
from orchestrator.scenario import MAX_AIRCRAFT, MAX_NAME_LENGTH, MAX_OBJECTS, MAX_STEPS, ScenarioError, load_scenario

ROOT = Path(__file__).resolve().parents[1]

# --- a minimal TOML writer (inline tables only), enough for the generated scenarios -----------


@dataclass(frozen=True)
class Raw:
    """TOML text inserted verbatim (a datetime, an integer beyond 64 bits, ...)."""

    text: str


def toml_value(v: Any) -> str:
    """One TOML value, inline."""
    if isinstance(v, Raw):
        return v.text
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # JSON's escapes are valid TOML basic-string escapes
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{toml_key(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def toml_key(k: str) -> str:
    """A TOML key, bare when possible."""
    return k if k and all(c.isascii() and (c.isalnum() or c in "_-") for c in k) else json.dumps(k)


def toml_document(d: dict) -> str:
    """A document of ``key = value`` lines; ``aircraft`` last, so that any truncation breaks it."""
    keys = sorted(d, key=lambda k: k == "aircraft")
    return "".join(f"{toml_key(k)} = {toml_value(d[k])}\n" for k in keys)


# --- the valid base scenario and its mutations -----------------------------------------------


def base() -> dict:
    """A valid scenario with every kind of field (checked by test_base_scenario_is_valid)."""
    return {
        "name": "base",
        "description": "generated",
        "simulation": {
            "stop_time": 20.0,
            "step": 0.1,
            "ordering": "jacobi",
            "plant": "python",
            "safety_distance": 150.0,
        },
        "intruder": [{"name": "bandit", "position_ned": [6000.0, 0.0, -1000.0], "velocity_ned": [-75.0, 0.0, 0.0]}],
        "obstacle": [
            {
                "name": "tower",
                "kind": "cylinder",
                "position_ned": [3000.0, 500.0, 0.0],
                "radius": 50.0,
                "velocity_ned": [0.0, 0.0, 0.0],
            }
        ],
        "aircraft": [
            {
                "name": "uav1",
                "position_ned": [0.0, 0.0, -1000.0],
                "speed": 75.0,
                "heading_deg": 0.0,
                "avoid": True,
                "sees": ["bandit", "tower"],
                "waypoints_ned": [[4000.0, 0.0, -1000.0], [4000.0, 4000.0, -1200.0]],
                "controller": {"speed_cmd": 75.0, "horizon_steps": 30},
                "plant": {"wind_n_x": 0.0},
            }
        ],
    }


@dataclass
class Case:
    """A malformed scenario: the file's bytes and what its error line must contain."""

    id: str
    content: bytes
    expect: str  # a substring of the error line (the field, or the kind of problem)
    loader: bool = True  # False: valid for the loader, refused by the CLI's checks before any build


def _set(d: dict, path: tuple, value: Any) -> dict:
    d = copy.deepcopy(d)
    node = d
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return d


def _delete(d: dict, path: tuple) -> dict:
    d = copy.deepcopy(d)
    node = d
    for p in path[:-1]:
        node = node[p]
    del node[path[-1]]
    return d


def _field_name(path: tuple) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out


def _doc(d: dict) -> bytes:
    return toml_document(d).encode("utf-8")


#: Values that no number field accepts: wrong types, non-finite, huge.
NOT_NUMBERS = [
    ("str", "1.0"),
    ("bool", True),
    ("list", [1.0]),
    ("table", {"a": 1.0}),
    ("datetime", Raw("1979-05-27T07:32:00Z")),
    ("nan", float("nan")),
    ("inf", float("inf")),
    ("-inf", float("-inf")),
    ("1e300", 1e300),
    ("-1e300", -1e300),
    ("int_10e400", Raw("1" + "0" * 400)),
]

#: Number fields, with values beyond their range (negative, zero, too small, too large).
NUMBER_FIELDS: list[tuple[tuple, list[float]]] = [
    (("simulation", "stop_time"), [-5.0, 0.0, 1e9]),
    (("simulation", "step"), [-0.1, 0.0, 1e-300, 1e-4, 11.0]),
    (("simulation", "safety_distance"), [-1.0, 1e5]),
    (("simulation", "safety_height"), [-1.0, 1e5]),
    (("aircraft", 0, "speed"), [0.0, -75.0, 49.0, 101.0, 400.0]),
    (("aircraft", 0, "heading_deg"), [-361.0, 720.0]),
    (("aircraft", 0, "position_ned", 0), [2e6, -2e6]),
    (("aircraft", 0, "position_ned", 1), [1e7]),
    (("aircraft", 0, "position_ned", 2), [-5e6]),
    (("aircraft", 0, "waypoints_ned", 0, 0), [3e6]),
    (("aircraft", 0, "waypoints_ned", 1, 2), [-1e7]),
    (("aircraft", 0, "controller", "speed_cmd"), [0.0, 40.0, 120.0, 1000.0]),
    (("aircraft", 0, "controller", "horizon_steps"), [1, 1.5, -3]),
    (("aircraft", 0, "plant", "wind_n_x"), [-1e9, 1e9]),
    (("intruder", 0, "position_ned", 0), [5e6]),
    (("intruder", 0, "velocity_ned", 0), [-301.0, 1e300]),
    (("intruder", 0, "velocity_ned", 1), [400.0]),
    (("obstacle", 0, "position_ned", 1), [-9e6]),
    (("obstacle", 0, "radius"), [-1.0, 2e5]),
    (("obstacle", 0, "velocity_ned", 2), [350.0]),
]


def scenario_cases() -> list[Case]:
    """Every malformed scenario (deterministic)."""
    b = base()
    cases: list[Case] = []

    def add(cid: str, d: dict | bytes, expect: str) -> None:
        cases.append(Case(cid, d if isinstance(d, bytes) else _doc(d), expect))

    # Number fields: wrong types and non-finite values, then out-of-range values.
    for path, bad in NUMBER_FIELDS:
        name = _field_name(path)
        for tag, v in NOT_NUMBERS:
            add(f"{name}={tag}", _set(b, path, v), name)
        for v in bad:
            add(f"{name}={v!r}", _set(b, path, v), name)
            if path[-1] == "speed_cmd" and 1.0 <= v <= 400.0:  # in the table's range, outside the band:
                cases[-1].loader = False  # the controller FMU checks it too (tests/test_closed_loop.py)
    # Vectors of the wrong length or type.
    for path in (("aircraft", 0, "position_ned"), ("intruder", 0, "velocity_ned"), ("obstacle", 0, "position_ned")):
        name = _field_name(path)
        for tag, v in (
            ("len2", [1.0, 2.0]),
            ("len4", [1.0, 2.0, 3.0, 4.0]),
            ("str", "0,0,0"),
            ("empty", []),
            ("num", 5.0),
        ):
            add(f"{name}={tag}", _set(b, path, v), name)
    # The speed envelope: an intruder faster than 300 m/s in total, the band moved past the speed.
    add(
        "intruder_speed_norm",
        _set(b, ("intruder", 0, "velocity_ned"), [-250.0, 250.0, 0.0]),
        "intruder[0].velocity_ned",
    )
    add("band_above_speed", _set(b, ("aircraft", 0, "controller"), {"speed_min": 80.0, "speed_cmd": 90.0}), "speed")
    add("band_inverted", _set(b, ("aircraft", 0, "controller"), {"speed_min": 90.0, "speed_max": 60.0}), "speed")
    # Time grid: too many steps (the MemoryError case), stop time below the step.
    add("steps_over_bound", _set(b, ("simulation",), {"stop_time": 1e5, "step": 0.5}), "at most 100000 steps")
    add("huge_grid", _set(b, ("simulation",), {"stop_time": 1e12, "step": 0.001}), "simulation.stop_time")
    add("stop_below_step", _set(b, ("simulation",), {"stop_time": 0.05, "step": 0.1}), "simulation.stop_time")
    # Scenario names: traversal, separators, control characters, length, types.
    for tag, v in (
        ("abs", "/tmp/x"),
        ("up", "../x"),
        ("dotdot", ".."),
        ("dot", "."),
        ("hidden", ".x"),
        ("sep", "a/b"),
        ("backslash", "a\\b"),
        ("nul", "a\0b"),
        ("newline", "a\nb"),
        ("space", "a b"),
        ("empty", ""),
        ("long65", "x" * (MAX_NAME_LENGTH + 1)),
        ("long300", "x" * 300),
        ("unicode", "ünï"),
        ("int", 5),
        ("list", ["a"]),
    ):
        add(f"name={tag}", _set(b, ("name",), v), "'name'")
    # Aircraft and object names (they become file names and instance names).
    for tag, v in (
        ("sep", "a/b"),
        ("dotdot", ".."),
        ("digit", "1uav"),
        ("dash", "uav-1"),
        ("nul", "u\0"),
        ("long", "u" * 300),
        ("empty", ""),
        ("int", 7),
    ):
        add(f"aircraft.name={tag}", _set(b, ("aircraft", 0, "name"), v), "aircraft[0].name")
        add(f"intruder.name={tag}", _set(b, ("intruder", 0, "name"), v), "intruder[0].name")
    two = _set(
        b, ("aircraft",), b["aircraft"] + [dict(copy.deepcopy(b["aircraft"][0]), position_ned=[0, 3000.0, -1000])]
    )
    two["aircraft"][1].pop("sees")
    add("aircraft_duplicate", two, "aircraft[1].name")
    add("aircraft_duplicate_case", _set(two, ("aircraft", 1, "name"), "UAV1"), "ignoring case")
    add("object_same_as_aircraft", _set(b, ("intruder", 0, "name"), "uav1"), "intruder[0].name")
    # Choices and booleans.
    for path, values in (
        (("simulation", "ordering"), ["random", "", 1, ["jacobi"]]),
        (("simulation", "plant"), ["fmi", True]),
        (("obstacle", 0, "kind"), ["cube", 0]),
        (("aircraft", 0, "avoid"), [1, "true", "yes"]),
    ):
        for v in values:
            add(f"{_field_name(path)}={v!r}", _set(b, path, v), _field_name(path))
    # Text fields.
    add("description=int", _set(b, ("description",), 5), "description")
    add("description=long", _set(b, ("description",), "d" * 5000), "description")
    # sees: wrong types, unknown names, itself.
    for tag, v in (("str", "bandit"), ("ints", [1]), ("ghost", ["ghost"]), ("self", ["uav1"]), ("many", ["x"] * 200)):
        add(f"sees={tag}", _set(b, ("aircraft", 0, "sees"), v), "aircraft[0].sees")
    # Waypoints: too many, repeated, wrong types, wrong shapes.
    add(
        "waypoints=17",
        _set(b, ("aircraft", 0, "waypoints_ned"), [[1000.0 * (i + 1), 0.0, -1000.0] for i in range(17)]),
        "at most 16",
    )
    add(
        "waypoints=repeated",
        _set(b, ("aircraft", 0, "waypoints_ned"), [[1e3, 0, -1e3], [1e3, 0.5, -1.2e3]]),
        "waypoints_ned[1]",
    )
    add("waypoints=str", _set(b, ("aircraft", 0, "waypoints_ned"), "none"), "waypoints_ned")
    add("waypoints=flat", _set(b, ("aircraft", 0, "waypoints_ned"), [1.0, 2.0, 3.0]), "waypoints_ned[0]")
    add("waypoints=table", _set(b, ("aircraft", 0, "waypoints_ned"), {"a": [1, 2, 3]}), "waypoints_ned")
    # Structure: unknown keys at every level, missing required keys, wrong containers, counts.
    for path in (
        (),
        ("simulation",),
        ("aircraft", 0),
        ("aircraft", 0, "controller"),
        ("aircraft", 0, "plant"),
        ("intruder", 0),
        ("obstacle", 0),
    ):
        key_path = path + ("bogus_key",)
        add(f"unknown@{_field_name(path) or 'top'}", _set(b, key_path, 1.0), "bogus_key")
    add("unknown_long_key", _set(b, ("k" * 5000,), 1), "unknown key")
    add("unknown_huge_value", _set(b, ("junk",), list(range(50_000))), "junk")
    add("reserved_wp_count", _set(b, ("aircraft", 0, "controller", "wp_count"), 3), "wp_count")
    add("reserved_wp00", _set(b, ("aircraft", 0, "controller", "wp00_n_x"), 3.0), "wp00_n_x")
    add("reserved_plant_state", _set(b, ("aircraft", 0, "plant", "p_n_x_0"), 3.0), "p_n_x_0")
    for path in (
        ("aircraft",),
        ("aircraft", 0, "position_ned"),
        ("aircraft", 0, "waypoints_ned"),
        ("intruder", 0, "velocity_ned"),
        ("intruder", 0, "position_ned"),
        ("obstacle", 0, "radius"),
    ):
        add(f"missing:{_field_name(path)}", _delete(b, path), path[-1])
    add("heading_both", _set(b, ("aircraft", 0, "heading"), 0.0), "heading_deg")
    add("aircraft=[]", _set(b, ("aircraft",), []), "aircraft")
    add("aircraft=table", _set(b, ("aircraft",), {"name": "uav1"}), "aircraft")
    add("aircraft=[1]", _set(b, ("aircraft",), [1]), "aircraft[0]")
    add("intruder=table", _set(b, ("intruder",), {"name": "x"}), "intruder")
    add("simulation=number", _set(b, ("simulation",), 3), "simulation")
    add("controller=list", _set(b, ("aircraft", 0, "controller"), [1]), "aircraft[0].controller")
    many = [
        dict(copy.deepcopy(b["aircraft"][0]), name=f"u{i}", position_ned=[0.0, 1000.0 * i, -1000.0])
        for i in range(MAX_AIRCRAFT + 1)
    ]
    for a in many:
        a.pop("sees")
    add("aircraft_too_many", _set(b, ("aircraft",), many), f"at most {MAX_AIRCRAFT} aircraft")
    objs = [
        {"name": f"o{i}", "position_ned": [5000.0, 400.0 * i, -1000.0], "radius": 1.0} for i in range(MAX_OBJECTS + 1)
    ]
    add("objects_too_many", _set(b, ("obstacle",), objs), f"at most {MAX_OBJECTS}")
    # Initial separation.
    add(
        "intruder_inside_safety",
        _set(b, ("intruder", 0, "position_ned"), [100.0, 0.0, -1000.0]),
        "inside the safety distance",
    )
    add(
        "obstacle_inside_safety",
        _set(b, ("obstacle", 0, "position_ned"), [0.0, 120.0, 0.0]),
        "inside the safety distance",
    )

    # --- whole files: encodings, syntax, nesting, size, truncation ---------------------------
    text = toml_document(b)
    rng = np.random.default_rng(20240611)
    add("latin1", text.replace("generated", "généré").encode("latin-1"), "not UTF-8")
    add("utf16le_bom", text.encode("utf-16"), "UTF-16")
    add("utf16be", b"\xfe\xff" + text.encode("utf-16-be"), "UTF-16")
    add("utf32", text.encode("utf-32"), "not UTF-8")
    add("gzip", gzip.compress(text.encode(), mtime=0), "gzip")
    add("zip", b"PK\x03\x04" + bytes(rng.integers(0, 256, 200, dtype=np.uint8)), "not UTF-8")
    add("elf", b"\x7fELF\x02\x01\x01" + bytes(range(128, 256)), "not UTF-8")
    for i in range(6):
        add(f"random_binary_{i}", b"\xff" + bytes(rng.integers(0, 256, 64 << i, dtype=np.uint8)), "not UTF-8")
    add("nul_bytes", text.encode()[:40] + b"\0\0\0" + text.encode()[40:], "not valid TOML")
    add("empty_file", b"", "aircraft")
    add("whitespace_file", b"   \n\n\t\n", "aircraft")
    add("bom_then_garbage", b"\xef\xbb\xbf\xef\xbb\xbfname = 1", "not valid TOML")
    add("syntax_unterminated", b'name = "abc\n', "not valid TOML")
    add("syntax_duplicate_key", b'name = "a"\nname = "b"\n', "not valid TOML")
    add("syntax_bare_word", b"this is not toml\n", "not valid TOML")
    add("too_large", b"# " + b"x" * (1 << 20) + b"\n" + text.encode(), "at most 1048576 bytes")
    for depth in (9, 50, 1000, 100_000):
        add(f"nested_arrays_{depth}", ("x = " + "[" * depth + "]" * depth + "\n").encode(), "nested")
    add("nested_inline_tables_1000", ("x = " + "{a = " * 1000 + "1" + "}" * 1000 + "\n").encode(), "nested")
    add("nested_dotted_keys_1000", ("a" + ".a" * 1000 + " = 1\n").encode(), "nested")
    add("nested_table_header_1000", ("[a" + ".a" * 1000 + "]\nb = 1\n").encode(), "nested")
    add("nested_in_field", _set(b, ("aircraft", 0, "waypoints_ned"), [[[[[[[[[1.0]]]]]]]]]), "nested")
    data = text.encode()
    for p in sorted({0, 1, len(data) // 2, *rng.integers(2, len(data) - 2, 12).tolist(), len(data) - 2}):
        add(f"truncated_at_{p}", data[:p], "")  # the message depends on the cut: syntax or a missing field
    return cases


SCENARIO_CASES = scenario_cases()


def test_base_scenario_is_valid(tmp_path: Path) -> None:
    path = tmp_path / "base.toml"
    path.write_bytes(_doc(base()))
    scn = load_scenario(path)
    assert scn.name == "base" and len(scn.objects) == 2 and len(scn.aircraft[0].waypoints_ned) == 2


def test_enough_cases_and_every_id_unique() -> None:
    assert len(SCENARIO_CASES) >= 300
    assert len({c.id for c in SCENARIO_CASES}) == len(SCENARIO_CASES)


def _one_line(err: str) -> str:
    lines = err.strip("\n").split("\n")
    assert len(lines) == 1, err
    return lines[0]


@pytest.mark.parametrize("case", SCENARIO_CASES, ids=[c.id[:60] for c in SCENARIO_CASES])
def test_malformed_scenario_is_one_error_line(case: Case, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "case.toml"
    path.write_bytes(case.content)
    dist, out = tmp_path / "dist", tmp_path / "out"
    code = cli.main(["run", str(path), "--dist", str(dist), "--out", str(out), "--no-plots", "--quiet"])
    captured = capsys.readouterr()
    assert code == 2, captured
    line = _one_line(captured.err)
    assert "Traceback" not in captured.out + captured.err
    assert line.startswith("uavmpc run: error: ")
    assert str(path) in line  # names the file
    assert case.expect in line, line  # names the field or the problem
    assert not dist.exists() and not out.exists()  # rejected at load time: nothing built, nothing written
    if case.loader:
        with pytest.raises(ScenarioError):  # the loader itself raises its own error type
            load_scenario(path)
    else:
        load_scenario(path)


@pytest.mark.parametrize(
    ("argv", "expect"),
    [
        (["--stop-time", "-5"], "--stop-time"),
        (["--stop-time", "nan"], "--stop-time"),
        (["--stop-time", "inf"], "--stop-time"),
        (["--stop-time", "0"], "--stop-time"),
        (["--stop-time", "1e300"], f"at most {MAX_STEPS} steps"),
        (["--stop-time", "0.01"], "must be >= the step"),
        (["--stop-time", "abc"], "--stop-time"),
        (["--set", "speed_cmd=nan"], "speed_cmd"),
        (["--set", "speed_cmd=inf"], "speed_cmd"),
        (["--set", "speed_cmd=99.5", "--set", "speed_max=90"], "speed_max"),
        (["--set", "horizon_steps=2.5"], "integer"),
        (["--set", "wp00_n_x=1"], "mission"),
        (["--set", "nonsense"], "NAME=VALUE"),
        (["--set", "speed_cmd=fast"], "not a number"),
        (["--plant", "fmi"], "--plant"),
        (["--ordering", "random"], "--ordering"),
    ],
)
def test_bad_cli_overrides(argv: list[str], expect: str, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    dist, out = tmp_path / "dist", tmp_path / "out"
    code = cli.main(["run", "default", "--dist", str(dist), "--out", str(out), *argv])
    captured = capsys.readouterr()
    assert code == 2
    line = _one_line(captured.err)
    assert "Traceback" not in captured.err and expect in line, line
    assert not dist.exists() and not out.exists()


def test_results_folder_that_is_not_results_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "out"
    (out / "default").mkdir(parents=True)
    (out / "default" / "notes.txt").write_text("mine")
    code = cli.main(["run", "default", "--dist", str(tmp_path / "dist"), "--out", str(out)])
    line = _one_line(capsys.readouterr().err)
    assert code == 2 and "notes.txt" in line and "another --out" in line
    assert (out / "default" / "notes.txt").read_text() == "mine" and not (tmp_path / "dist").exists()


@pytest.mark.parametrize("argv", [["--wind", "500"], ["--wind", "nan"], ["--wind", "20", "--wind-from", "inf"]])
def test_a_bad_suite_wind_is_one_line_before_any_build(
    tmp_path: Path, capsys: pytest.CaptureFixture, argv: list[str]
) -> None:
    code = cli.main(["suite", "--only", "head_on", "--dist", str(tmp_path / "dist"), "--out", str(tmp_path), *argv])
    line = _one_line(capsys.readouterr().err)
    assert code == 2 and "--wind/--wind-from" in line and "m/s" in line
    assert not (tmp_path / "dist").exists()


def test_unknown_option_is_one_line(capsys: pytest.CaptureFixture) -> None:
    assert cli.main(["run", "--no-such-option"]) == 2
    assert "--no-such-option" in _one_line(capsys.readouterr().err)


# --- damaged weight files ------------------------------------------------------------------------


def _shipped_fields() -> dict[str, np.ndarray]:
    with np.load(DEFAULT_WEIGHTS, allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files}


def _savez(path: Path, fields: dict[str, np.ndarray], compress: bool = True) -> Path:
    (np.savez_compressed if compress else np.savez)(path, **fields)
    return path


def _changed(path: Path, **changes: Any) -> Path:
    fields = _shipped_fields()
    for k, v in changes.items():
        if v is None:
            fields.pop(k)
        else:
            fields[k] = v
    return _savez(path, fields)


def _stream_member(zf: zipfile.ZipFile, name: str, shape: tuple, nbytes: int) -> None:
    """Write a member of ``nbytes`` zero bytes after an .npy header, in chunks (no large buffer)."""
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": shape})
    info = zipfile.ZipInfo(name)
    info.compress_type = zipfile.ZIP_DEFLATED  # a ZipInfo is stored uncompressed unless told
    with zf.open(info, "w", force_zip64=True) as f:
        f.write(header.getvalue())
        chunk = bytes(1 << 22)
        left = nbytes
        while left > 0:
            f.write(chunk[: min(left, len(chunk))])
            left -= len(chunk)


def _bomb(path: Path, member: str, shape: tuple, replace: bool) -> Path:
    """The shipped fields plus (or with ``member`` replaced by) a highly compressed zero member."""
    fields = _shipped_fields()
    if replace:
        fields.pop(member[:-4])
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for k, v in fields.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, v, allow_pickle=False)
            zf.writestr(f"{k}.npy", buf.getvalue())
        _stream_member(zf, member, shape, math.prod(shape) * 8)
    return path


def _member_data_offsets(path: Path) -> list[tuple[str, int, int]]:
    """(name, start, length) of every member's compressed data in the file."""
    out = []
    raw = path.read_bytes()
    with zipfile.ZipFile(path) as zf:
        for info in zf.infolist():
            h = info.header_offset
            n_name = int.from_bytes(raw[h + 26 : h + 28], "little")
            n_extra = int.from_bytes(raw[h + 28 : h + 30], "little")
            out.append((info.filename, h + 30 + n_name + n_extra, info.compress_size))
    return out


def weight_cases(folder: Path) -> list[tuple[str, Path, str]]:
    """Every damaged weights file: (id, path, substring the message must contain)."""
    folder.mkdir(parents=True, exist_ok=True)
    good = folder / "good.npz"
    good.write_bytes(DEFAULT_WEIGHTS.read_bytes())
    raw = good.read_bytes()
    rng = np.random.default_rng(77)
    cases: list[tuple[str, Path, str]] = []

    def add(cid: str, path: Path, expect: str) -> None:
        cases.append((cid, path, expect))

    def write(name: str, content: bytes) -> Path:
        p = folder / name
        p.write_bytes(content)
        return p

    add("empty", write("empty.npz", b""), "not an .npz")
    for p in sorted({1, 22, 100, len(raw) // 3, len(raw) // 2, len(raw) - 23, len(raw) - 1}):
        add(f"truncated_{p}", write(f"trunc_{p}.npz", raw[:p]), "trunc_")
    members = _member_data_offsets(good)
    picks = rng.choice(len(members), 8, replace=False)
    for j in picks:
        name, start, length = members[int(j)]
        flipped = bytearray(raw)
        pos = start + int(rng.integers(0, length))
        flipped[pos] ^= 1 << int(rng.integers(0, 8))
        add(f"bitflip_{name}", write(f"flip_{name}.npz", bytes(flipped)), "flip_")
    eocd = raw.rfind(b"PK\x05\x06")
    flipped = bytearray(raw)
    flipped[eocd] ^= 0x40
    add("bitflip_directory_end", write("flip_eocd.npz", bytes(flipped)), "not an .npz")
    npy = io.BytesIO()
    np.save(npy, _shipped_fields()["W0"])
    add("bare_npy", write("bare.npy", npy.getvalue()), "bare .npy")
    npy = io.BytesIO()
    np.save(npy, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    add("bare_npy_pickled", write("bare_obj.npy", npy.getvalue()), "bare .npy")
    add("text_file", write("text.npz", b"not a zip file at all\n" * 10), "not an .npz")
    add("gzip_file", write("gz.npz", gzip.compress(raw, mtime=0)), "not an .npz")
    # Pickled object arrays inside the archive (np.savez pickles object arrays by default).
    add("pickled_kind", _changed(folder / "obj_kind.npz", kind=np.array(["residual"], dtype=object)), "object arrays")
    add("pickled_W0", _changed(folder / "obj_W0.npz", W0=np.empty((14, 32), dtype=object)), "'W0'")
    # Decompression bombs: an unused member and a known one, far beyond the caps, and many members.
    add("bomb_unused_member", _bomb(folder / "bomb_unused.npz", "W3.npy", (32 << 20,), replace=False), "uncompressed")
    add("bomb_known_member", _bomb(folder / "bomb_info.npz", "info_json.npy", (32 << 20,), replace=True), "'info_json'")
    add("bomb_unknown_member", _bomb(folder / "bomb_junk.npz", "junk.npy", (1 << 10,), replace=False), "'junk.npy'")
    add("hidden_layer_134MB", _bomb(folder / "huge_layer.npz", "W0.npy", (14, 1_200_000), replace=True), "'W0'")
    with zipfile.ZipFile(folder / "many.npz", "w") as zf:
        for i in range(LIMITS["members"] + 1):
            zf.writestr(f"m{i}.npy", b"")
    add("too_many_members", folder / "many.npz", "members")
    add("member_path", _rewrite_member_name(good, folder / "path.npz", "W0.npy", "../W0.npy"), "../W0.npy")
    big = folder / "big_file.npz"
    with open(big, "wb") as fh:
        fh.write(raw)
        fh.truncate(LIMITS["file_bytes"] + 1)
    add("file_too_large", big, "bytes")
    # Wrong shapes and structure.
    f = _shipped_fields()
    add("W0_shape", _changed(folder / "w0_shape.npz", W0=np.zeros((3, 3))), "'W0'")
    add("b0_shape", _changed(folder / "b0_shape.npz", b0=np.zeros(31)), "'b0'")
    add("W1_missing", _changed(folder / "w1_missing.npz", W1=None), "'W1' is missing")
    add("W0_int", _changed(folder / "w0_int.npz", W0=f["W0"].astype(np.int64)), "'W0'")
    add("layers_first", _changed(folder / "ls_first.npz", layer_sizes=np.array([13, 32, 6])), "layer_sizes")
    add("layers_2d", _changed(folder / "ls_2d.npz", layer_sizes=np.array([[14, 32, 6]])), "layer_sizes")
    add("layers_float", _changed(folder / "ls_float.npz", layer_sizes=np.array([14.0, 32.0, 6.0])), "layer_sizes")
    add("layers_wide", _changed(folder / "ls_wide.npz", layer_sizes=np.array([14, 4096, 6])), "layer_sizes")
    add("layers_deep", _changed(folder / "ls_deep.npz", layer_sizes=np.array([14] + [32] * 6 + [6])), "layer_sizes")
    add("layers_extra_W", _changed(folder / "ls_extra.npz", W2=np.zeros((6, 6)), b2=np.zeros(6)), "W2")
    add("in_mean_shape", _changed(folder / "im_shape.npz", in_mean=np.zeros(13)), "'in_mean'")
    # Non-finite values.
    for name in ("W0", "b1", "in_mean", "in_std", "out_mean", "out_std"):
        arr = f[name].copy()
        arr.flat[int(rng.integers(0, arr.size))] = [np.nan, np.inf, -np.inf][int(rng.integers(0, 3))]
        add(f"nonfinite_{name}", _changed(folder / f"nf_{name}.npz", **{name: arr}), f"'{name}")
    # Magnitudes outside the stated limits.
    add("out_std_1e300", _changed(folder / "os_big.npz", out_std=np.full(6, 1e300)), "out_std[0]")
    add("out_std_zero", _changed(folder / "os_zero.npz", out_std=np.zeros(6)), "out_std[0]")
    add("out_std_negative", _changed(folder / "os_neg.npz", out_std=-f["out_std"]), "out_std[0]")
    add("out_mean_1e4", _changed(folder / "om_big.npz", out_mean=np.full(6, 1e4)), "out_mean[0]")
    add("b1_1e6", _changed(folder / "b1_big.npz", b1=np.full(6, 1e6)), "'b1'")
    add("W0_1e4", _changed(folder / "w0_big.npz", W0=f["W0"] * 1e4), "'W0'")
    add("in_std_tiny", _changed(folder / "is_tiny.npz", in_std=np.full(14, 1e-300)), "in_std[0]")
    add("in_std_huge", _changed(folder / "is_huge.npz", in_std=np.full(14, 1e12)), "in_std[0]")
    add("in_mean_huge", _changed(folder / "im_huge.npz", in_mean=np.full(14, 1e300)), "in_mean[0]")
    # Metadata.
    params = json.loads(str(f["params_json"]))
    add("params_not_json", _changed(folder / "pj_bad.npz", params_json=np.array("{mass: 1")), "params_json")
    add(
        "params_mass_negative",
        _changed(folder / "pj_neg.npz", params_json=np.array(json.dumps(params | {"mass": -5.0}))),
        "params_json.mass",
    )
    add(
        "params_mass_nan",
        _changed(folder / "pj_nan.npz", params_json=np.array(json.dumps(params | {"mass": float("nan")}))),
        "params_json.mass",
    )
    add(
        "params_unknown",
        _changed(folder / "pj_unk.npz", params_json=np.array(json.dumps(params | {"wings": 2}))),
        "params_json",
    )
    add(
        "params_nested",
        _changed(folder / "pj_deep.npz", params_json=np.array("[" * 100_000 + "]" * 100_000)),
        "params_json",
    )
    add("info_nested", _changed(folder / "ij_deep.npz", info_json=np.array("[" * 100_000 + "]" * 100_000)), "info_json")
    add("info_not_object", _changed(folder / "ij_list.npz", info_json=np.array("[1, 2]")), "info_json")
    add("kind_unknown", _changed(folder / "kind.npz", kind=np.array("hybrid")), "'kind'")
    add("kind_number", _changed(folder / "kind_num.npz", kind=np.array(3)), "'kind'")
    add("activation_relu", _changed(folder / "act.npz", activation=np.array("relu")), "'activation'")
    add("format_other", _changed(folder / "fmt.npz", format=np.array("something-else")), "'format'")
    add("layout_other", _changed(folder / "layout.npz", layout_version=np.array(99)), "'layout_version'")
    add("hash_long", _changed(folder / "hash.npz", data_hash=np.array("h" * 10_000)), "'data_hash'")
    return cases


def _rewrite_member_name(src: Path, dst: Path, old: str, new: str) -> Path:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            zout.writestr(new if info.filename == old else info.filename, zin.read(info))
    return dst


@pytest.fixture(scope="module")
def weights_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("weights")


@pytest.fixture(scope="module")
def weight_files(weights_folder: Path) -> list[tuple[str, Path, str]]:
    return weight_cases(weights_folder)


def test_shipped_weights_pass_with_margin() -> None:
    model = NnModel.load(DEFAULT_WEIGHTS)
    assert model.n_parameters * 100 < LIMITS["parameters"]
    assert max(float(np.abs(a).max()) for a in model.weights + model.biases) * 100 < LIMITS["abs_weight"]
    y_max = np.abs(model.weights[-1]).sum(axis=0) + np.abs(model.biases[-1])
    assert float(np.max(np.abs(model.out_mean) + model.out_std * y_max)) * 50 < LIMITS["abs_accel"]
    assert DEFAULT_WEIGHTS.stat().st_size * 100 < LIMITS["file_bytes"]


def test_enough_weight_cases(weight_files: list) -> None:
    assert len(weight_files) >= 30
    assert len({c[0] for c in weight_files}) == len(weight_files)


def test_damaged_weights_raise_nn_weights_error(weight_files: list, monkeypatch: pytest.MonkeyPatch) -> None:
    opened: list[str] = []
    real_open = zipfile.ZipFile.open

    def spy(self: zipfile.ZipFile, name: Any, *args: Any, **kwargs: Any) -> Any:
        opened.append(name.filename if isinstance(name, zipfile.ZipInfo) else str(name))
        return real_open(self, name, *args, **kwargs)

    monkeypatch.setattr(zipfile.ZipFile, "open", spy)
    for cid, path, expect in weight_files:
        opened.clear()
        with pytest.raises(NnWeightsError) as exc:
            NnModel.load(path)
        msg = str(exc.value)
        assert "\n" not in msg and str(path) in msg and expect in msg, (cid, msg)
        if cid.startswith(("bomb_", "hidden_layer", "too_many")):
            assert opened == [], (cid, opened)  # refused from the zip directory, nothing decompressed


def test_damaged_weights_through_build_cli(weight_files: list, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "dist"
    for i, (cid, path, expect) in enumerate(weight_files):
        if i % 2:  # both front ends: build_fmu.py's main and 'uavmpc build'
            code, prog = fmu_build.main(["--nn", str(path), "--out", str(out)]), "build_fmu.py"
        else:
            code, prog = cli.main(["build", "--nn", str(path), "--out", str(out)]), "uavmpc build"
        captured = capsys.readouterr()
        assert code == 2, (cid, captured)
        line = _one_line(captured.err)
        assert line.startswith(f"{prog}: error: --nn ") and str(path) in line and expect in line, (cid, line)
        assert "Traceback" not in captured.out + captured.err
        assert not out.exists(), cid  # nothing built


def test_missing_or_unreadable_weights_path(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    for path, expect in (
        (tmp_path / "absent.npz", "no such file"),
        (tmp_path / ("n" * 300 + ".npz"), "too long"),
        (tmp_path, "not a regular file"),
    ):
        assert fmu_build.main(["--nn", str(path), "--out", str(tmp_path / "dist")]) == 2
        line = _one_line(capsys.readouterr().err)
        assert expect in line, line
    assert not (tmp_path / "dist").exists()


# --- a few real processes: the same, end to end --------------------------------------------------


def _child_env(tmp: Path) -> dict[str, str]:
    env = dict(os.environ, TMPDIR=str(tmp), PYTHONPATH=str(ROOT))
    return env


@pytest.mark.parametrize(
    ("content", "extra", "expect"),
    [
        (_doc(_set(base(), ("name",), "/tmp/uavmpc_escape")), [], "'name'"),
        (_doc(_set(base(), ("name",), "..")), [], "'name'"),
        (gzip.compress(toml_document(base()).encode(), mtime=0), [], "gzip"),
        (("x = " + "[" * 1000 + "]" * 1000 + "\n").encode(), [], "nested"),
        (_doc(base()), ["--stop-time", "nan"], "--stop-time"),
    ],
    ids=["absolute_name", "dotdot_name", "gzip", "nested_1000", "stop_time_nan"],
)
def test_end_to_end_scenario_errors(content: bytes, extra: list[str], expect: str, tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_bytes(content)
    (tmp_path / "tmp").mkdir()
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "orchestrator.cli",
            "run",
            str(path),
            "--out",
            str(tmp_path / "out"),
            "--dist",
            str(tmp_path / "dist"),
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        env=_child_env(tmp_path / "tmp"),
    )
    assert r.returncode == 2, r
    line = _one_line(r.stderr)
    assert expect in line and "Traceback" not in r.stderr + r.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml", "tmp"]  # nothing written or built
    assert not Path("/tmp/uavmpc_escape").exists()


def test_end_to_end_weights_bomb(weight_files: list, tmp_path: Path) -> None:
    bomb = next(p for cid, p, _ in weight_files if cid == "bomb_unused_member")
    r = subprocess.run(
        [sys.executable, str(ROOT / "build_fmu.py"), "--nn", str(bomb), "--out", str(tmp_path / "dist")],
        capture_output=True,
        text=True,
        timeout=120,
        env=_child_env(tmp_path),
    )
    assert r.returncode == 2, r
    line = _one_line(r.stderr)
    assert "uncompressed" in line and str(bomb) in line and "Traceback" not in r.stderr
    assert not (tmp_path / "dist").exists()


# --- inputs with a documented result -------------------------------------------------------------


@pytest.mark.parametrize(
    ("waypoints", "expect"),
    [([], "no waypoints: held the initial course and altitude"), ([[0.0, 0.0, -1000.0]], "no percentage")],
    ids=["zero_waypoints", "waypoint_at_start"],
)
def test_documented_result(
    fmus: dict[str, Path], waypoints: list, expect: str, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    scn = {
        "name": "doc",
        "simulation": {"stop_time": 2.0},
        "aircraft": [{"position_ned": [0.0, 0.0, -1000.0], "waypoints_ned": waypoints}],
    }
    path = tmp_path / "doc.toml"
    path.write_bytes(_doc(scn))
    dist = fmus["controller"].parent
    code = cli.main(["run", str(path), "--dist", str(dist), "--out", str(tmp_path / "out"), "--no-plots", "--quiet"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert expect in captured.out and "Traceback" not in captured.err
    metrics = json.loads((tmp_path / "out" / "doc" / "metrics.json").read_text())
    a = metrics["aircraft"]["uav1"]
    assert a["waypoints_total"] == len(waypoints) and a["extra_path_percent"] is None and a["solver_failures"] == 0
    assert (a["extra_path"] is None) == (not waypoints)
