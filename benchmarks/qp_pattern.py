"""What the QP's sparsity pattern costs: OSQP's update + solve on B1's own samples, by pattern.

The dynamics rows of the QP (:mod:`fmu_src.mpc.qp_layout`) hold ``-Ad_j`` and ``-Bd_j``. With dense
12 x 12 and 12 x 6 blocks (the layout before :func:`fmu_src.mpc.prediction.qp_pattern`), many of the
entries are exact zeros of every sample, and OSQP factorises the KKT matrix of the pattern, zeros
included, every sample. The controller now leaves out the zeros every prediction model shares
(:func:`~fmu_src.mpc.prediction.qp_pattern`); the SDC model alone has more (one pattern per model
would need one generated solver per model in the native build).

This flies B1 (:mod:`benchmarks.b1`, the library controller with the dense blocks, the Python plant)
with prediction model 0 (SDC) and 2 (SDC plus the shipped network's residual), records the values
the controller writes into OSQP at every sample, checks that the entries ``qp_pattern`` leaves out
are zero in every one, and replays each model's samples, in order, through OSQP set up with the
controller's settings and equilibration on three patterns: the dense blocks, ``qp_pattern`` (the
controller's), and the model's own non-zeros. The replays solve the same problems (in exact
arithmetic the same iterates: the iteration counts are compared), so the ratio of the medians is
what the pattern costs. Prints a markdown table.

Usage::

    python benchmarks/qp_pattern.py [--duration 90] [--repeats 5]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import osqp
import scipy.sparse as sp

sys.path.insert(0, str(Path(__file__).resolve().parent))

import b1  # noqa: E402
import run as bench  # noqa: E402  (benchmarks/run.py: B1's closed loop)

from fmu_src.fmi.config import build_controller  # noqa: E402
from fmu_src.mpc import controller as controller_mod  # noqa: E402
from fmu_src.mpc import qp as qp_mod  # noqa: E402
from fmu_src.mpc.nn import load_default  # noqa: E402
from fmu_src.mpc.prediction import qp_pattern  # noqa: E402


def record(model: int, duration: float) -> dict:
    """B1 with prediction model ``model``: OSQP's set-up (P, A, settings) and every sample's (q, l, u, A values)."""
    captured: dict = {"samples": []}
    original_setup = osqp.OSQP.setup
    original_update = qp_mod.LtvMpcQp._update_solver

    def setup(self, P, q, A, l, u, **opts):  # noqa: ANN001, ANN202, E741
        captured["P"], captured["A"], captured["opts"] = P.copy(), A.copy(), dict(opts)
        return original_setup(self, P, q, A, l, u, **opts)

    def update(self, q, lower, upper, Ax):  # noqa: ANN001, ANN202
        captured["samples"].append((q.copy(), lower.copy(), upper.copy(), Ax.copy()))
        return original_update(self, q, lower, upper, Ax)

    osqp.OSQP.setup, qp_mod.LtvMpcQp._update_solver = setup, update
    pattern = controller_mod.qp_pattern
    controller_mod.qp_pattern = lambda: tuple(np.ones_like(m) for m in pattern())  # the dense blocks
    try:
        ctrl = build_controller(b1.controller_parameters(prediction_model=model), load_default() if model else None)
        layout = ctrl.qp.layout
        captured["pos_A"], captured["pos_B"] = layout.pos_A, layout.pos_B

        def sample(t, x, slots):  # noqa: ANN001, ANN202
            r = ctrl.step(t, x, slots)
            return r.u, (r.status,)

        bench._fly_b1(duration, sample)
    finally:
        osqp.OSQP.setup, qp_mod.LtvMpcQp._update_solver = original_setup, original_update
        controller_mod.qp_pattern = pattern
    return captured


def solver_for(rec: dict, keep: np.ndarray) -> osqp.OSQP:
    """OSQP set up on the pattern ``keep`` (mask of ``A``'s entries) with the controller's settings."""
    A = rec["A"]
    q, lower, upper, Ax = rec["samples"][0]
    # A placeholder where a kept entry happens to be zero in the first sample: the pattern is the mask's.
    data = np.where(keep, np.where(Ax != 0.0, Ax, 1.0), 0.0)
    A_keep = sp.csc_matrix((data, A.indices.copy(), A.indptr.copy()), shape=A.shape)
    A_keep.eliminate_zeros()
    s = osqp.OSQP()
    s.setup(rec["P"], q, A_keep, lower, upper, **rec["opts"])
    return s


def replay(s: osqp.OSQP, rec: dict, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every sample's update + solve (s), iterations and primal solution, in the closed loop's order."""
    times, iters, xs = [], [], []
    for q, lower, upper, Ax in rec["samples"]:
        t0 = time.perf_counter()
        s.update(q=q, l=lower, u=upper, Ax=Ax[keep])
        res = s.solve()
        times.append(time.perf_counter() - t0)
        iters.append(res.info.iter)
        xs.append(res.x)
    return np.array(times), np.array(iters), np.array(xs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=b1.DURATION, help="simulated seconds of B1 (default %(default)s)")
    ap.add_argument("--repeats", type=int, default=5, help="interleaved replays per pattern (default %(default)s)")
    args = ap.parse_args()
    if not (math.isfinite(args.duration) and 1.0 <= args.duration <= 3600.0):
        ap.error(f"--duration {args.duration}: must be 1 to 3600 s")
    if not 1 <= args.repeats <= 100:
        ap.error(f"--repeats {args.repeats}: must be 1 to 100")
    recs = {m: record(m, args.duration) for m in (0, 2)}
    ad_mask, bd_mask = qp_pattern()
    print(
        "| model | pattern | entries of A | update + solve p50 [ms] | ratio to dense | iterations equal "
        "| max rel. diff of x |"
    )
    print("|---|---|---|---|---|---|---|")
    for m, rec in recs.items():
        n = rec["A"].nnz
        blocks = np.zeros(n, bool)  # the entries of -Ad_j and -Bd_j
        blocks[rec["pos_A"].ravel()] = blocks[rec["pos_B"].ravel()] = True
        in_pattern = ~blocks
        in_pattern[rec["pos_A"][:, ad_mask]] = True
        in_pattern[rec["pos_B"][:, bd_mask]] = True
        ever = np.any([smp[3] != 0.0 for smp in rec["samples"]], axis=0)
        if np.any(ever & ~in_pattern):
            raise SystemExit(f"model {m}: {int(np.sum(ever & ~in_pattern))} entries outside qp_pattern are non-zero")
        patterns = {
            "dense blocks (before)": np.ones(n, bool),
            "qp_pattern (the controller's)": in_pattern,
            "the model's own non-zeros": ~blocks | ever,
        }
        runs: dict[str, list] = {k: [] for k in patterns}
        for r in range(args.repeats):
            for name, keep in patterns.items():
                runs[name].append(replay(solver_for(rec, keep), rec, keep))
            print(f"model {m}: replay {r + 1}/{args.repeats} done", file=sys.stderr)
        dense = "dense blocks (before)"
        dense_t = np.median(np.concatenate([t for t, _, _ in runs[dense]]))
        _, it_dense, x_dense = runs[dense][0]
        scale = np.maximum(np.abs(x_dense).max(axis=1, keepdims=True), 1e-12)
        for name, keep in patterns.items():
            t = np.median(np.concatenate([t for t, _, _ in runs[name]]))
            _, it, x = runs[name][0]
            print(
                f"| {m} | {name} | {int(keep.sum())} | {t * 1e3:.3f} | {t / dense_t:.3f} | "
                f"{bool(np.array_equal(it, it_dense))} | {np.max(np.abs(x - x_dense) / scale):.1e} |"
            )
    print(f"\n{len(recs[0]['samples'])} samples per model; OSQP {osqp.__version__}, the controller's settings.")


if __name__ == "__main__":
    main()
