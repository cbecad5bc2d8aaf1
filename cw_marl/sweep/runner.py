"""Run a sweep's jobs (Ray, a local process pool, or serially), keep every result, gather one table.

Results live under ``logs/sweeps/NAME/jobs/``: ``<key>.json`` (the job's config, status, row or error)
and ``<key>.npy`` (its per-episode returns, for paired fractions of the optimum). Both are written
atomically; a job whose JSON says ``finished`` is skipped on rerun, so an interrupted sweep resumes. The
table is built from these files, one row per job key: a job that ran twice (a retry after a worker died
mid-job) still gives one row.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
import traceback
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cw_marl.model.validation import ConfigError
from cw_marl.sweep.grid import DEFAULTS, Job, Sweep, graph_of
from cw_marl.sweep.jobs import run_job

EXECUTORS = ("auto", "ray", "process", "serial")


@dataclass
class SweepReport:
    name: str
    executor: str
    jobs: int
    skipped: int
    ran: int
    finished: int
    failed: int
    seconds: float
    files: dict = field(default_factory=dict)
    failures: list = field(default_factory=list)

    @property
    def jobs_per_minute(self) -> float:
        return self.ran / (self.seconds / 60.0) if self.seconds > 0 else math.nan

    def to_dict(self) -> dict:
        return {**self.__dict__, "jobs_per_minute": round(self.jobs_per_minute, 2)}


class ResultStore:
    def __init__(self, root: Path):
        self.root = Path(root)
        self.jobs_dir = self.root / "jobs"
        self.jobs_dir.mkdir(parents=True, exist_ok=True)

    def _path(self, key: str, ext: str) -> Path:
        return self.jobs_dir / f"{key}.{ext}"

    def status(self, key: str) -> str | None:
        p = self._path(key, "json")
        if not p.exists():
            return None
        try:
            return json.loads(p.read_text()).get("status")
        except (OSError, json.JSONDecodeError):
            return None  # a torn file from a killed run: the job runs again

    def write(self, job: Job, status: str, result: dict | None = None, error: str | None = None,
              attempts: int = 1) -> None:
        if result is not None and result.get("returns") is not None:
            tmp = self._path(job.key, "tmp.npy")
            np.save(tmp, result["returns"])
            tmp.replace(self._path(job.key, "npy"))
        doc = {"key": job.key, "label": job.label, "status": status, "config": job.config, "attempts": attempts,
               "row": None if result is None else result["row"], "error": error,
               "seconds": None if result is None else result["seconds"]}
        tmp = self._path(job.key, "json.tmp")
        tmp.write_text(json.dumps(doc, indent=1))
        tmp.replace(self._path(job.key, "json"))

    def read(self, key: str) -> dict | None:
        p = self._path(key, "json")
        return json.loads(p.read_text()) if p.exists() else None

    def returns(self, key: str) -> np.ndarray | None:
        p = self._path(key, "npy")
        return np.load(p) if p.exists() else None


# ----------------------------------------------------------------------------------------- executors
def _ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def _describe(exc: BaseException) -> str:
    last = traceback.format_exception_only(type(exc), exc)[-1].strip()
    return last[:500]


def _serial(jobs, models_dir, retries, on_done):
    for job in jobs:
        for attempt in range(1, retries + 2):
            try:
                on_done(job, run_job(job.config, models_dir), None, attempt)
                break
            except Exception as exc:  # noqa: BLE001 - recorded as the job's error
                if attempt == retries + 1:
                    on_done(job, None, _describe(exc), attempt)


def _process_pool(jobs, models_dir, retries, workers, on_done):
    """Rounds on a fresh pool: a job that raised, or was in the pool when a worker died, runs again in the
    next round until it has had ``retries + 1`` attempts."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    attempts = defaultdict(int)
    todo = list(jobs)
    ctx = mp.get_context("spawn")  # torch and numba do not like fork
    while todo:
        round_jobs, todo = todo, []
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futures = {}
            for job in round_jobs:
                attempts[job.key] += 1
                futures[pool.submit(run_job, job.config, models_dir)] = job
            for fut in as_completed(futures):
                job = futures[fut]
                try:
                    result = fut.result()
                except Exception as exc:  # noqa: BLE001 - incl. BrokenProcessPool when a worker died
                    if attempts[job.key] > retries:
                        on_done(job, None, _describe(exc), attempts[job.key])
                    else:
                        todo.append(job)
                    continue
                on_done(job, result, None, attempts[job.key])


def _sweep_job(config: dict, models_dir: str) -> dict:
    return run_job(config, models_dir)


def _ray(jobs, models_dir, retries, workers, address, on_done):
    import contextlib

    # Ray's driver prints worker-death notices on stdout; keep stdout for the sweep's own output (--json)
    with contextlib.redirect_stdout(sys.stderr):
        _ray_session(jobs, models_dir, retries, workers, address, on_done)


def _ray_session(jobs, models_dir, retries, workers, address, on_done):
    import ray

    started = not ray.is_initialized()
    if started:
        kw = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
        if address is None:
            # a local instance: sweep jobs are the main work here, so workers run at normal priority
            # (Ray's default niceness 15 starves them next to any other process)
            os.environ.setdefault("RAY_worker_niceness", "0")
            kw.update(num_cpus=workers, object_store_memory=256 * 2**20)
        ray.init(address=address, **kw)
    try:
        _ray_loop(jobs, models_dir, retries, on_done)
    finally:
        if started:
            ray.shutdown()


def _ray_loop(jobs, models_dir, retries, on_done):
    import ray

    # max_retries: the task reruns if its worker dies; retry_exceptions: and if it raises
    remote = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=True)(_sweep_job)
    refs = {remote.remote(job.config, models_dir): job for job in jobs}
    while refs:
        done, _ = ray.wait(list(refs), num_returns=1)
        for ref in done:
            job = refs.pop(ref)
            try:
                on_done(job, ray.get(ref), None, None)
            except Exception as exc:  # noqa: BLE001 - after Ray's own retries: recorded as failed
                on_done(job, None, _describe(exc), retries + 1)


# ------------------------------------------------------------------------------------------------ run
def run_sweep(sweep: Sweep, executor: str = DEFAULTS.executor, address: str | None = None,
              workers: int | None = DEFAULTS.workers, models_dir: str | Path = DEFAULTS.models_dir,
              out_root: str | Path = DEFAULTS.out_root, progress: bool = True, gather: bool = True) -> SweepReport:
    """Run the jobs not yet finished under ``out_root/<name>/`` and gather the table (defaults:
    :class:`~cw_marl.sweep.grid.SweepSettings`)."""
    if executor not in EXECUTORS:
        raise ConfigError(f"executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    workers = workers or os.cpu_count() or 1
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    if executor == "auto":
        if _ray_available():
            executor = "ray"
        else:
            print("cw-marl sweep: Ray is not installed; running on a local process pool "
                  "(pip install -e '.[ray]' for Ray)", file=sys.stderr)
            executor = "process"
    if executor == "ray" and not _ray_available():
        raise ConfigError("executor 'ray' needs Ray: pip install -e '.[ray]'")
    if address is not None and executor != "ray":
        raise ConfigError("--address needs the Ray executor")
    store = ResultStore(Path(out_root) / sweep.name)
    models_dir = str(Path(models_dir).resolve())
    pending = [j for j in sweep.jobs if store.status(j.key) != "finished"]
    report = SweepReport(sweep.name, executor, len(sweep.jobs), len(sweep.jobs) - len(pending), 0, 0, 0, 0.0)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(pending), unit="job", desc=f"sweep {sweep.name}", disable=None)

    def on_done(job: Job, result: dict | None, error: str | None, attempts: int | None) -> None:
        report.ran += 1
        if error is None:
            store.write(job, "finished", result, attempts=attempts or 1)
        else:
            store.write(job, "failed", error=error, attempts=attempts or 1)
            report.failures.append({"job": job.label, "error": error})
        if bar is not None:
            bar.update(1)
            bar.set_postfix(failed=len(report.failures))

    t0 = time.perf_counter()
    try:
        if executor == "serial":
            _serial(pending, models_dir, sweep.retries, on_done)
        elif executor == "process":
            _process_pool(pending, models_dir, sweep.retries, workers, on_done)
        else:
            _ray(pending, models_dir, sweep.retries, workers, address, on_done)
    finally:
        if bar is not None:
            bar.close()
        report.seconds = time.perf_counter() - t0
    statuses = [store.status(j.key) for j in sweep.jobs]
    report.finished = statuses.count("finished")
    report.failed = statuses.count("failed")
    if gather:
        report.files = write_table(sweep, store)
    return report


# --------------------------------------------------------------------------------------------- gather
def table_rows(sweep: Sweep, store: ResultStore) -> list[dict]:
    """One row per job of the sweep, with the paired fraction of the optimum where the grid has it."""
    from cw_marl.evaluate import Evaluation, paired_ratio

    rows, docs = [], {}
    for job in sweep.jobs:
        docs[job.key] = store.read(job.key)
    group_of = {}
    for job in sweep.jobs:
        c = job.config
        group_of[job.key] = json.dumps({k: v for k, v in c.items() if k != "method"}, sort_keys=True)
    optimal = {group_of[j.key]: j.key for j in sweep.jobs if j.config["method"] == "optimal"
               and docs[j.key] and docs[j.key]["status"] == "finished"}
    for job in sweep.jobs:
        c, doc = job.config, docs[job.key]
        row = {"key": job.key, "topology": c["topology"], "graph": json.dumps(graph_of(c)) if graph_of(c) else "",
               "n_users": c["n_users"], "pattern": c["pattern"],
               "travel_slots": c["travel_slots"], "gamma": c["gamma"], "seed": c["seed"], "policy": c["method"],
               "status": doc["status"] if doc else "missing", "mean_return": None, "ci95": None,
               "hit_rate": None, "fraction_of_optimal": None, "fraction_ci95": None, "episodes": 0,
               "detail": "", "error": doc.get("error") if doc else None, "attempts": doc.get("attempts") if doc else 0}
        if doc and doc["row"]:
            row.update({k: doc["row"][k] for k in ("mean_return", "ci95", "hit_rate", "episodes", "detail")})
        opt_key = optimal.get(group_of[job.key])
        if row["mean_return"] is not None and opt_key is not None:
            a, b = store.returns(job.key), store.returns(opt_key)
            if a is not None and b is not None and len(a) == len(b):
                ev = lambda r: Evaluation("", float(r.mean()), 0.0, 0.0, len(r), 0, r)  # noqa: E731
                row["fraction_of_optimal"], row["fraction_ci95"] = paired_ratio(ev(a), ev(b))
        rows.append(row)
    return rows


def write_table(sweep: Sweep, store: ResultStore) -> dict:
    import csv

    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = table_rows(sweep, store)
    root = store.root
    files = {"csv": root / "results.csv", "parquet": root / "results.parquet"}
    with files["csv"].open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None else v) for k, v in r.items()})
    pq.write_table(pa.Table.from_pylist(rows), files["parquet"])
    files.update(write_plots(rows, root))
    return {k: str(v) for k, v in files.items()}


def write_plots(rows: list[dict], root: Path) -> dict:
    """The compare plot per (topology, pattern, travel slots, gamma, seed) over the user counts."""
    from cw_marl.registry import names
    from cw_marl.viz.compare_plot import Point, plot_points

    groups = defaultdict(list)
    for r in rows:
        groups[(r["topology"], r["pattern"], r["travel_slots"], r["gamma"], r["seed"])].append(r)
    out = {}
    for (topo, pattern, n, gamma, seed), rs in groups.items():
        if topo == "two_user":
            continue
        policies = tuple(p for p in names() if any(r["policy"] == p for r in rs))
        points = [Point(r["n_users"], r["policy"], r["mean_return"], r["ci95"]) for r in rs]
        path = root / f"plot_{topo}_{pattern}_n{n}_g{gamma}_s{seed}.png"
        plot_points(points, policies, gamma, path, f"{topo}, {pattern} users, n = {n}, gamma = {gamma}, seed {seed}")
        out[f"plot_{topo}_{pattern}_n{n}_g{gamma}_s{seed}"] = path
    return out
