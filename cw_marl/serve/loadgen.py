"""Load generator for ``cw-marl bench serve``: the service in its own process, clients on loopback.

Each client is one kept-alive HTTP/1.1 connection driving one session through pre-recorded PettingZoo
observations of the model's env (so every request is a real, valid UAV observation) and the ``slot`` it
acts for, as :class:`cw_marl.client.PolicyClient` sends it. Clients are asyncio streams writing raw
requests: the generator must cost less CPU than the server it measures on 2 cores.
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
                 timeout: float = 60.0) -> subprocess.Popen:
    """``cw-marl serve`` in a subprocess; returns once ``/v1/health`` answers."""
    cmd = [sys.executable, "-m", "cw_marl.cli", "serve", "--models", str(models_dir), "--port", str(port),
           *(extra or [])]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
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
                  warmup_until: float, interval: float | None = None, offset: float = 0.0) -> int:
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
        body = b'{"slot":%d,' % i + bodies[i % len(bodies)][1:]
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
             warmup: float = 1.0, rate: float | None = None) -> dict:
    """``concurrency`` sessions for ``seconds`` (after ``warmup``): as fast as the service answers, or at
    ``rate`` requests/s in total on a fixed schedule (each session at ``rate / concurrency``)."""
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
                                              concurrency) for k, s in enumerate(sessions)))

    errors = asyncio.run(main())
    lat = np.array(latencies) * 1e3
    return {"concurrency": concurrency, "offered_per_s": rate, "requests": int(lat.size), "errors": int(sum(errors)),
            "requests_per_s": round(lat.size / seconds, 1), "p50_ms": round(float(np.percentile(lat, 50)), 3),
            "p99_ms": round(float(np.percentile(lat, 99)), 3), "seconds": seconds}


def bench_serve(models_dir: str | Path = SHIPPED_MODELS, model: str = "ring4_hetero", seconds: float = 8.0) -> dict:
    models_dir = Path(models_dir)
    observations = recorded_observations(models_dir / f"{model}.pt")
    port = free_port()
    proc = start_server(models_dir, port)
    try:
        capacity = run_load(port, model, observations, concurrency=64, seconds=seconds)
        loaded = run_load(port, model, observations, concurrency=64, seconds=seconds, rate=2000.0)
        single = run_load(port, model, observations, concurrency=1, seconds=min(seconds, 4.0))
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    return {"model": model, "sessions_64_at_2000_per_s": loaded, "sessions_64_closed_loop": capacity,
            "single_session": single,
            "setup": "cw-marl serve in its own process, asyncio keep-alive clients on loopback, one session per "
                     "client, recorded PettingZoo observations; 2-core machine shared by server and clients. "
                     "at_2000_per_s: open loop, 64 sessions each on a fixed schedule (latency from the scheduled "
                     "send); closed_loop: each session sends its next request when the answer is in (capacity; "
                     "its latency is 64 / throughput by Little's law)"}
