"""Cost and choices of the detect-and-avoid resolution layer (fmu_src/mpc/bands.py, resolution.py).

Prints markdown tables:

1. the time of one call (median and 90th percentile over seeded encounters, wall clock) of
   ``compute_bands`` and of ``resolve`` for 0 to 8 intruders and 180 or 360 track candidates, in
   conflict (first sight 60 s before the CPA) and with the intruders far away;
2. with ``--sweep``, the closed loop over the seeded random encounters of the tests (the point-mass
   model of ``tests/test_resolution.py``), for several look-aheads, kind priorities and stand-on
   times: how many lose well clear (of those not already inside the volume at first sight), the
   mean and largest track and altitude deviations, which is how the defaults were chosen.

The machine is shared: the load average is printed with the table; the medians of a busy machine
are up to twice those of an idle one.

Usage::

    python benchmarks/resolution.py [--calls 300] [--sweep] [--n 200]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from fmu_src.mpc import well_clear as wc
from fmu_src.mpc.bands import BandSettings, compute_bands
from fmu_src.mpc.resolution import ResolutionKind, ResolutionSettings, ResolutionState, resolve

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import test_resolution as tr  # noqa: E402  (the tests' encounters and point-mass model)


def _intruders(rng: np.random.Generator, n: int, far: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The ownship and ``n`` intruders, each on a collision course 60 s out (or 100 km away)."""
    geoms = [
        tr._encounter(rng.uniform(-180, 180), rng.uniform(40, 110), 60.0, (*rng.uniform(-700, 700, 2), 0.0))
        for _ in range(max(n, 1))
    ]
    p_i = np.array([g[2] for g in geoms])[:n]
    v_i = np.array([g[3] for g in geoms])[:n]
    if far:
        p_i = p_i + np.array([1e5, 0.0, 0.0])
    return geoms[0][0], geoms[0][1], p_i, v_i


def timing_table(calls: int) -> None:
    print("| intruders | tracks | geometry | bands median / p90 (ms) | resolve median / p90 (ms) |")
    print("|---|---|---|---|---|")
    for n_tracks in (180, 360):
        settings = ResolutionSettings(bands=BandSettings(n_tracks=n_tracks))
        for n in (0, 1, 2, 4, 8):
            for far in (False, True):
                if n == 0 and far:
                    continue
                rng = np.random.default_rng(100 + n)
                cases = [_intruders(rng, n, far) for _ in range(calls)]
                tb, tres = [], []
                for p_o, v_o, p_i, v_i in cases:
                    t0 = time.perf_counter()
                    compute_bands(p_o, v_o, p_i, v_i, tr.PERF, settings.bands, recovery=False)
                    t1 = time.perf_counter()
                    resolve(0.0, p_o, v_o, p_i, v_i, tr.PERF, settings, ResolutionState())
                    t2 = time.perf_counter()
                    tb.append(t1 - t0)
                    tres.append(t2 - t1)
                tb_ms, tr_ms = 1e3 * np.array(tb), 1e3 * np.array(tres)
                where = "none" if n == 0 else ("100 km away" if far else "collision courses, 60 s")
                print(
                    f"| {n} | {n_tracks} | {where} | {np.median(tb_ms):.3f} / {np.percentile(tb_ms, 90):.3f} "
                    f"| {np.median(tr_ms):.3f} / {np.percentile(tr_ms, 90):.3f} |"
                )


def _closed_loop(geoms, lost_at_sight, settings: ResolutionSettings) -> dict:
    t0 = time.perf_counter()
    out = tr.fly_encounters(geoms, settings, period=2.0)
    wall = time.perf_counter() - t0
    lost = out["lost"][:, 0, 1]
    dev_track = np.degrees(out["dev_track"][:, 0])
    dev_alt = out["dev_alt"][:, 0]
    return {
        "lost": int((lost & ~lost_at_sight).sum()),
        "nmac": int(out["nmac"][:, 0, 1].sum()),
        "track_mean": float(dev_track.mean()),
        "track_max": float(dev_track.max()),
        "alt_mean": float(dev_alt.mean()),
        "alt_max": float(dev_alt.max()),
        "wall": wall,
    }


def sweep_table(n: int) -> None:
    geoms = tr.random_encounters(n)
    lost_at_sight = np.array([bool(wc.well_clear_violation(g[2] - g[0], g[3] - g[1])) for g in geoms])
    print(
        f"\n{n} encounters, {int(lost_at_sight.sum())} already inside the volume at first sight "
        f"(not counted below); flown with the layer called every 2 s\n"
    )
    print(
        "| setting | lost well clear | NMAC | track dev. mean / max (deg) | altitude dev. mean / max (m) | wall (s) |"
    )
    print("|---|---|---|---|---|---|")
    H, Vk, S = ResolutionKind.HEADING, ResolutionKind.VERTICAL, ResolutionKind.SPEED
    rows = [("defaults (look-ahead 90 s, heading-vertical-speed, stand-on 10 s)", ResolutionSettings())]
    rows += [(f"look-ahead {T:g} s", ResolutionSettings(bands=BandSettings(look_ahead=T))) for T in (45, 60, 120, 180)]
    rows += [
        ("priority vertical-heading-speed", ResolutionSettings(priority=(Vk, H, S))),
        ("priority speed-heading-vertical", ResolutionSettings(priority=(S, H, Vk))),
        ("heading only", ResolutionSettings(priority=(H,))),
    ]
    rows += [(f"stand-on time {x:g} s", ResolutionSettings(stand_on_time=x)) for x in (5.0, 15.0, 20.0)]
    rows += [("edge margin 0", ResolutionSettings(edge_margin=0)), ("edge margin 3", ResolutionSettings(edge_margin=3))]
    for label, settings in rows:
        r = _closed_loop(geoms, lost_at_sight, settings)
        print(
            f"| {label} | {r['lost']} | {r['nmac']} | {r['track_mean']:.1f} / {r['track_max']:.0f} "
            f"| {r['alt_mean']:.0f} / {r['alt_max']:.0f} | {r['wall']:.0f} |"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--calls", type=int, default=300, help="encounters per row of the timing table")
    ap.add_argument("--sweep", action="store_true", help="also the closed-loop sweep of the settings")
    ap.add_argument("--n", type=int, default=200, help="encounters of the sweep")
    args = ap.parse_args()
    load = os.getloadavg()
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}, Python {platform.python_version()}, "
        f"numpy {np.__version__}; bank {math.degrees(tr.PERF.bank):.2f} deg, V {tr.V:g} m/s\n"
    )
    timing_table(args.calls)
    if args.sweep:
        sweep_table(args.n)


if __name__ == "__main__":
    main()
