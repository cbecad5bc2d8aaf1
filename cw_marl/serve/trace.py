"""Where an act's time goes inside ``cw-marl serve``: per-request spans, for ``cw-marl bench serve --profile``.

With ``CW_MARL_SERVE_TRACE=FILE`` in its environment, ``cw-marl serve`` wraps (it does not change) the act
path's steps and, at shutdown, writes every act's timestamps (``time.perf_counter``, seconds) to ``FILE``
(``.npz``), plus every garbage collection's start and end. The spans of one act, in order:

- ``parse``: the body received, parsed and checked, until the act is queued for its model;
- ``queue``: queued until its micro-batch leaves for the forward pass (the batch timer, and any earlier
  batch still in the forward pass);
- ``hop_in``: the batch handed to the forward-pass thread until that thread starts it;
- ``forward``: the batched network step (the thread, torch);
- ``hop_out``: the forward pass done until the act's handler runs again on the event loop;
- ``send``: the answer encoded and written.

:func:`tail_shares` turns a trace into each span's share of the slowest acts, with the share of those
acts that overlapped a garbage collection. Nothing is recorded unless the variable is set: the hot path is
the unwrapped one.
"""

from __future__ import annotations

import contextvars
import gc
import os
import time
from pathlib import Path

import numpy as np

ENV = "CW_MARL_SERVE_TRACE"
SPANS = ("parse", "queue", "hop_in", "forward", "hop_out", "send")
#: the timestamps of one act: its spans run between consecutive ones
MARKS = ("arrive", "enqueued", "batch", "forward_start", "forward_end", "resumed", "sent")

_current: contextvars.ContextVar[dict | None] = contextvars.ContextVar("cw_marl_act_trace", default=None)


class Tracer:
    """Records the marks of every act and the garbage collections (see the module docstring)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.acts: list[dict] = []
        self.gc_spans: list[tuple[float, float, int]] = []
        self._gc_start = 0.0

    def install(self) -> None:
        from cw_marl.serve import app, sessions

        clock = time.perf_counter
        tracer = self

        fast = app.GuardMiddleware._fast

        async def traced_fast(self, session_id, receive, send):
            marks = {"arrive": clock()}
            token = _current.set(marks)
            try:
                async def timed_send(message):
                    if message["type"] == "http.response.start":
                        marks["resumed"] = clock()
                    await send(message)
                    if message["type"] == "http.response.body":
                        marks["sent"] = clock()

                await fast(self, session_id, receive, timed_send)
            finally:
                _current.reset(token)
            if len(marks) == len(MARKS):
                tracer.acts.append(marks)

        app.GuardMiddleware._fast = traced_fast

        enqueue = sessions.ModelBatcher.enqueue

        def traced_enqueue(self, p):
            marks = _current.get()
            if marks is not None:
                marks["enqueued"] = clock()
                p.trace = marks
            return enqueue(self, p)

        sessions.ModelBatcher.enqueue = traced_enqueue

        run = sessions.ModelBatcher._run

        async def traced_run(self, batch):
            now = clock()
            for p in batch:
                if getattr(p, "trace", None) is not None:
                    p.trace["batch"] = now
            await run(self, batch)

        sessions.ModelBatcher._run = traced_run

        forward = sessions.ModelBatcher._forward

        def traced_forward(self, batch):
            t0 = clock()
            out = forward(self, batch)
            t1 = clock()
            for p in batch:
                if getattr(p, "trace", None) is not None:
                    p.trace["forward_start"], p.trace["forward_end"] = t0, t1
            return out

        sessions.ModelBatcher._forward = traced_forward
        gc.callbacks.append(self._on_gc)

    def _on_gc(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._gc_start = time.perf_counter()
        else:
            self.gc_spans.append((self._gc_start, time.perf_counter(), int(info.get("generation", -1))))

    def save_at_shutdown(self, app) -> None:
        """Write the trace when the app's lifespan ends (uvicorn re-raises SIGTERM after its shutdown, so
        code after ``uvicorn.run`` never runs)."""
        import contextlib

        inner = app.router.lifespan_context

        @contextlib.asynccontextmanager
        async def lifespan(a):
            async with inner(a) as state:
                yield state
            self.save()

        app.router.lifespan_context = lifespan

    def save(self) -> Path:
        marks = np.array([[a[m] for m in MARKS] for a in self.acts], dtype=np.float64).reshape(-1, len(MARKS))
        gcs = np.array(self.gc_spans, dtype=np.float64).reshape(-1, 3)
        np.savez(self.path, marks=marks, gc=gcs)
        return self.path


def install_from_env() -> Tracer | None:
    """A :class:`Tracer` installed on the act path where ``CW_MARL_SERVE_TRACE`` names a file, else None."""
    path = os.environ.get(ENV)
    if not path:
        return None
    tracer = Tracer(path)
    tracer.install()
    return tracer


def tail_shares(path: str | Path, since: float | None = None, until: float | None = None,
                tail: float = 0.01) -> dict:
    """Each span's mean milliseconds and share of the server time of the slowest ``tail`` of the acts
    (by arrival-to-sent), beside the same for all acts; and how many of the slowest overlapped a garbage
    collection (and of which generations). ``since``/``until``: only acts that arrived in that window."""
    data = np.load(path)
    marks, gcs = data["marks"], data["gc"]
    if since is not None:
        marks = marks[marks[:, 0] >= since]
    if until is not None:
        marks = marks[marks[:, 0] < until]
    if len(marks) == 0:
        return {"acts": 0}
    spans = np.diff(marks, axis=1) * 1e3  # [acts, 6] ms
    total = (marks[:, -1] - marks[:, 0]) * 1e3
    cut = np.quantile(total, 1 - tail)
    slow = total >= cut

    def summary(rows: np.ndarray) -> dict:
        mean = spans[rows].mean(axis=0)
        return {"acts": int(rows.sum()), "total_ms": round(float(total[rows].mean()), 3),
                "spans_ms": {s: round(float(v), 3) for s, v in zip(SPANS, mean, strict=True)},
                "shares": {s: round(float(v / mean.sum()), 3) for s, v in zip(SPANS, mean, strict=True)}}

    overlap = np.zeros(len(marks), dtype=bool)
    gens = []
    for start, end, gen in gcs:
        hit = (marks[:, 0] < end) & (marks[:, -1] > start)
        overlap |= hit
        if (hit & slow).any():
            gens.append(int(gen))
    return {"tail": tail, "tail_cut_ms": round(float(cut), 3), "slowest": summary(slow),
            "all": summary(np.ones(len(marks), dtype=bool)),
            "slowest_overlapping_gc": round(float(overlap[slow].mean()), 3),
            "all_overlapping_gc": round(float(overlap.mean()), 3),
            "gc_generations_in_slowest": sorted(set(gens)), "collections": int(len(gcs)),
            "gc_ms_total": round(float((gcs[:, 1] - gcs[:, 0]).sum() * 1e3), 3) if len(gcs) else 0.0}


def gil_contention(model: str = "ring4_hetero", batch: int = 8, seconds: float = 1.0) -> dict:
    """Milliseconds per greedy step of ``batch`` rows of a shipped model, eager and traced, alone and beside
    a Python thread that never blocks (what a busy event loop is to the forward-pass thread)."""
    import threading

    import torch

    import cw_marl
    from cw_marl.learners.dqn_policy import RecurrentMemory, compiled_step

    torch.set_num_threads(1)
    pol = cw_marl.load_policy(model).batched
    N = pol.net.n_users
    from cw_marl.core import ObservationLayout

    D = ObservationLayout.of(pol.world, pol.obs_mode).size
    obs = torch.zeros(batch, D)
    obs[:, 0] = 1.0
    args = (obs, torch.ones(batch, pol.net.n_actions, dtype=torch.bool), torch.zeros(batch, dtype=torch.int64),
            torch.ones(batch, dtype=torch.bool))
    memory = RecurrentMemory.fresh(batch, pol.hidden_size, N, pol.state_shape)
    args += (memory.state, memory.elapsed, memory.previous, memory.first)

    def per_call(step) -> float:
        with torch.no_grad():
            step(*args)
            t0, n = time.perf_counter(), 0
            while time.perf_counter() - t0 < seconds:
                step(*args)
                n += 1
        return (time.perf_counter() - t0) / n * 1e3

    def spin(stop: list) -> None:
        n = 0
        while not stop:
            n += 1

    def beside_spinner(step) -> float:
        stop: list = []
        spinner = threading.Thread(target=spin, args=(stop,), daemon=True)
        spinner.start()
        try:
            return per_call(step)
        finally:
            stop.append(1)
            spinner.join()

    out = {"model": model, "batch": batch}
    for name, step in (("eager", pol.step), ("traced", compiled_step(pol))):
        out[name] = {"alone_ms": round(per_call(step), 3), "beside_busy_thread_ms": round(beside_spinner(step), 3)}
    return out
