"""Served models, sessions (one per UAV, holding the recurrent memory) and the micro-batcher.

**An act is done once.** A request may carry the ``slot`` it acts for (the number of acts its session has
answered before it; the client always sends it). The session keeps its last answer: a repeat of the last
slot (a retry after a dropped connection) gets that answer again and the memory does not move; a repeat
while the act is still waiting for its forward pass joins it; any other slot is a 409 (stale: an older
slot; skipped: a later one; or the last slot with another observation). Without ``slot`` a request acts
unconditionally (no protection against a retry).

**Micro-batching.** Concurrent ``act`` requests for one model are answered by one batched forward pass: a
request joins the model's queue; the batch runs once its oldest request has waited ``max_wait_s`` (a loop
timer) or ``max_batch`` have joined (an event), and one ``policy.forward_rows`` call serves them all. The forward
pass runs in one worker thread (with the creating thread's ``torch.get_num_threads()``), so the event loop
keeps reading requests meanwhile; sessions are read by that thread and written only on the event loop,
one batch of a model at a time, so they need no locks.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
import operator
import re
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cw_marl.core import ObservationLayout
from cw_marl.learners.dqn_policy import ObservationChecker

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


class Served:
    """A loaded checkpoint (:class:`~cw_marl.learners.loaded.LoadedPolicy`, one UAV or a fleet) as the
    service runs it: what the store, the batcher and ``/v1/models`` read. A session is one UAV's episode
    with its own memory (``policy.new_memory()``); a fleet has one session per UAV (``uav`` = its index),
    each acting on that UAV's own observation (decentralised execution). A one-UAV DQN's memory moves at
    decisions only; a fleet's every slot, as in training (a controller acts for every UAV every slot)."""

    def __init__(self, policy):
        self.policy = policy
        self.kind = policy.kind
        self.n_uavs = policy.n_uavs
        self.format_version = policy.format_version
        self.reads_others = policy.reads_others  # a fleet network with see_others: acts also give the others
        self.world = policy.uav_world  # what one UAV's observation is checked against
        self.env_config = policy.env_config
        self.gamma = policy.gamma
        self.observation_size = ObservationLayout.of(self.world).size
        self._check = ObservationChecker(self.world)  # one per model: its layout and legal targets once
        # a DQN's greedy step traced with TorchScript: one GIL release per forward pass, not one per torch call
        self.compiled = bool(getattr(policy, "compile_for_serving", lambda: False)())
        self.universal = bool(getattr(policy, "universal", False))  # sessions name their world (for_world)
        self.warnings: list[str] = []  # a universal model's per-world variant: where it lies outside the range

    def check(self, observation, action_mask) -> tuple[np.ndarray, np.ndarray, int, bool]:
        return self._check(observation, action_mask)

    def check_others(self, others) -> np.ndarray | None:
        """``others`` of an act: required (``M - 1`` users in ``[0, N - 1]``) where the network reads them,
        refused where it does not (never silently ignored)."""
        if not self.reads_others:
            if others is not None:
                raise ValueError("others: this model does not read the other UAVs' positions (a single-UAV model "
                                 "or a fleet without see_others); omit others")
            return None
        N, want = self.world.n_users, self.n_uavs - 1
        if others is None:
            raise ValueError(f"others: this fleet network (see_others) reads the users the other {want} UAVs "
                             f"hover over or fly to this slot; give others, {want} users in [0, {N - 1}]")
        try:
            users = np.array([operator.index(u) for u in others if not isinstance(u, bool)], dtype=np.int64)
        except TypeError:  # not a sequence of integers
            users = None
        if users is None or len(users) != len(others) or users.shape != (want,) or ((users < 0) | (users >= N)).any():
            raise ValueError(f"others: {want} users in [0, {N - 1}] (the user each other UAV of the fleet hovers "
                             f"over or flies to), got {others!r}")
        return users

    def new_memory(self):
        return self.policy.new_memory()

    def forward(self, batch: list[_Pending]) -> tuple[list, list[dict]]:
        action, q, memories = self.policy.forward_rows(
            np.array([p.session.uav for p in batch]), np.stack([p.obs for p in batch]),
            np.stack([p.mask for p in batch]), np.array([p.position for p in batch]),
            np.array([p.deciding for p in batch]), [p.session.memory for p in batch],
            [p.others for p in batch] if self.reads_others else None)
        return memories, _answers(batch, action, q)


def _answers(batch: list[_Pending], action: np.ndarray, q: np.ndarray) -> list[dict]:
    """The JSON answers of a batch: the target and the Q-values, ``None`` where masked (Python floats from one
    ``tolist`` per batch, not a NumPy scalar per entry)."""
    return [{"action": a, "q_values": [v if legal else None for v, legal in zip(row, p.mask.tolist(), strict=True)]}
            for p, a, row in zip(batch, action.tolist(), q.tolist(), strict=True)]


def load_served(path: Path) -> Served:
    """A checkpoint as a served model (:func:`cw_marl.checkpoints.load`)."""
    from cw_marl.checkpoints import load

    return Served(load(path))


def discover_models(models_dir: Path) -> dict[str, Served]:
    """Every loadable ``*.pt`` directly in ``models_dir`` (``weights_only=True``). A file that fails to load
    for any reason (unreadable, foreign, a ``world`` that is not a keyword dict, weights of another shape)
    is skipped with its name and the reason on stderr, so one bad file does not take the service down."""
    import sys

    models: dict[str, Served] = {}
    root = Path(models_dir).resolve()
    if not root.is_dir():
        raise ValueError(f"--models {models_dir}: not a directory")
    for path in sorted(root.glob("*.pt")):
        if not MODEL_NAME.match(path.stem) or path.resolve().parent != root:
            continue
        try:
            models[path.stem] = load_served(path)
        except ValueError as exc:  # our own one-line refusal already names the file
            print(f"cw-marl serve: skipping {path.name}: {exc}", file=sys.stderr)
        except Exception as exc:  # noqa: BLE001 - any failure of one file skips that file, never the service
            print(f"cw-marl serve: skipping {path.name}: {type(exc).__name__}: {exc}", file=sys.stderr)
    return models


@dataclass
class _Answer:
    """A session's last act: its slot, the observation it answered (bytes) and the answer."""

    slot: int
    key: bytes
    result: dict


@dataclass
class Session:
    id: str
    model: str
    memory: object  # RecurrentMemory (a DQN) or LoadedFleetPolicy.uav_memory() (a fleet's UAV)
    uav: int = 0  # the UAV's index in its fleet (0 for a single-UAV model)
    slot: int = 0  # acts answered: the memory moved (or, in flight, stood) this many times
    last_used: float = field(default_factory=time.monotonic)
    last: _Answer | None = None  # the latest answer, for a repeated request of its slot
    queued: int = 0  # acts of this session waiting for or in a forward pass
    latest: _Pending | None = None  # the newest of those


@dataclass
class _Pending:
    session: Session
    obs: np.ndarray
    mask: np.ndarray
    position: int
    deciding: bool
    slot: int | None = None  # the slot the client said it acts for (None: unchecked)
    key: bytes = b""
    index: int = 0  # the slot this act will answer if every act queued before it succeeds
    others: np.ndarray | None = None  # see_others fleets: the users the other UAVs hover over or fly to
    arrived: float = 0.0
    future: asyncio.Future | None = None
    answer: dict | None = None  # set when a repeat is answered from the session's last answer
    join: _Pending | None = None  # set when a repeat joins the same slot's act still in the queue


def _slot_conflict(s: Session, slot: int, detail: str) -> ServiceError:
    return ServiceError(409, f"slot: {slot} {detail}; this session has answered {s.slot + s.queued} acts, so its "
                             f"next slot is {s.slot + s.queued}")


def admit(p: _Pending) -> _Pending:
    """Decide, without changing anything, what a request for ``p.slot`` gets: a new act, the last answer
    again, or the same slot's act still in the queue; ``ServiceError`` 409 for any other slot."""
    s = p.session
    if p.slot is None:
        return p
    nxt = s.slot + s.queued
    if p.slot == nxt:
        return p
    if s.queued and s.latest is not None and p.slot == s.latest.index:
        if s.latest.key != p.key:
            raise _slot_conflict(s, p.slot, "is being acted on with another observation (a retry must resend "
                                            "the same body)")
        p.join = s.latest
        return p
    if not s.queued and s.last is not None and p.slot == s.last.slot:
        if s.last.key != p.key:
            raise _slot_conflict(s, p.slot, "was already answered for another observation (a retry must resend "
                                            "the same body)")
        p.answer = s.last.result
        return p
    if p.slot < nxt:
        raise _slot_conflict(s, p.slot, "is stale: it was answered before the last act, whose answer is the "
                                        "only one kept")
    raise _slot_conflict(s, p.slot, "skips ahead")


class ModelBatcher:
    """Micro-batches the act requests of one model; the forward pass runs on the executor that ``executor()``
    returns (a worker thread) or, with ``executor=None``, on the event loop."""

    def __init__(self, policy: Served, max_batch: int, max_wait_s: float,
                 executor: Callable[[], concurrent.futures.Executor] | None = None):
        self.policy = policy
        self.max_batch = max_batch
        self.max_wait_s = max_wait_s
        self.executor = executor
        self.queue: list[_Pending] = []
        self._flusher: asyncio.Task | None = None
        self._full: asyncio.Event | None = None
        self.batches = 0
        self.requests = 0

    def enqueue(self, p: _Pending) -> asyncio.Future:
        """Queue a new act (synchronously: the session counts it at once) and return its future."""
        s = p.session
        p.future = asyncio.get_running_loop().create_future()
        p.index = s.slot + s.queued
        p.arrived = time.perf_counter()
        s.queued += 1
        s.latest = p
        self.queue.append(p)
        if self._flusher is None or self._flusher.done():
            self._flusher = asyncio.create_task(self._collect_and_run())
        elif len(self.queue) >= self.max_batch and self._full is not None:
            self._full.set()
        return p.future

    async def _collect_and_run(self) -> None:
        loop = asyncio.get_running_loop()
        full = self._full = asyncio.Event()
        while self.queue:
            # the oldest request waits at most max_wait_s for others to join (a timer, or the event once
            # max_batch are queued); requests that came in during the previous pass may be due already
            delay = self.queue[0].arrived + self.max_wait_s - time.perf_counter()
            if delay > 0 and len(self.queue) < self.max_batch:
                full.clear()
                timer = loop.call_later(delay, full.set)
                try:
                    await full.wait()
                finally:
                    timer.cancel()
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
            await self._run(batch)

    def _forward(self, batch: list[_Pending]) -> tuple[list, list[dict]]:
        """The batched greedy step and the answers; reads the sessions, writes nothing (worker thread)."""
        return self.policy.forward(batch)

    async def _run(self, batch: list[_Pending]) -> None:
        try:
            if self.executor is None:
                memories, answers = self._forward(batch)
            else:
                memories, answers = await asyncio.get_running_loop().run_in_executor(self.executor(), self._forward,
                                                                                       batch)
        except Exception as exc:  # noqa: BLE001 - every waiting request must get an answer
            for p in batch:  # no memory moved: a retry of the same slot acts anew
                p.session.queued -= 1
                if p.session.latest is p:
                    p.session.latest = None
                if not p.future.done():
                    p.future.set_exception(exc)
            return
        self.batches += 1
        self.requests += len(batch)
        for p, mem, out in zip(batch, memories, answers, strict=True):
            s = p.session
            s.memory = mem
            out["slot"] = s.slot
            s.slot += 1
            s.queued -= 1
            if s.latest is p:
                s.latest = None
            s.last = _Answer(out["slot"], p.key, out)
            if not p.future.done():
                p.future.set_result(out)


#: separates a universal model's name from the world of its per-world variant in the store's model names
WORLD_SEP = "@"
#: the most distinct worlds the universal models of one service hold at once
MAX_WORLDS = 64
#: the largest N a universal model's session may name (its evaluation cost grows with N)
MAX_SERVED_USERS = 512
#: what a universal model's session may name: make_world's keywords of one UAV's world, and the discount
WORLD_KEYS = ("topology", "n_users", "travel_slots", "p", "q", "reward", "edges", "graph_seed", "grid", "gamma")


def world_of_request(world: dict):
    """The world and discount a universal model's session names, checked like the command line's
    (``make_world``: a 422 naming the field), with ``n_users <= MAX_SERVED_USERS`` and one UAV."""
    from cw_marl.model.config import make_world
    from cw_marl.model.validation import check_real

    unknown = sorted(set(world) - set(WORLD_KEYS))
    if unknown:
        raise ServiceError(422, f"world: unknown key(s) {unknown}; allowed: {list(WORLD_KEYS)}")
    kw = {k: v for k, v in world.items() if k != "gamma"}
    try:
        gamma = check_real("gamma", world.get("gamma", 0.9), 0.0, 1.0, low_open=True, high_open=True)
        if isinstance(kw.get("edges"), str):
            raise ValueError("edges: a list of [i, j, travel_slots] edges (no file names)")
        built = make_world(**kw)
    except (ValueError, TypeError) as exc:
        raise ServiceError(422, f"world: {exc}") from None
    if built.n_users > MAX_SERVED_USERS:
        raise ServiceError(422, f"world: n_users must be <= {MAX_SERVED_USERS} for a served universal model, "
                                f"got {built.n_users}")
    return built, gamma


class SessionStore:
    """Sessions with a maximum count and idle expiry."""

    def __init__(self, models: dict[str, Served], max_sessions: int, idle_seconds: float,
                 max_batch: int = 256, max_wait_s: float = 0.002, forward_thread: bool = True):
        self.models = models
        self.max_sessions = max_sessions
        self.idle_seconds = idle_seconds
        self.sessions: dict[str, Session] = {}
        self.last_warnings: list[str] = []  # of the latest create(): a universal model's world outside its range
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._threads = _torch_threads()  # what torch.set_num_threads asked for before the service was made
        run_on = self.executor if forward_thread else None
        self.batchers = {name: ModelBatcher(p, max_batch, max_wait_s, run_on) for name, p in models.items()}

    def describe_models(self) -> list[dict]:
        return [{"name": name, "kind": p.kind, "n_uavs": p.n_uavs, "env_config": p.env_config,
                 "format_version": p.format_version, "observation_size": p.observation_size,
                 "n_actions": p.world.n_users, "gamma": p.gamma, "reads_others": p.reads_others,
                 "universal": p.universal}
                for name, p in self.models.items() if WORLD_SEP not in name]

    def for_world(self, model: str, world: dict | None) -> tuple[str, list[str]]:
        """The served name a session of ``model`` runs on, and its warnings. A universal model's session
        names its world (:func:`world_of_request`): it runs on a model of its own for that world and
        discount, made once per distinct world (at most :data:`MAX_WORLDS` of them) and batched apart. Any
        other model flies its own world, and a ``world`` for it is refused (never ignored)."""
        served = self.models[model]
        if not served.universal:
            if world is not None:
                raise ServiceError(422, f"world: model {model!r} flies the world it was trained on; omit world "
                                        "(only a universal model's session names its world)")
            return model, []
        if world is None:
            raise ServiceError(422, f"world: model {model!r} is a universal network: name the world of the "
                                    "session (topology or edges, n_users, travel_slots, p, q, gamma)")
        world_cfg, gamma = world_of_request(world)
        name = f"{model}{WORLD_SEP}{json.dumps({**world_cfg.env_kwargs(), 'gamma': gamma}, sort_keys=True)}"
        if name in self.models:
            return name, self.models[name].warnings
        if sum(WORLD_SEP in n for n in self.models) >= MAX_WORLDS:
            raise ServiceError(429, f"world: this service holds {MAX_WORLDS} worlds of universal models already; "
                                    "restart it, or reuse a world")
        import warnings

        from cw_marl.checkpoints import load

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            variant = Served(load(served.policy.path, world_cfg, gamma))
        variant.warnings = [str(w.message).split(": ", 1)[-1] for w in caught if issubclass(w.category, UserWarning)]
        self.models[name] = variant
        self.batchers[name] = ModelBatcher(variant, self.batchers[model].max_batch, self.batchers[model].max_wait_s,
                                           self.batchers[model].executor)
        return name, variant.warnings

    def expire(self) -> int:
        now = time.monotonic()
        old = [sid for sid, s in self.sessions.items() if now - s.last_used > self.idle_seconds]
        for sid in old:
            del self.sessions[sid]
        return len(old)

    def create(self, model: str, uav: int | None = None, world: dict | None = None) -> Session:
        """A new session of ``model``; ``uav``: which UAV of a fleet model it flies (required there, one
        session per UAV; a single-UAV model takes none or 0); ``world``: the world of a universal model's
        session (:meth:`for_world`; refused for any other model)."""
        check_model_name(model)
        if model not in self.models or WORLD_SEP in model:
            raise ServiceError(404, f"model: unknown model {model!r}; GET /v1/models lists the served ones")
        model, self.last_warnings = self.for_world(model, world)
        served = self.models[model]
        if served.n_uavs > 1 and (uav is None or not 0 <= uav < served.n_uavs):
            raise ServiceError(422, f"uav: model {model!r} is a fleet of {served.n_uavs} UAVs, one session per UAV: "
                                    f"give uav in [0, {served.n_uavs - 1}], got {uav!r}")
        if served.n_uavs == 1 and uav not in (None, 0):
            raise ServiceError(422, f"uav: model {model!r} flies one UAV (n_uavs = 1): omit uav or give 0, got {uav!r}")
        self.expire()
        if len(self.sessions) >= self.max_sessions:
            raise ServiceError(429, f"session limit of {self.max_sessions} reached; DELETE finished sessions "
                                    f"(idle ones expire after {self.idle_seconds:g} s)")
        sid = secrets.token_urlsafe(16)
        s = Session(sid, model, served.new_memory(), uav=uav or 0)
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

    def prepare(self, sid: str, observation, action_mask, slot: int | None = None, where: str = "",
                others=None) -> _Pending:
        """Look up the session, validate its observation (and ``others``, :meth:`Served.check_others`) and
        decide what ``slot`` gets (``ServiceError`` naming the field: 422 bad input, 404 no session, 409 a
        slot out of turn). Changes nothing."""
        s = self.get(sid)
        served = self.models[s.model]
        try:
            obs, mask, position, deciding = served.check(observation, action_mask)
            users = served.check_others(others)
        except ValueError as exc:
            raise ServiceError(422, f"{where}{exc}") from None
        key = obs.tobytes() + mask.tobytes() + (b"" if users is None else users.tobytes())
        p = _Pending(s, obs, mask, position, deciding, slot, key, others=users)
        try:
            return admit(p)
        except ServiceError as exc:
            raise ServiceError(exc.status, f"{where}{exc.message}") from None

    def submit(self, p: _Pending) -> asyncio.Future:
        """Start what :meth:`prepare` decided, synchronously (call it in the same step as ``prepare``);
        await the result with :func:`asyncio.shield` semantics: a caller that goes away cancels nothing."""
        if p.answer is not None:
            done = asyncio.get_running_loop().create_future()
            done.set_result(p.answer)
            return done
        fut = p.join.future if p.join is not None else self.batchers[p.session.model].enqueue(p)
        return asyncio.shield(fut)

    async def act(self, sid: str, observation, action_mask, slot: int | None = None, where: str = "",
                  others=None) -> dict:
        return await self.submit(self.prepare(sid, observation, action_mask, slot, where, others))

    def executor(self) -> concurrent.futures.ThreadPoolExecutor:
        """The one worker thread for the forward passes of every model (started on first use), with the
        torch thread count of the thread that made the store (``torch.set_num_threads(1)`` under
        ``cw-marl serve``)."""
        if self._executor is None:
            import torch

            self._executor = concurrent.futures.ThreadPoolExecutor(
                1, thread_name_prefix="cw-marl-forward", initializer=torch.set_num_threads, initargs=(self._threads,))
        return self._executor

    def close(self) -> None:
        """Stop the worker thread (at the app's shutdown; a later act starts a new one)."""
        if self._executor is not None:
            self._executor.shutdown(wait=False)
            self._executor = None


def _torch_threads() -> int:
    import torch

    return torch.get_num_threads()
