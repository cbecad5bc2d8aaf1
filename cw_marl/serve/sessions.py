"""Served models, sessions (one per UAV, holding the recurrent memory) and the micro-batcher.

Concurrent ``act`` requests for one model are answered by one batched forward pass: a request joins the
model's queue; the first request of a batch waits at most ``max_wait_s`` (yielding to the event loop so
other requests can join) or until ``max_batch`` have joined, then one :func:`greedy_step` serves them all.
Everything runs on the server's event loop, so sessions need no locks.
"""

from __future__ import annotations

import asyncio
import re
import secrets
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cw_marl.learners.dqn_policy import (
    FORMAT_VERSION,
    LoadedPolicy,
    RecurrentMemory,
    check_uav_observation,
    greedy_step,
)

MODEL_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class ServiceError(Exception):
    """A client error: HTTP ``status`` and a message naming the field."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


def check_model_name(name: str) -> str:
    if not isinstance(name, str) or not MODEL_NAME.match(name) or ".." in name:
        raise ServiceError(422, "model: a plain name of letters, digits, '_', '-' or '.' (no paths), "
                                f"at most 64 characters; got {name!r}")
    return name


def discover_models(models_dir: Path) -> dict[str, LoadedPolicy]:
    """Every loadable ``*.pt`` directly in ``models_dir`` (``weights_only=True``); broken files are skipped
    with a warning on stderr, so one bad file does not take the service down."""
    import sys

    models: dict[str, LoadedPolicy] = {}
    root = Path(models_dir).resolve()
    if not root.is_dir():
        raise ValueError(f"--models {models_dir}: not a directory")
    for path in sorted(root.glob("*.pt")):
        if not MODEL_NAME.match(path.stem) or path.resolve().parent != root:
            continue
        try:
            models[path.stem] = LoadedPolicy(path)
        except ValueError as exc:
            print(f"cw-marl serve: skipping {path.name}: {exc}", file=sys.stderr)
    return models


@dataclass
class Session:
    id: str
    model: str
    memory: RecurrentMemory
    slot: int = 0
    last_used: float = field(default_factory=time.monotonic)


@dataclass
class _Pending:
    session: Session
    obs: np.ndarray
    mask: np.ndarray
    position: int
    deciding: bool
    future: asyncio.Future


class ModelBatcher:
    """Micro-batches the act requests of one model."""

    def __init__(self, policy: LoadedPolicy, max_batch: int, max_wait_s: float):
        self.policy = policy
        self.max_batch = max_batch
        self.max_wait_s = max_wait_s
        self.queue: list[_Pending] = []
        self._flusher: asyncio.Task | None = None
        self.batches = 0
        self.requests = 0

    async def act(self, session: Session, obs: np.ndarray, mask: np.ndarray, position: int, deciding: bool):
        fut = asyncio.get_running_loop().create_future()
        self.queue.append(_Pending(session, obs, mask, position, deciding, fut))
        if self._flusher is None or self._flusher.done():
            self._flusher = asyncio.create_task(self._collect_and_run())
        return await fut

    async def _collect_and_run(self) -> None:
        deadline = time.perf_counter() + self.max_wait_s
        while len(self.queue) < self.max_batch and time.perf_counter() < deadline:
            await asyncio.sleep(0)  # let other requests be parsed and join this batch
        while self.queue:
            # one forward pass holds each session at most once: a session's second request must see the
            # memory its first one left
            batch, rest, seen = [], [], set()
            for p in self.queue:
                if len(batch) < self.max_batch and p.session.id not in seen:
                    seen.add(p.session.id)
                    batch.append(p)
                else:
                    rest.append(p)
            self.queue = rest
            self._run(batch)

    def _run(self, batch: list[_Pending]) -> None:
        pol = self.policy.batched
        try:
            memory = RecurrentMemory.cat([p.session.memory for p in batch])
            action, q, memory = greedy_step(pol.net, pol.n_max, pol.obs_mode, pol.travel,
                                            np.stack([p.obs for p in batch]), np.stack([p.mask for p in batch]),
                                            np.array([p.position for p in batch]),
                                            np.array([p.deciding for p in batch]), memory)
        except Exception as exc:  # noqa: BLE001 - every waiting request must get an answer
            for p in batch:
                if not p.future.done():
                    p.future.set_exception(exc)
            return
        self.batches += 1
        self.requests += len(batch)
        for i, p in enumerate(batch):
            s = p.session
            s.memory = memory.row(i)
            slot = s.slot
            s.slot += 1
            qv = [float(v) if legal else None for v, legal in zip(q[i], p.mask, strict=True)]
            if not p.future.done():
                p.future.set_result({"action": int(action[i]), "q_values": qv, "slot": slot})


class SessionStore:
    """Sessions with a maximum count and idle expiry."""

    def __init__(self, models: dict[str, LoadedPolicy], max_sessions: int, idle_seconds: float,
                 max_batch: int = 256, max_wait_s: float = 0.002):
        self.models = models
        self.max_sessions = max_sessions
        self.idle_seconds = idle_seconds
        self.sessions: dict[str, Session] = {}
        self.batchers = {name: ModelBatcher(p, max_batch, max_wait_s) for name, p in models.items()}

    def describe_models(self) -> list[dict]:
        return [{"name": name, "env_config": p.env_config, "format_version": FORMAT_VERSION,
                 "observation_size": p.world.n_users + 3 if p.world.obs_mode == "local" else 4 * p.world.n_users + 3,
                 "n_actions": p.world.n_users, "gamma": p.config.gamma} for name, p in self.models.items()]

    def expire(self) -> int:
        now = time.monotonic()
        old = [sid for sid, s in self.sessions.items() if now - s.last_used > self.idle_seconds]
        for sid in old:
            del self.sessions[sid]
        return len(old)

    def create(self, model: str) -> Session:
        check_model_name(model)
        if model not in self.models:
            raise ServiceError(404, f"model: unknown model {model!r}; GET /v1/models lists the served ones")
        self.expire()
        if len(self.sessions) >= self.max_sessions:
            raise ServiceError(429, f"session limit of {self.max_sessions} reached; DELETE finished sessions "
                                    f"(idle ones expire after {self.idle_seconds:g} s)")
        sid = secrets.token_urlsafe(16)
        pol = self.models[model].batched
        s = Session(sid, model, RecurrentMemory.fresh(1, pol.hidden_size, pol.world.n_users))
        self.sessions[sid] = s
        return s

    def get(self, sid: str) -> Session:
        s = self.sessions.get(sid)
        if s is not None and time.monotonic() - s.last_used > self.idle_seconds:
            del self.sessions[sid]  # expired: gone now, not at the next sweep
            s = None
        if s is None:
            raise ServiceError(404, "session_id: session expired or unknown")
        s.last_used = time.monotonic()
        return s

    def delete(self, sid: str) -> None:
        self.get(sid)
        del self.sessions[sid]

    def prepare(self, sid: str, observation, action_mask, where: str = "") -> tuple:
        """Look up the session and validate its observation (``ServiceError`` naming the field)."""
        s = self.get(sid)
        policy = self.models[s.model]
        try:
            obs, mask, position, deciding = check_uav_observation(policy.world, observation, action_mask)
        except ValueError as exc:
            raise ServiceError(422, f"{where}{exc}") from None
        return s, obs, mask, position, deciding

    async def submit(self, prepared: tuple) -> dict:
        s = prepared[0]
        return await self.batchers[s.model].act(*prepared)

    async def act(self, sid: str, observation, action_mask, where: str = "") -> dict:
        return await self.submit(self.prepare(sid, observation, action_mask, where))
