"""The batch report: risk ratios with 95 % intervals, per geometry class, distributions, plots, the K worst.

Only encounters whose two runs both flew (``status = 'ok'``) enter the paired statistics; the
others are counted and listed by error. Events per run (:mod:`.rows`): NMAC, loss of separation
(3-D separation below the safety distance) and loss of DO-365 well clear; each gives
``P(event | equipped)``, ``P(event | unequipped)`` and their ratio with the interval of
:mod:`.stats` (Clopper-Pearson at 97.5 % per proportion, Bonferroni-combined: at least 95 %).

Everything is read from the store with SQL, in bounded memory: counts by ``GROUP BY``,
quantiles by ``ORDER BY ... LIMIT 1 OFFSET k``, histograms accumulated over the cursor in
fixed bins, and the scatter plot from at most :data:`SCATTER_MAX` runs per side.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from orchestrator.montecarlo.construct import scenario_name, scenario_toml
from orchestrator.montecarlo.model import GEOMETRY_CLASSES, parse_model
from orchestrator.montecarlo.sampler import sample_encounter
from orchestrator.montecarlo.stats import RiskRatio, risk_ratio
from orchestrator.montecarlo.store import ResultStore
from orchestrator.scenario import Simulation

#: The events of the risk ratios: column, label.
EVENTS = (("nmac", "NMAC"), ("loss_of_separation", "loss of separation"), ("loss_of_well_clear", "loss of well clear"))
#: Distributions reported: column (or the paired difference), label, unit.
DISTRIBUTIONS = (
    ("min_separation", "minimum 3-D separation", "m"),
    ("min_horizontal_miss", "horizontal miss distance", "m"),
    ("own_extra_path", "ownship extra path", "m"),
    ("own_speed_dev_max", "ownship largest speed deviation", "m/s"),
)
#: Most points per side in the scatter plot.
SCATTER_MAX = 20_000
#: Histogram bins of the separation, m.
SEPARATION_BINS = np.linspace(0.0, 1500.0, 61)

_OK = "ok_pairs"


def _prepare(store: ResultStore) -> None:
    """A temporary table of the encounters whose two runs both flew."""
    store.db.execute(f"DROP TABLE IF EXISTS temp.{_OK}")
    store.db.execute(
        f"CREATE TEMP TABLE {_OK} AS SELECT seed, idx FROM runs WHERE status = 'ok' "
        "GROUP BY seed, idx HAVING COUNT(*) = 2"
    )


def _ok_join(alias: str = "r") -> str:
    return f"runs {alias} JOIN {_OK} k ON {alias}.seed = k.seed AND {alias}.idx = k.idx"


def event_ratios(store: ResultStore, by_class: bool = False) -> dict[str, dict[str, RiskRatio]]:
    """Risk ratio of every event of :data:`EVENTS`, over all encounters (key ``"all"``) or per class."""
    group = "r.geometry_class" if by_class else "'all'"
    sums = ", ".join(f"SUM(COALESCE(r.{c}, 0))" for c, _ in EVENTS)
    rows = store.query(f"SELECT {group}, r.equipped, COUNT(*), {sums} FROM {_ok_join()} GROUP BY 1, 2")
    counts: dict = {}
    for g, eq, n, *xs in rows:
        counts.setdefault(g, {})[int(eq)] = (n, xs)
    out: dict = {}
    for g, c in counts.items():
        n1, x1 = c.get(1, (0, [0] * len(EVENTS)))
        n0, x0 = c.get(0, (0, [0] * len(EVENTS)))
        out[g] = {col: risk_ratio(int(a), n1, int(b), n0) for (col, _), a, b in zip(EVENTS, x1, x0)}
    return out


def quantiles(store: ResultStore, column: str, equipped: int | None, qs=(0.05, 0.5, 0.95)) -> dict:
    """``n``, ``mean``, ``min``, ``max`` and quantiles of a column over the paired runs (one side, or the difference).

    ``equipped`` None: the paired difference equipped minus unequipped, per encounter.
    """
    if equipped is None:
        src = (
            f"(SELECT e.{column} - u.{column} AS v FROM runs e JOIN runs u ON e.seed = u.seed AND e.idx = u.idx "
            f"JOIN {_OK} k ON e.seed = k.seed AND e.idx = k.idx WHERE e.equipped = 1 AND u.equipped = 0)"
        )
    else:
        src = f"(SELECT r.{column} AS v FROM {_ok_join()} WHERE r.equipped = {int(equipped)})"
    n, mean, lo, hi = next(store.query(f"SELECT COUNT(v), AVG(v), MIN(v), MAX(v) FROM {src} WHERE v IS NOT NULL"))
    out = {"n": n, "mean": mean, "min": lo, "max": hi}
    for q in qs:
        k = int(math.floor(q * (n - 1))) if n else 0
        row = next(store.query(f"SELECT v FROM {src} WHERE v IS NOT NULL ORDER BY v LIMIT 1 OFFSET ?", (k,)), None)
        out[f"p{round(100 * q)}"] = row[0] if row else None
    return out


def _histogram(store: ResultStore, column: str, equipped: int, bins: np.ndarray) -> np.ndarray:
    """Counts of a column in fixed bins (the last bin also holds everything above), over the cursor."""
    counts = np.zeros(len(bins) - 1, int)
    cur = store.db.execute(
        f"SELECT r.{column} FROM {_ok_join()} WHERE r.equipped = ? AND r.{column} IS NOT NULL", (equipped,)
    )
    while batch := cur.fetchmany(10_000):
        v = np.minimum(np.array([b[0] for b in batch], float), bins[-1] - 1e-9)
        counts += np.histogram(v, bins)[0]
    return counts


def worst(store: ResultStore, k: int) -> list[dict]:
    """The ``k`` equipped runs with the smallest separation (ties by index)."""
    cols = ["seed", "idx", "geometry_class", "min_separation", "nmac", "loss_of_separation", "worst_b"]
    cols = [c for c in cols if store.has(c)]
    q = (
        f"SELECT {', '.join('r.' + c for c in cols)} FROM {_ok_join()} WHERE r.equipped = 1 "
        "ORDER BY r.min_separation, r.idx LIMIT ?"
    )
    return [dict(zip(cols, r)) for r in store.query(q, (k,))]


def _fmt_rr(rr: RiskRatio) -> str:
    if rr.p1 is None:
        return "no runs"
    ratio = "undefined (no unequipped events)" if rr.ratio is None else f"{rr.ratio:.4f}"
    hi = "inf" if not math.isfinite(rr.ci[1]) else f"{rr.ci[1]:.4f}"
    return (
        f"P equipped {rr.x1}/{rr.n1} = {rr.p1:.4f} [{rr.p1_ci[0]:.4f}, {rr.p1_ci[1]:.4f}], "
        f"unequipped {rr.x0}/{rr.n0} = {rr.p0:.4f} [{rr.p0_ci[0]:.4f}, {rr.p0_ci[1]:.4f}]; "
        f"risk ratio {ratio}, 95 % CI [{rr.ci[0]:.4f}, {hi}]"
    )


def _plots(store: ResultStore, out: Path, per_class: dict) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for eq, label, color in ((0, "without avoidance", "tab:red"), (1, "with avoidance", "tab:blue")):
        h = _histogram(store, "min_separation", eq, SEPARATION_BINS)
        ax.stairs(h, SEPARATION_BINS, label=label, color=color, fill=eq == 0, alpha=0.5 if eq == 0 else 1.0)
    sd = Simulation().safety_distance  # the encounters use the default safety distance
    ax.axvline(sd, color="k", ls="--", lw=1, label=f"safety distance {sd:g} m")
    ax.axvline(152.4, color="tab:orange", ls=":", lw=1, label="NMAC horizontal 152.4 m")
    ax.set(xlabel="minimum 3-D separation [m] (last bin: and above)", ylabel="runs", title="Miss distance")
    ax.legend()
    files.append(out / "miss_distance_hist.png")
    fig.savefig(files[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)

    n = store.count("equipped = 1")
    step = max(1, math.ceil(n / SCATTER_MAX))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), sharex=True, sharey=True)
    for ax, eq, title in ((axes[0], 0, "without avoidance"), (axes[1], 1, "with avoidance")):
        pts = np.array(
            list(
                store.query(
                    f"SELECT r.worst_horizontal_separation_at_cpa, r.worst_vertical_separation_at_cpa, r.nmac "
                    f"FROM {_ok_join()} WHERE r.equipped = ? AND r.idx % ? = 0 "
                    "AND r.worst_horizontal_separation_at_cpa IS NOT NULL",
                    (eq, step),
                )
            ),
            float,
        ).reshape(-1, 3)
        ax.scatter(pts[:, 0], pts[:, 1], s=6, c=np.where(pts[:, 2] > 0, "tab:red", "tab:blue"), alpha=0.6)
        ax.add_patch(plt.Rectangle((0, 0), 152.4, 30.48, fill=False, ec="tab:orange", lw=1.5))
        ax.set(xlabel="horizontal separation at the CPA [m]", title=f"{title} (red: NMAC)")
        ax.set_xlim(0, 1500)
        ax.set_ylim(0, 400)
    axes[0].set_ylabel("vertical separation at the CPA [m]")
    files.append(out / "miss_scatter.png")
    fig.savefig(files[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)

    fig, axes = plt.subplots(1, len(EVENTS), figsize=(13, 4.5), sharey=True)
    classes = [c for c in (*GEOMETRY_CLASSES, "all") if c in per_class]
    for ax, (col, label) in zip(axes, EVENTS):
        for y, c in enumerate(classes):
            rr = per_class[c][col]
            if rr.ci is None or rr.x0 == 0:
                ax.plot([], [])
                continue
            lo, hi = max(rr.ci[0], 1e-4), min(rr.ci[1], 10.0)
            ax.plot([lo, hi], [y, y], color="tab:blue", lw=2)
            ax.plot([max(rr.ratio or 0.0, 1e-4)], [y], "o", color="k", ms=4)
        ax.axvline(1.0, color="k", lw=0.8, ls="--")
        ax.set(xscale="log", xlim=(1e-4, 10.0), xlabel="risk ratio, 95 % CI (0 drawn at 1e-4)", title=label)
        ax.set_yticks(range(len(classes)), classes)
    files.append(out / "risk_ratio_by_class.png")
    fig.savefig(files[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)
    return files


def write_report(folder: Path, out: Path, k_worst: int = 5) -> tuple[str, list[Path]]:
    """Compute, print-format and write the report of a batch folder.

    Writes ``report.md`` (the text), ``report.json``, the plots and ``worst/NN_<scenario>.toml``
    (the ``k_worst`` equipped runs with the smallest separation, ready for ``uavmpc run --animate``).

    Returns
    -------
    (str, list of Path)
        The text, and the files written.

    Raises
    ------
    StoreError
        No store in ``folder``.
    """
    with ResultStore(folder) as store:
        meta = store.meta()
        model = parse_model(json.loads(meta["model"]), str(store.path))
        seed = meta["seed"]
        _prepare(store)
        n_ok = store.count(f"equipped = 1 AND (seed, idx) IN (SELECT seed, idx FROM {_OK})")
        n_enc = next(store.query("SELECT COUNT(DISTINCT idx) FROM runs"))[0]
        errors = list(
            store.query(
                "SELECT substr(error, 1, 120), COUNT(DISTINCT idx) FROM runs WHERE status = 'failed' "
                "GROUP BY 1 ORDER BY 2 DESC LIMIT 5"
            )
        )
        overall = event_ratios(store)["all"] if n_ok else {}
        per_class = event_ratios(store, by_class=True) if n_ok else {}
        lines = [
            f"# Monte Carlo report: {folder}",
            "",
            f"seed {seed}; {n_enc} encounters stored, {n_ok} with both runs flown (the paired statistics below), "
            f"{n_enc - n_ok} with a failed run.",
            "Intervals: 95 %, Clopper-Pearson per proportion; risk ratio [L1/U0, U1/L0] from 97.5 % Clopper-Pearson "
            "bounds (Bonferroni, valid for the paired runs, conservative).",
            "",
        ]
        for err, cnt in errors:
            lines.append(f"failed: {cnt} encounter(s): {err}")
        if errors:
            lines.append("")
        lines.append("## All encounters")
        for col, label in EVENTS:
            if col in overall:
                lines.append(f"* {label}: {_fmt_rr(overall[col])}")
        lines += ["", "## Per geometry class", ""]
        lines.append(
            "| class | encounters | " + " | ".join(f"{lab}: eq / uneq, RR [95 % CI]" for _, lab in EVENTS) + " |"
        )
        lines.append("|---|---|" + "---|" * len(EVENTS))
        for c in GEOMETRY_CLASSES:
            if c not in per_class:
                continue
            cells = []
            for col, _ in EVENTS:
                rr = per_class[c][col]
                ratio = "-" if rr.ratio is None else f"{rr.ratio:.3f}"
                hi = "inf" if not math.isfinite(rr.ci[1]) else f"{rr.ci[1]:.3f}"
                cells.append(f"{rr.x1} / {rr.x0}, {ratio} [{rr.ci[0]:.3f}, {hi}]")
            lines.append(f"| {c} | {per_class[c]['nmac'].n1} | " + " | ".join(cells) + " |")
        lines += ["", "## Distributions (paired runs)", ""]
        lines.append("| quantity | runs | mean | p5 | median | p95 | max |")
        lines.append("|---|---|---|---|---|---|---|")
        dists = {}
        for col, label, unit in DISTRIBUTIONS:
            if not store.has(col):
                continue
            sides = [(1, "with avoidance"), (0, "without")]
            if col in ("own_extra_path", "own_speed_dev_max"):
                sides.append((None, "with minus without"))
            for eq, side in sides:
                q = quantiles(store, col, eq)
                dists[f"{col}:{side}"] = q

                def f(x):
                    return "-" if x is None else f"{x:.1f}"

                lines.append(
                    f"| {label}, {side} [{unit}] | {q['n']} | {f(q['mean'])} | {f(q['p5'])} | {f(q['p50'])} "
                    f"| {f(q['p95'])} | {f(q['max'])} |"
                )
        out.mkdir(parents=True, exist_ok=True)
        wdir = out / "worst"
        wdir.mkdir(exist_ok=True)
        for old in wdir.glob("*.toml"):
            old.unlink()
        bad = worst(store, k_worst) if n_ok else []
        files: list[Path] = []
        lines += ["", f"## The {len(bad)} worst encounters with avoidance (smallest separation)", ""]
        for rank, w in enumerate(bad, start=1):
            path = wdir / f"{rank:02d}_{scenario_name(w['seed'], w['idx'])}.toml"
            path.write_text(scenario_toml(sample_encounter(model, w["seed"], w["idx"])), encoding="utf-8")
            files.append(path)
            lines.append(
                f"{rank}. encounter {w['idx']} ({w['geometry_class']}): {w['min_separation']:.1f} m"
                f"{' NMAC' if w.get('nmac') else ''}{' LoS' if w.get('loss_of_separation') else ''} -> "
                f"uavmpc run {path} --animate"
            )
        text = "\n".join(lines)
        plots = _plots(store, out, {**per_class, **({"all": overall} if overall else {})}) if n_ok else []
        report = {
            "seed": seed,
            "encounters": n_enc,
            "paired": n_ok,
            "all": {k: v.to_dict() for k, v in overall.items()},
            "per_class": {c: {k: v.to_dict() for k, v in d.items()} for c, d in per_class.items()},
            "distributions": dists,
            "worst": bad,
        }
    (out / "report.md").write_text(text + "\n", encoding="utf-8")
    (out / "report.json").write_text(json.dumps(report, indent=2), encoding="utf-8")
    return text, [out / "report.md", out / "report.json", *plots, *files]
