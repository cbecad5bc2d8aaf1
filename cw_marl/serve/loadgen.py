"""Load generator for ``cw-marl bench serve``: the service in its own process, clients on loopback.

Each client is one kept-alive HTTP/1.1 connection driving one session through pre-recorded PettingZoo
observations of the model's env (so every request is a real, valid UAV observation) and the ``slot`` it
acts for, as :class:`cw_marl.client.PolicyClient` sends it. Clients are asyncio streams writing raw
requests: the generator must cost less CPU than the server it measures on 2 cores.

On a machine of two or more cores the generator runs on the last core only (``sched_setaffinity``) while
the service may use all of them: a fixed share for the generator, which otherwise takes what the service
needs at the moments it needs it (docs/PERFORMANCE.md measures both). ``bench_serve(repeat=R)`` runs the
whole benchmark R times, a fresh service each time, and reports every figure's median and worst run.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np

from cw_marl.models import FOLDER as SHIPPED_MODELS


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(models_dir: str | Path, port: int, extra: list[str] | None = None,
                 timeout: float = 60.0, env_extra: dict | None = None, source: str | Path | None = None
                 ) -> subprocess.Popen:
    """``cw-marl serve`` in a subprocess; returns once ``/v1/health`` answers. ``source``: run the
    ``cw_marl`` package of that source tree instead (an older version, ``git archive``), with this Python."""
    cmd = [sys.executable, "-m", "cw_marl.cli", "serve", "--models", str(models_dir), "--port", str(port),
           *(extra or [])]
    env = {**os.environ, "OMP_NUM_THREADS": "1", **(env_extra or {})}
    if source is not None:
        env["PYTHONPATH"] = str(Path(source).resolve())
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env,
                            cwd=None if source is None else str(source))
    t0 = time.time()
    while time.time() - t0 < timeout:
        if proc.poll() is not None:
            raise RuntimeError(f"cw-marl serve exited: {proc.stderr.read().decode()[-500:]}")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/v1/health", timeout=1) as r:
                if r.status == 200:
                    return proc
        except OSError:
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError("cw-marl serve did not come up")


def recorded_observations(model_path: Path, episodes: int = 4, seed: int = 0) -> list[tuple[list, list]]:
    """PettingZoo observations of the model's env under its own policy (valid inputs for the service)."""
    import cw_marl

    pol = cw_marl.load_policy(model_path)
    env = cw_marl.ChaseOrWaitEnv(**pol.env_config)
    out = []
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        pol.reset()
        while env.agents:
            o = obs["uav_0"]
            out.append((o["observation"].tolist(), o["action_mask"].astype(int).tolist()))
            obs, *_ = env.step(pol.act(obs))
    return out


async def _client(port: int, session: str, bodies: list[bytes], stop_at: float, latencies: list[float],
                  warmup_until: float, interval: float | None = None, offset: float = 0.0, slots: bool = True) -> int:
    """Closed loop (``interval`` None: the next request as soon as the answer is in) or open loop (one
    request every ``interval`` s on a fixed schedule; latency counted from the scheduled time, so a slow
    answer delays and is charged to the requests behind it: no coordinated omission)."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    head = (f"POST /v1/sessions/{session}/act HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            f"Content-Length: ").encode()
    n = errors = 0
    i = 0  # requests sent = the slot of the next one (every answer is a 200 unless counted as an error)
    start = time.perf_counter() + offset
    while True:
        now = time.perf_counter()
        if now >= stop_at:
            break
        body = b'{"slot":%d,' % i + bodies[i % len(bodies)][1:] if slots else bodies[i % len(bodies)]
        if interval is not None:
            scheduled = start + i * interval
            if scheduled > now:
                await asyncio.sleep(scheduled - now)
            t0 = scheduled
        else:
            t0 = time.perf_counter()
        i += 1
        writer.write(head + str(len(body)).encode() + b"\r\n\r\n" + body)
        status_line = await reader.readuntil(b"\r\n")
        headers = await reader.readuntil(b"\r\n\r\n")
        length = 0
        for line in headers.split(b"\r\n"):
            if line.lower().startswith(b"content-length:"):
                length = int(line.split(b":")[1])
        await reader.readexactly(length)
        t1 = time.perf_counter()
        if not status_line.startswith(b"HTTP/1.1 200"):
            errors += 1
        if t0 >= warmup_until:
            latencies.append(t1 - t0)
            n += 1
    writer.close()
    return errors


def _create_session(port: int, model: str) -> str:
    req = urllib.request.Request(f"http://127.0.0.1:{port}/v1/sessions", data=json.dumps({"model": model}).encode(),
                                 headers={"Content-Type": "application/json"}, method="POST")
    with urllib.request.urlopen(req) as r:
        return json.loads(r.read())["session_id"]


def run_load(port: int, model: str, observations: list[tuple[list, list]], concurrency: int, seconds: float,
             warmup: float = 1.0, rate: float | None = None, slots: bool = True) -> dict:
    """``concurrency`` sessions for ``seconds`` (after ``warmup``): as fast as the service answers, or at
    ``rate`` requests/s in total on a fixed schedule (each session at ``rate / concurrency``). ``slots``:
    each act carries its slot (a service before the idempotent acts refuses the field)."""
    sessions = [_create_session(port, model) for _ in range(concurrency)]
    bodies = [json.dumps({"observation": o, "action_mask": m}).encode() for o, m in observations]
    latencies: list[float] = []

    async def main() -> list[int]:
        t0 = time.perf_counter()
        stop = t0 + warmup + seconds
        # each client starts at another point of the recorded episodes
        interval = None if rate is None else concurrency / rate
        return await asyncio.gather(*(_client(port, s, bodies[k * 7 % len(bodies):] + bodies, stop, latencies,
                                              t0 + warmup, interval, 0.0 if interval is None else k * interval /
                                              concurrency, slots) for k, s in enumerate(sessions)))

    errors = asyncio.run(main())
    lat = np.array(latencies) * 1e3
    return {"concurrency": concurrency, "offered_per_s": rate, "requests": int(lat.size), "errors": int(sum(errors)),
            "requests_per_s": round(lat.size / seconds, 1), "p50_ms": round(float(np.percentile(lat, 50)), 3),
            "p99_ms": round(float(np.percentile(lat, 99)), 3), "seconds": seconds}


#: the figures of one phase and which way is worse
FIGURES = {"requests_per_s": min, "p50_ms": max, "p99_ms": max, "errors": max}
PHASES = ("sessions_64_at_2000_per_s", "sessions_64_closed_loop", "single_session")


def cpu_times() -> dict | None:
    """The machine's CPU time so far (``/proc/stat``, clock ticks): busy, idle and stolen (by the hypervisor
    from a virtual machine); None where there is no ``/proc/stat``."""
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    user, nice, system, idle, iowait, irq, softirq, steal = (fields + [0] * 8)[:8]
    return {"busy": user + nice + system + irq + softirq, "idle": idle + iowait, "steal": steal}


def client_cpus() -> set[int] | None:
    """The cores the load generator runs on: the last one, where there are two or more (None: all)."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    return {cpus[-1]} if len(cpus) >= 2 else None


def bench_once(models_dir: Path, model: str, observations, seconds: float, profile: str | Path | None = None,
               source: str | Path | None = None, slots: bool = True) -> dict:
    """One run: a fresh service, closed loop (capacity), open loop at 2,000/s, one session."""
    port = free_port()
    env_extra = {}
    if profile is not None:
        from cw_marl.serve.trace import ENV

        env_extra[ENV] = str(profile)
    proc = start_server(models_dir, port, env_extra=env_extra, source=source)
    everything = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    pinned = client_cpus()
    marks = {}
    cpu0 = cpu_times()
    try:
        if pinned is not None:
            os.sched_setaffinity(0, pinned)
        marks["closed"] = time.perf_counter()
        capacity = run_load(port, model, observations, concurrency=64, seconds=seconds, slots=slots)
        marks["open"] = time.perf_counter()
        loaded = run_load(port, model, observations, concurrency=64, seconds=seconds, rate=2000.0, slots=slots)
        marks["single"] = time.perf_counter()
        single = run_load(port, model, observations, concurrency=1, seconds=min(seconds, 4.0), slots=slots)
        marks["end"] = time.perf_counter()
    finally:
        if pinned is not None:
            os.sched_setaffinity(0, everything)
        proc.terminate()
        proc.wait(timeout=20)
    out = {"sessions_64_at_2000_per_s": loaded, "sessions_64_closed_loop": capacity, "single_session": single}
    cpu1 = cpu_times()
    if cpu0 is not None and cpu1 is not None:  # a run on a machine that was not quiet says so
        d = {k: cpu1[k] - cpu0[k] for k in cpu0}
        total = max(sum(d.values()), 1)
        out["cpu"] = {"busy": round(d["busy"] / total, 3), "idle": round(d["idle"] / total, 3),
                      "stolen": round(d["steal"] / total, 3)}
    if profile is not None:
        from cw_marl.serve.trace import tail_shares

        out["profile"] = {"closed_loop": tail_shares(profile, marks["closed"] + 1.0, marks["open"]),
                          "at_2000_per_s": tail_shares(profile, marks["open"] + 1.0, marks["single"])}
    return out


def summarise(runs: list[dict]) -> dict:
    """Every figure of every phase over the runs: its median and its worst (the lowest throughput, the
    highest latency or error count)."""
    out = {}
    for phase in PHASES:
        out[phase] = {}
        for fig, worse in FIGURES.items():
            values = [r[phase][fig] for r in runs]
            out[phase][fig] = {"median": round(float(np.median(values)), 3), "worst": worse(values)}
    return out


def bench_serve(models_dir: str | Path = SHIPPED_MODELS, model: str = "ring4_hetero", seconds: float = 8.0,
                repeat: int = 1, profile: bool = False, source: str | Path | None = None,
                progress: bool = False) -> dict:
    """``repeat`` back-to-back runs of :func:`bench_once` and their :func:`summarise`; ``profile``: the
    service traces every act (:mod:`cw_marl.serve.trace`) and each run reports the spans of its slowest
    1%. ``source``: benchmark the service of another source tree (its acts sent without ``slot`` when that
    service predates them)."""
    import tempfile

    from cw_marl.model.validation import check_int

    check_int("repeat", repeat, 1, 100)
    if source is not None and not (Path(source) / "cw_marl" / "serve" / "app.py").is_file():
        from cw_marl.model.validation import ConfigError

        raise ConfigError(f"source: {source} is not a cw-marl source tree (it has no cw_marl/serve/app.py)")
    observations = recorded_observations(Path(models_dir) / f"{model}.pt")
    if source is not None:  # that tree's own checkpoints (its loader reads its format)
        models_dir = Path(source) / "models"
    # an act carries its slot unless that tree's act request has no slot field (before the idempotent acts)
    slots = source is None or "slot: Slot" in (Path(source) / "cw_marl" / "serve" / "app.py").read_text()
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeat):
            trace = Path(tmp) / f"trace{r}.npz" if profile else None
            runs.append(bench_once(models_dir, model, observations, seconds, trace, source, slots))
            if progress:
                row = runs[-1]
                stolen = row.get("cpu", {}).get("stolen")
                print(f"run {r + 1}/{repeat}: open loop p50 {row[PHASES[0]]['p50_ms']} ms, p99 "
                      f"{row[PHASES[0]]['p99_ms']} ms; closed loop {row[PHASES[1]]['requests_per_s']}/s"
                      + ("" if stolen is None else f"; CPU stolen by the host {stolen:.1%}"),
                      file=sys.stderr, flush=True)
    summary = summarise(runs)
    gil = None
    if profile:  # the forward pass's GIL contention, measured in this process (no service running)
        from cw_marl.serve.trace import gil_contention

        gil = gil_contention(model)
    out = {"model": model, "repeat": repeat, "source": None if source is None else str(source),
           **{phase: {fig: v["median"] for fig, v in summary[phase].items()} for phase in PHASES},
           "worst": {phase: {fig: v["worst"] for fig, v in summary[phase].items()} for phase in PHASES},
           "runs": runs,
           **({"gil": gil} if gil is not None else {}),
           "load": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
           "client_cpus": sorted(client_cpus() or []),
           "setup": "cw-marl serve in its own process, asyncio keep-alive clients on loopback, one session per "
                    "client, recorded PettingZoo observations; the clients pinned to the last core, the service "
                    "on every core. at_2000_per_s: open loop, 64 sessions each on a fixed schedule (latency "
                    "from the scheduled send); closed_loop: each session sends its next request when the "
                    "answer is in (capacity; its latency is 64 / throughput by Little's law). Top-level "
                    "figures: the median over the runs; worst: the worst run's."}
    return out
