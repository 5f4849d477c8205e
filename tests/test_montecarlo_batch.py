"""Monte Carlo batches through the real FMUs: export -> ``uavmpc run``, kill and resume, the report, Dask.

Encounters are short (CPA after 12-14 s) but real: both FMUs, the fmpy master and the metrics
of ``uavmpc run``. The batch of :func:`batch` is killed (SIGKILL of its process group) and
resumed once, and the report and the physical checks read its store.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from orchestrator.master import run
from orchestrator.metrics import run_metrics
from orchestrator.montecarlo.construct import encounter_scenario
from orchestrator.montecarlo.model import parse_model
from orchestrator.montecarlo.report import write_report
from orchestrator.montecarlo.sampler import sample_encounter
from orchestrator.montecarlo.store import ResultStore
from orchestrator.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
UAVMPC = [sys.executable, "-m", "orchestrator.cli"]
#: Short encounters in calm air: the unequipped CPA must then be flown as sampled.
MODEL_TOML = """\
time_to_cpa = { distribution = "uniform", low = 12.0, high = 14.0 }
tail_time = 2.0
wind_speed = 0.0
manoeuvre_probability = 0.0
horizontal_miss = { distribution = "uniform", low = -200.0, high = 200.0 }
vertical_miss = { distribution = "uniform", low = -40.0, high = 40.0 }
uav_count = 2
intruder_count = 2
obstacle_count = 1
"""
#: Shorter still, for the tests that check the plumbing (export, Dask) rather than the avoidance.
FAST_TOML = MODEL_TOML.replace("low = 12.0, high = 14.0", "low = 6.0, high = 7.0").replace(
    "tail_time = 2.0", "tail_time = 1.0"
)
N = 4
SEED = 5


def _rows(db_path: Path) -> dict[tuple, tuple]:
    db = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
    try:
        return {r[:3]: r[3:] for r in db.execute("SELECT seed, idx, equipped, status, min_separation, nmac FROM runs")}
    finally:
        db.close()


def _complete(db_path: Path) -> int:
    if not db_path.exists():
        return 0
    try:
        db = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
        try:
            q = "SELECT COUNT(*) FROM (SELECT idx FROM runs GROUP BY idx HAVING COUNT(*) = 2)"
            return int(db.execute(q).fetchone()[0])
        finally:
            db.close()
    except sqlite3.OperationalError:  # the table is being created
        return 0


def _cli(args: list[str], tmpdir: Path | None = None, **kw) -> subprocess.Popen:
    """``uavmpc ARGS``; with ``tmpdir``, its extracted FMUs go there (a SIGKILLed process cannot remove them)."""
    env = {**os.environ, "TMPDIR": str(tmpdir)} if tmpdir is not None else None
    return subprocess.Popen(
        UAVMPC + args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, **kw
    )


@pytest.fixture(scope="module")
def batch(fmus: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A batch of N encounters, SIGKILLed once mid-batch and resumed; its folder and what was seen."""
    tmp = tmp_path_factory.mktemp("mc_batch")
    model = tmp / "model.toml"
    model.write_text(MODEL_TOML)
    out = tmp / "batch"
    dist = str(fmus["controller"].parent)
    args = ["montecarlo", "run", "--n", str(N), "--seed", str(SEED), "--out", str(out), "--model", str(model),
            "--chunk", "1", "--workers", "2", "--dist", dist]  # fmt: skip
    db = out / "montecarlo.sqlite"
    scratch = tmp / "tmp"
    scratch.mkdir()
    first = _cli(args, scratch, start_new_session=True)
    deadline = time.monotonic() + 120
    while _complete(db) < 2 and first.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    os.killpg(first.pid, signal.SIGKILL)  # the coordinator and its pool workers, at once
    first.wait()
    before = _rows(db)
    resumed = _cli([*args, "--resume"])
    _, err = resumed.communicate(timeout=300)
    return {"out": out, "db": db, "model": parse_model(__import__("tomllib").loads(MODEL_TOML)), "before": before,
            "first_rc": first.returncode, "rc": resumed.returncode, "stderr": err}  # fmt: skip


def test_killed_batch_resumes_without_duplicates_or_gaps(batch: dict) -> None:
    assert batch["first_rc"] == -signal.SIGKILL
    assert 2 <= len({k[1] for k in batch["before"]}) < N  # killed mid-batch, with results stored
    assert batch["rc"] == 0, batch["stderr"]
    after = _rows(batch["db"])
    assert sorted(after) == sorted((SEED, i, e) for i in range(N) for e in (0, 1))  # nothing missing
    with ResultStore(batch["out"]) as store:
        assert store.duplicates() == 0 and store.count() == 2 * N
        assert store.count("status = 'ok'") == 2 * N
    for key, row in batch["before"].items():  # what was stored before the kill was kept, not redone
        assert after[key] == row
    progress = [ln for ln in batch["stderr"].splitlines() if ln.startswith("montecarlo: ") and "pairs/h" in ln]
    assert progress and all(w in progress[-1] for w in (f"{N}/{N} encounters", "running", "failed", "time to go"))


def _dies_once(job) -> list[dict]:
    """A chunk job whose worker process dies (os._exit) the first time it gets encounter 1."""
    marker = Path(job.dist) / f"died_{job.indices[0]}"
    if 1 in job.indices and not marker.exists():
        marker.write_text("")
        os._exit(1)
    return [{"seed": job.seed, "idx": i, "equipped": e, "status": "ok", "worker": str(os.getpid())}
            for i in job.indices for e in (True, False)]  # fmt: skip


def test_local_pool_worker_death_is_retried_without_loss(tmp_path: Path) -> None:
    from orchestrator.montecarlo.batch import Progress, open_batch, run_batch
    from orchestrator.montecarlo.engine import LocalEngine
    from orchestrator.montecarlo.model import DEFAULT_MODEL

    store = open_batch(tmp_path / "b", 0, DEFAULT_MODEL, resume=False)
    engine = LocalEngine(2)
    try:
        prog = run_batch(store, engine, 0, 6, DEFAULT_MODEL, str(tmp_path), 1, Progress(6, stream=None), _dies_once)
    finally:
        engine.close()
    assert (tmp_path / "died_1").exists() and prog.retried >= 1  # the pool broke, its chunks were resubmitted
    assert store.count() == 12 and store.duplicates() == 0 and store.count("status = 'ok'") == 12
    assert prog.done == 6 and prog.failed == 0
    store.close()


def test_store_never_duplicates_a_key(tmp_path: Path) -> None:
    with ResultStore(tmp_path, create=True) as store:
        row = {"seed": 1, "idx": 0, "equipped": True, "status": "ok", "min_separation": 12.5}
        assert store.write([row, dict(row, min_separation=99.0)]) == 1
        assert store.write([row]) == 0
        assert store.count() == 1 and store.duplicates() == 0
        assert next(store.query("SELECT min_separation FROM runs"))[0] == 12.5


def test_unequipped_runs_fly_the_sampled_cpa_and_the_report_counts_the_store(batch: dict, tmp_path: Path) -> None:
    db = sqlite3.connect(batch["db"])
    cols = "geometry_class, p0_horizontal_miss, p0_vertical_miss, p0_time_to_cpa, worst_horizontal_miss_distance, "
    cols += "worst_vertical_separation_at_horizontal_cpa, worst_time_of_horizontal_cpa, idx"
    single = [r for r in db.execute(f"SELECT {cols} FROM runs WHERE equipped = 0") if r[0] not in ("cooperative",)]
    pairwise = [r for r in single if r[0] not in ("multi_intruder", "static")]
    assert pairwise, "the batch has no single-intruder encounter"
    for cls, hmd, vmd, tc, hmd_flown, vmd_flown, t_flown, idx in pairwise:
        # Calm air, straight flight: the recorded CPA (every 0.1 s) is the sampled one.
        assert hmd_flown == pytest.approx(abs(hmd), abs=10.0), (idx, cls)
        assert vmd_flown == pytest.approx(abs(vmd), abs=3.0), (idx, cls)
        assert t_flown == pytest.approx(tc, abs=0.15), (idx, cls)
    rep = tmp_path / "report"
    text, files = write_report(batch["out"], rep, k_worst=2)
    report = json.loads((rep / "report.json").read_text())
    for col, name in (("nmac", "nmac"), ("loss_of_separation", "loss_of_separation")):
        for eq, key in ((1, "x1"), (0, "x0")):
            n_events = db.execute(
                f"SELECT SUM({col}) FROM runs WHERE equipped = ? AND status = 'ok'", (eq,)
            ).fetchone()[0]
            assert report["all"][name][key] == n_events
        rr = report["all"][name]
        assert rr["n1"] == rr["n0"] == N
        if rr["ratio"] is not None:
            assert rr["ci"][0] <= rr["ratio"] <= (rr["ci"][1] if rr["ci"][1] is not None else math.inf)
    per_class = db.execute("SELECT geometry_class, COUNT(*) FROM runs WHERE equipped = 1 GROUP BY 1").fetchall()
    assert {c: report["per_class"][c]["nmac"]["n1"] for c, _ in per_class} == dict(per_class)
    assert "risk ratio" in text and "95 % CI" in text
    for name in ("miss_distance_hist.png", "miss_scatter.png", "risk_ratio_by_class.png", "report.md"):
        assert (rep / name).stat().st_size > 1000
    # The worst encounters are ready to fly: their files are the encounters with the smallest separation.
    worst = sorted(db.execute("SELECT min_separation, idx FROM runs WHERE equipped = 1").fetchall())[:2]
    written = sorted(p for p in files if p.suffix == ".toml")
    assert [p.name for p in written] == [f"{k + 1:02d}_mc_s{SEED}_i{i}.toml" for k, (_, i) in enumerate(worst)]
    scn = load_scenario(written[0])
    ref = encounter_scenario(sample_encounter(batch["model"], SEED, worst[0][1]))
    assert (scn.aircraft, scn.objects) == (ref.aircraft, ref.objects)


def test_avoidance_keeps_the_separation_the_unequipped_runs_lose(batch: dict) -> None:
    db = sqlite3.connect(batch["db"])
    q = (
        "SELECT e.idx, e.geometry_class, e.min_separation, u.min_separation FROM runs e JOIN runs u "
        "ON e.idx = u.idx AND e.equipped = 1 AND u.equipped = 0 WHERE u.loss_of_separation = 1"
    )
    conflicts = db.execute(q).fetchall()
    assert conflicts, "no encounter of the batch loses separation without avoidance"
    for idx, cls, sep_eq, sep_uneq in conflicts:
        assert sep_eq > sep_uneq, (idx, cls)


def test_exported_encounter_flies_identically_with_uavmpc_run(fmus: dict[str, Path], tmp_path: Path) -> None:
    # A manoeuvring intruder: an aircraft on a fly-over waypoint, the construction's most involved case.
    model_file = tmp_path / "m.toml"
    text = FAST_TOML.replace("manoeuvre_probability = 0.0", "manoeuvre_probability = 1.0")
    model_file.write_text(text.replace("wind_speed = 0.0", "wind_speed = 8.0") + 'geometry_class = "crossing"\n')
    exp = _cli(["montecarlo", "export", "9", "3", "--model", str(model_file), "--out", str(tmp_path)])
    assert exp.wait(timeout=60) == 0, exp.stderr.read()
    path = tmp_path / "mc_s9_i3.toml"
    res = _cli(["run", str(path), "--no-plots", "--quiet", "--dist", str(fmus["controller"].parent),
                "--backend", "python", "--out", str(tmp_path / "res")])  # fmt: skip
    _, err = res.communicate(timeout=120)
    assert res.returncode == 0, err
    model = parse_model(__import__("tomllib").loads(model_file.read_text()))
    enc = sample_encounter(model, 9, 3)
    assert enc.participants[0].manoeuvre
    mine = run(encounter_scenario(enc), fmus["controller"], fmus["plant"], progress=False)
    with np.load(tmp_path / "res" / "mc_s9_i3" / "results.npz", allow_pickle=False) as f:
        np.testing.assert_array_equal(f["time"], mine.time)
        for ac in mine.aircraft:
            for n in ac.plant_names + ac.controller_names:
                if n not in ("step_time", "qp_solve_time"):  # wall-clock outputs
                    np.testing.assert_array_equal(f[f"{ac.name}/{n}"], ac.signal(n), err_msg=f"{ac.name}/{n}")
    flown = json.loads((tmp_path / "res" / "mc_s9_i3" / "metrics.json").read_text())["pairs"]
    assert [p["min_separation"] for p in flown] == [p["min_separation"] for p in run_metrics(mine)["pairs"]]
    assert len(mine.aircraft) == 2 and not mine.aircraft[1].avoid


def test_local_path_never_imports_dask() -> None:
    code = (
        "import sys; import orchestrator.commands.montecarlo, orchestrator.montecarlo.batch, "
        "orchestrator.montecarlo.report, orchestrator.montecarlo.worker, orchestrator.master; "
        "from orchestrator.montecarlo.engine import LocalEngine; e = LocalEngine(1); e.close(); "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_dask_cluster_loses_a_worker_mid_batch_and_the_store_is_complete(fmus: dict[str, Path], tmp_path: Path):
    pytest.importorskip("distributed")
    dask = str(Path(sys.executable).with_name("dask"))
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    env = {**os.environ, "TMPDIR": str(scratch)}  # the killed worker's extracted FMUs stay in here
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                              cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]  # fmt: skip
    try:
        worker = [dask, "worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard"]
        workers = [
            subprocess.Popen([*worker, "--name", f"w{k}"], cwd=ROOT, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, env=env)
            for k in (1, 2)
        ]  # fmt: skip
        procs += workers
        model = tmp_path / "model.toml"
        model.write_text(
            MODEL_TOML + 'geometry_class = { distribution = "choice", options = ["head_on", "crossing"] }\n'
        )
        out = tmp_path / "dask_batch"
        db = out / "montecarlo.sqlite"
        n = 5
        mc = _cli(["montecarlo", "run", "--n", str(n), "--seed", "2", "--out", str(out), "--model", str(model),
                   "--chunk", "1", "--scheduler", address, "--dist", str(fmus["controller"].parent)])  # fmt: skip
        deadline = time.monotonic() + 150
        while _complete(db) < 1 and mc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        done_at_kill = _complete(db)
        workers[0].kill()  # SIGKILL, mid-batch: its chunk in flight is lost
        assert workers[0].wait(timeout=30) == -signal.SIGKILL
        _, err = mc.communicate(timeout=240)
        assert mc.returncode == 0, err
        assert 1 <= done_at_kill < n
        with ResultStore(out) as store:
            assert store.duplicates() == 0 and store.count() == 2 * n
            assert store.count("status = 'ok'") == 2 * n
            assert sorted(r[0] for r in store.query("SELECT DISTINCT idx FROM runs")) == list(range(n))
            flown_by = {r[0].rsplit(":", 1)[1] for r in store.query("SELECT DISTINCT worker FROM runs")}
        assert str(workers[1].pid) in flown_by  # the surviving worker took over
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
