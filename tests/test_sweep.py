"""`cw-marl sweep`: Ray equals serial, worker faults, resume after an interrupt, no-Ray fallback."""

import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pyarrow.parquet as pq
import pytest

from cw_marl.cli import main
from cw_marl.sweep import runner
from cw_marl.sweep.grid import load_sweep
from cw_marl.sweep.runner import run_sweep

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "sweeps" / "smoke24.toml"
NUMBERS = ("key", "policy", "status", "mean_return", "ci95", "hit_rate", "fraction_of_optimal", "detail")


def _rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def _slow_sweep(tmp_path: Path, episodes: int = 2000) -> Path:
    text = SMOKE.read_text().replace("episodes = 1000", f"episodes = {episodes}").replace(
        'name = "smoke24"', 'name = "slow24"')
    p = tmp_path / "slow24.toml"
    p.write_text(text)
    return p


def _cli(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "cw_marl.cli", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def _own_ray_worker(pid: int) -> psutil.Process | None:
    """A Ray worker running a sweep job that descends from process ``pid`` (the local Ray instance the
    sweep started: its raylet forks the workers), never another one on the machine."""
    try:
        children = psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return None
    for p in children:
        try:
            if p.cmdline() and p.cmdline()[0].startswith("ray::_sweep_job"):
                return p
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
    return None


def test_own_ray_worker_finds_only_descendants_of_the_given_process():
    """A process named like a sweep worker is found under its own parent and not under another process."""
    named = subprocess.Popen(["bash", "-c", "exec -a ray::_sweep_job sleep 60"])
    other = subprocess.Popen(["sleep", "60"])
    try:
        t0 = time.time()
        while time.time() - t0 < 10 and _own_ray_worker(os.getpid()) is None:
            time.sleep(0.05)
        found = _own_ray_worker(os.getpid())
        assert found is not None and found.pid == named.pid  # ours: a child of this test
        assert _own_ray_worker(other.pid) is None  # not under another process
    finally:
        for p in (named, other):
            p.kill()
            p.wait()


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    out = tmp_path_factory.mktemp("serial")
    report = run_sweep(load_sweep(SMOKE), executor="serial", out_root=out, progress=False)
    return report, out


@pytest.mark.slow
def test_serial_sweep_table(serial):
    report, out = serial
    assert report.jobs == 24 and report.finished == 24 and report.failed == 0
    rows = _rows(Path(report.files["csv"]))
    assert len(rows) == 24 and len({r["key"] for r in rows}) == 24
    table = pq.read_table(report.files["parquet"]).to_pylist()
    assert [r["key"] for r in table] == [r["key"] for r in rows]
    opt = [r for r in rows if r["policy"] == "optimal"]
    for r in opt:  # the optimum's Monte Carlo return agrees with its exact value (value iteration, in its detail)
        exact = float(re.search(r"V=([0-9.]+)", r["detail"]).group(1))
        assert abs(float(r["mean_return"]) - exact) <= 2 * float(r["ci95"]), r  # ~4 sigma
    assert all(Path(v).exists() for v in report.files.values())


@pytest.mark.slow
def test_ray_sweep_equals_serial(serial, tmp_path):
    report, _ = serial
    ray_report = run_sweep(load_sweep(SMOKE), executor="ray", workers=2, out_root=tmp_path, progress=False)
    assert ray_report.executor == "ray" and ray_report.finished == 24
    a = [{k: r[k] for k in NUMBERS} for r in _rows(Path(report.files["csv"]))]
    b = [{k: r[k] for k in NUMBERS} for r in _rows(Path(ray_report.files["csv"]))]
    assert a == b  # exactly the same numbers (same seeds), row for row


@pytest.mark.slow
def test_killing_a_ray_worker_loses_no_job(serial, tmp_path):
    proc = _cli("sweep", "--config", str(_slow_sweep(tmp_path)), "--executor", "ray", "--workers", "2",
                "--out", str(tmp_path), "--json")
    killed = None
    t0 = time.time()
    while killed is None and time.time() - t0 < 240 and proc.poll() is None:
        p = _own_ray_worker(proc.pid)
        if p is not None:
            p.send_signal(signal.SIGKILL)
            killed = p.pid
        time.sleep(0.2)
    out, err = proc.communicate(timeout=600)
    assert killed is not None, "no Ray worker was seen running a job"
    report = json.loads(out)
    assert report["jobs"] == 24 and report["finished"] + report["failed"] == 24
    rows = _rows(tmp_path / "slow24" / "results.csv")
    assert len(rows) == 24 and len({r["key"] for r in rows}) == 24  # none lost, none twice
    assert {r["status"] for r in rows} <= {"finished", "failed"}


@pytest.mark.slow
def test_interrupted_sweep_resumes_without_recomputing(tmp_path):
    cfg = _slow_sweep(tmp_path)
    # a shell's background job inherits SIGINT ignored (and Python then installs no handler): restore it
    proc = _cli("sweep", "--config", str(cfg), "--executor", "serial", "--out", str(tmp_path),
                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    jobs_dir = tmp_path / "slow24" / "jobs"
    t0 = time.time()
    while time.time() - t0 < 240 and len(list(jobs_dir.glob("*.json"))) < 5:
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=60)
    done_before = {p.name: p.stat().st_mtime_ns for p in jobs_dir.glob("*.json")}
    assert 5 <= len(done_before) < 24
    report = run_sweep(load_sweep(cfg), executor="serial", out_root=tmp_path, progress=False)
    assert report.skipped == len(done_before) and report.ran == 24 - len(done_before) and report.finished == 24
    for name, mtime in done_before.items():
        assert (jobs_dir / name).stat().st_mtime_ns == mtime  # not recomputed


@pytest.mark.slow
def test_a_failing_job_is_retried_then_recorded(tmp_path, monkeypatch):
    sweep = load_sweep(SMOKE)
    bad = sweep.jobs[3].key
    calls = {"n": 0}
    real = runner.run_job

    def flaky(config, models_dir):
        from cw_marl.sweep.grid import job_key

        if job_key(config) == bad:
            calls["n"] += 1
            raise RuntimeError("boom")
        return real(config, models_dir)

    monkeypatch.setattr(runner, "run_job", flaky)
    report = run_sweep(sweep, executor="serial", out_root=tmp_path, progress=False)
    assert calls["n"] == sweep.retries + 1
    assert report.failed == 1 and report.finished == 23 and "boom" in report.failures[0]["error"]
    row = next(r for r in _rows(Path(report.files["csv"])) if r["key"] == bad)
    assert row["status"] == "failed" and "boom" in row["error"]


@pytest.mark.slow
def test_without_ray_the_process_pool_runs_and_says_so_once(tmp_path):
    code = ("import sys; sys.modules['ray'] = None; from cw_marl.cli import main; "
            f"sys.exit(main(['sweep', '--config', {str(SMOKE)!r}, '--workers', '2', '--out', {str(tmp_path)!r}, "
            "'--json']))")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600,
                       env={**os.environ, "TQDM_DISABLE": "1"})
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stderr.count("Ray is not installed") == 1
    report = json.loads(r.stdout)
    assert report["executor"] == "process" and report["finished"] == 24


@pytest.mark.parametrize("text, needle", [
    ("[grid]\nn_users = [3]\nmethod = ['optimal']\ncolour = [1]\n", "colour"),
    ("[grid]\nn_users = [3]\nmethod = ['bogus']\n", "bogus"),
    ("[grid]\nn_users = [3]\n", "method"),
    ("[grid]\nn_users = [1]\nmethod = ['random']\n", "n_users"),
    ("[grid]\nn_users = [3]\nmethod = ['random']\npattern = ['x']\n", "patterns.x"),
    ("[sweep]\nretries = -1\n[grid]\nn_users = [3]\nmethod = ['random']\n", "retries"),
    ("[evaluate]\nepisodez = 3\n[grid]\nn_users = [3]\nmethod = ['random']\n", "episodez"),
    ("not toml [", "TOML"),
    ("[grid]\nn_users = [4]\nmethod = ['random']\ngrid = ['2x2']\n", "grid applies to topology 'grid'"),
    ("[grid]\ntopology = ['graph']\nmethod = ['random']\nedges = []\n", "edges must be a non-empty list"),
    ("[grid]\ntopology = ['grid']\nmethod = ['random']\ngrid = ['1x1']\n", "grid"),
])
def test_bad_sweep_files(tmp_path, capsys, text, needle):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ValueError, match=needle):
        load_sweep(p)
    assert main(["sweep", "--config", str(p), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1


def test_a_sweep_names_graphs_as_every_command_does(tmp_path, capsys):
    """edges (relative to the sweep file), grid and graph_seed cross only their own topology's jobs, and a
    job's number is the one ``cw-marl compare`` gives on the same world flags."""
    (tmp_path / "g.csv").write_text("0,1,1\n1,2,2\n2,3,1\n0,3,2\n")
    p = tmp_path / "graphs.toml"
    p.write_text("[sweep]\nname = 'graphs'\n[grid]\ntopology = ['graph', 'grid', 'geometric']\n"
                 "n_users = [6]\nedges = ['g.csv']\ngrid = ['2x3']\ngraph_seed = [1, 2]\n"
                 "method = ['myopic']\n[evaluate]\nepisodes = 300\n")
    with pytest.raises(ValueError, match=r"graph6\[g\].*must be connected"):  # the edge file has 4 users
        load_sweep(p)
    p.write_text(p.read_text().replace("'geometric'", "'ring'"))
    with pytest.raises(ValueError, match="graph_seed applies to topology 'geometric'"):
        load_sweep(p)
    p.write_text(p.read_text().replace("n_users = [6]\n", "").replace("graph_seed = [1, 2]\n", "")
                 .replace(", 'ring'", ""))
    jobs = load_sweep(p).jobs
    assert sorted(j.label.split("/")[0] for j in jobs) == ["graph4[g]", "grid6[2x3]"]
    run_sweep(load_sweep(p), out_root=tmp_path / "out", executor="serial", progress=False)
    rows = {r["topology"]: r for r in _rows(tmp_path / "out" / "graphs" / "results.csv")}
    rc = main(["compare", "--topology", "graph", "--edges", str(tmp_path / "g.csv"), "--policies", "myopic",
               "--episodes", "300", "--out", str(tmp_path / "cmp"), "--json"])
    assert rc == 0
    (row,) = json.loads(capsys.readouterr().out)["rows"]
    assert float(rows["graph"]["mean_return"]) == pytest.approx(row["mean_return"], abs=1e-12)
