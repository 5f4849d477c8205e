"""Monte Carlo encounters through both builds: does the native pair fly what the pythonfmu pair flies? (issue 15)

Samples encounters of the default Monte Carlo model (``orchestrator/montecarlo/``) and of variants with
a strong wind, manoeuvring intruders and several intruders, flies each through the pythonfmu pair and
through the native pair (controller and plant of each build) with :func:`orchestrator.master.run`, and
prints one markdown row per encounter:

* the largest distance between the two builds' positions of any aircraft, m;
* the first sample at which any output of any aircraft (plant and controller; the wall-clock outputs
  ``step_time`` and ``qp_solve_time`` left out) differs by more than 1e-9 relative (``|a - b| > 1e-9
  max(1, |a|)``; NaN equal to NaN), and that output;
* whether the detect-and-avoid series ``daa_kind``, ``encounter_class``, ``ownship_role`` and the
  ``status`` series are equal at every sample;
* how many samples of the pythonfmu run were not solved to OSQP's tolerance (``status`` not 0), where the
  two builds' last-bit differences grow;

then the distribution of the largest position differences. The FMUs are built into ``--dist`` (the
pythonfmu ones) and ``--dist/native`` where missing or stale.

Usage: ``python benchmarks/native_agreement.py [--dist dist] [--seed 2026] [--n 60] [--n-variant 10]
[--json FILE]``. A script, not a test: about 80 encounters take several minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from orchestrator.commands.shared import ensure_fmus
from orchestrator.master import MasterError, run
from orchestrator.montecarlo.construct import encounter_scenario
from orchestrator.montecarlo.model import DEFAULT_MODEL, parse_model
from orchestrator.montecarlo.sampler import sample_encounter

#: Outputs differ when ``|a - b| > RELATIVE * max(1, |a|)``.
RELATIVE = 1e-9
#: Outputs that measure wall-clock time, not the flight.
WALL_CLOCK = ("step_time", "qp_solve_time")
#: The series that must be equal at every sample.
DISCRETE = ("daa_kind", "encounter_class", "ownship_role", "status")
#: The encounter sets: name -> model overrides (a model file's fields); the default model first.
VARIANTS: dict[str, dict] = {
    "default": {},
    "wind": {"wind_speed": {"distribution": "uniform", "low": 10.0, "high": 20.0}},
    "manoeuvre": {"manoeuvre_probability": 1.0, "geometry_class": {"distribution": "choice",
                  "options": ["head_on", "crossing", "overtaking", "overtaken"]}},
    "multi": {"geometry_class": "multi_intruder", "intruder_count": {"distribution": "integer", "low": 2, "high": 4}},
    "cooperative": {"geometry_class": "cooperative"},
}  # fmt: skip
#: The encounter of the report that opened this check: a crossing intruder that manoeuvres, 8 m/s of wind,
#: short (CPA after 6-7 s); seed 9, index 3.
ISSUE_MODEL = {
    "time_to_cpa": {"distribution": "uniform", "low": 6.0, "high": 7.0},
    "tail_time": 1.0,
    "wind_speed": 8.0,
    "manoeuvre_probability": 1.0,
    "horizontal_miss": {"distribution": "uniform", "low": -200.0, "high": 200.0},
    "vertical_miss": {"distribution": "uniform", "low": -40.0, "high": 40.0},
    "uav_count": 2,
    "intruder_count": 2,
    "obstacle_count": 1,
    "geometry_class": "crossing",
}


def compare(a, b) -> dict:  # noqa: ANN001 - two orchestrator.master.RunResult of one scenario
    """The largest position difference, the first sample and output beyond :data:`RELATIVE`, the equality of
    the :data:`DISCRETE` series, over every aircraft; and the samples of ``a`` not solved to OSQP's tolerance
    (``status`` other than 0: inaccurate, or the fallback chain), where small differences of the inputs grow."""
    gap, first, first_name, equal, unsolved = 0.0, None, "", True, 0
    for ac_a, ac_b in zip(a.aircraft, b.aircraft, strict=True):
        p_a = np.stack([ac_a.signal(f"p_n_{c}") for c in "xyz"], axis=1)
        p_b = np.stack([ac_b.signal(f"p_n_{c}") for c in "xyz"], axis=1)
        gap = max(gap, float(np.max(np.linalg.norm(p_a - p_b, axis=1))))
        for name in ac_a.plant_names + ac_a.controller_names:
            if name in WALL_CLOCK:
                continue
            x, y = ac_a.signal(name), ac_b.signal(name)
            same = (np.abs(x - y) <= RELATIVE * np.maximum(1.0, np.abs(x))) | (np.isnan(x) & np.isnan(y))
            bad = np.flatnonzero(~same)
            if bad.size and (first is None or bad[0] < first):
                first, first_name = int(bad[0]), f"{ac_a.name}.{name}"
        for name in DISCRETE:
            equal &= bool(np.array_equal(ac_a.signal(name), ac_b.signal(name)))
        unsolved += int(np.sum(ac_a.signal("status")[1:] != 0.0))
    return {"gap": gap, "first": first, "first_output": first_name, "discrete_equal": equal, "unsolved": unsolved}


def encounters(seed: int, n: int, n_variant: int) -> list[tuple[str, object]]:
    """(set name, Encounter) of every set: ``n`` of the default model, ``n_variant`` of each variant, the issue's."""
    out = []
    for name, overrides in VARIANTS.items():
        model = DEFAULT_MODEL if not overrides else parse_model(overrides, f"variant {name}")
        out += [(name, sample_encounter(model, seed, i)) for i in range(n if name == "default" else n_variant)]
    out.append(("issue", sample_encounter(parse_model(ISSUE_MODEL, "issue"), 9, 3)))
    return out


def _fly(enc, fmus: dict[str, Path]):  # noqa: ANN001, ANN202 - Encounter -> RunResult or the error text
    try:
        return run(encounter_scenario(enc), fmus["controller"], fmus["plant"], progress=False)
    except MasterError as exc:
        return str(exc)


def _fmt_gap(x: float) -> str:
    return f"{x:.2g}"


def distribution(gaps: list[float]) -> str:
    """How many of ``gaps`` (m) fall into each decade band, as one markdown line."""
    edges = [1e-10, 1e-8, 1e-6, 1e-3, 1.0, math.inf]
    counts, lo = [], 0.0
    for hi in edges:
        k = sum(lo < g <= hi for g in gaps) + (sum(g == 0.0 for g in gaps) if lo == 0.0 else 0)
        label = f"<= {hi:g} m" if lo == 0.0 else (f"> {lo:g} m" if hi == math.inf else f"({lo:g}, {hi:g}] m")
        counts.append(f"{label}: {k}")
        lo = hi
    return "; ".join(counts)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dist", type=Path, default=Path("dist"), help="FMU folder (default: %(default)s)")
    p.add_argument("--seed", type=int, default=2026, help="Monte Carlo seed (default: %(default)s)")
    p.add_argument("--n", type=int, default=60, help="encounters of the default model (default: %(default)s)")
    p.add_argument("--n-variant", type=int, default=10, help="encounters of each variant (default: %(default)s)")
    p.add_argument("--json", type=Path, default=None, help="also write the rows to this JSON file")
    args = p.parse_args(argv)
    builds = {b: ensure_fmus(args.dist, quiet=True, backend=b) for b in ("python", "native")}
    print("| set | seed | index | class | wind m/s | manoeuvre | aircraft | max dp m | first sample > 1e-9 | "
          "output | DAA/status equal | samples not solved |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    rows, t0 = [], time.perf_counter()
    for name, enc in encounters(args.seed, args.n, args.n_variant):
        res = {b: _fly(enc, f) for b, f in builds.items()}
        row = {
            "set": name,
            "seed": enc.seed,
            "index": enc.index,
            "class": enc.geometry_class,
            "wind": round(enc.wind_speed, 1),
            "manoeuvre": any(q.manoeuvre for q in enc.participants),
        }
        errors = [r for r in res.values() if isinstance(r, str)]
        if errors:
            row.update(error=errors[0], gap=math.nan, first=None, first_output="", discrete_equal=False, aircraft=0,
                       unsolved=0)  # fmt: skip
        else:
            row.update(compare(res["python"], res["native"]), aircraft=len(res["python"].aircraft))
        rows.append(row)
        first = "-" if row["first"] is None else str(row["first"])
        print(
            f"| {name} | {enc.seed} | {enc.index} | {enc.geometry_class} | {row['wind']:g} | "
            f"{'yes' if row['manoeuvre'] else 'no'} | {row['aircraft']} | {_fmt_gap(row['gap'])} | {first} | "
            f"{row['first_output'] or '-'} | {'yes' if row['discrete_equal'] else 'NO'} | {row['unsolved']} |"
            + (f" error: {row['error']}" if "error" in row else ""),
            flush=True,
        )
    gaps = [r["gap"] for r in rows if not math.isnan(r["gap"])]
    print()
    wall = time.perf_counter() - t0
    print(f"{len(rows)} encounters in {wall:.0f} s; largest position difference: {distribution(gaps)}")
    print(f"DAA kind/class/role and status series equal in {sum(r['discrete_equal'] for r in rows)} of {len(rows)}; "
          f"an output beyond 1e-9 relative in {sum(r['first'] is not None for r in rows)}")  # fmt: skip
    far = [r for r in rows if r["gap"] > 1e-8]
    print(f"{len(far)} beyond 1e-8 m, {sum(r['unsolved'] > 0 for r in far)} of them with samples not solved")
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0 if all(r["discrete_equal"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
