"""The paper's refined tabular Q-learning (Algorithm 1), generalised to any graph, on many parallel streams.

State (Section 5.1): ``nu = [z, x, (u_i, k_i) for every other user i]`` with ``k_i = min(k_i, K)``; a user
never observed counts as ``(u = 0, k = K)`` ("idle, long ago"). Actions: stay, or fly to a neighbour.
For two users the table has ``2 actions x 8K`` entries, as in the paper.

Algorithm 1, faithfully:

- epsilon-greedy: the greedy action with probability ``1 - eps`` and a uniformly random legal action with
  probability ``eps`` (the printed algorithm swaps the two words; the text around it has them this way);
- learning rate ``eta = 1 / sqrt(1 + N(nu, a))``, ``N`` counting this visit (``--lr-schedule paper``);
- a stay is discounted by ``gamma`` (reward ``R x``), a move over ``n`` slots by ``gamma^n`` (reward 0).

``--lr-schedule robust`` uses ``eta = 1 / (1 + N)^w`` (``w = 0.75`` by default; ``1/2 < w < 1``) and keeps a
Polyak-Ruppert average of each entry over its own updates; the greedy policy is read from the average. The
reason: at the threshold the exact ``Q_M - Q_S`` is a few thousandths, and with the paper's rate the noise
in ``Q`` falls only like ``N^-1/4`` (docs/RESULTS.md measures both on the same seeds).

Streams: ``B`` copies of the world from the batched core, stepped by the core's own transition function
(``advance_copy`` of :func:`cw_marl.core.transition_kernels`) inside one numba kernel. A decision is
updated when its stream reaches its next decision state (one slot after a stay, ``n`` after a move: a
stream flies the rest of a move in the same pass). **Streams updating the same ``(nu, a)``:** updates
are applied one at a time in stream order, each with the count and value left by the previous one:
exactly the sequential algorithm run on the interleaved streams (no averaging or summing of simultaneous
TD errors). The kernel is single-threaded, so a seed gives the same table bit for bit.
"""

from __future__ import annotations

import functools
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numba
import numpy as np

from cw_marl.core import BatchedCore, _splitmix64, stable_id, transition_kernels
from cw_marl.model.config import WorldConfig, make_world
from cw_marl.model.validation import ConfigError, check_choice, check_int, check_real
from cw_marl.solvers.memory import memory_count, memory_strides, others, table_digits_per_user

FORMAT_VERSION = 1
LR_SCHEDULES = ("paper", "robust")
#: Tables above this many bytes are refused (pointing to the recurrent DQN).
DEFAULT_TABLE_LIMIT_BYTES = 2 * 2**30


@dataclass(frozen=True)
class TabularConfig:
    gamma: float = 0.9
    memory_cap: int = 12
    epsilon: float = 0.5
    lr_schedule: str = "paper"
    lr_exponent: float = 0.75
    streams: int = 4096
    seed: int = 0

    def validated(self, world: WorldConfig) -> TabularConfig:
        check_real("gamma", self.gamma, 0.0, 1.0, low_open=True, high_open=True)
        check_int("memory_cap", self.memory_cap, int(world.topology.travel.max()))
        check_real("epsilon", self.epsilon, 0.0, 1.0)
        check_choice("lr_schedule", self.lr_schedule, LR_SCHEDULES)
        check_real("lr_exponent", self.lr_exponent, 0.5, 1.0, low_open=True)
        check_int("streams", self.streams, 1)
        check_int("seed", self.seed, 0)
        if world.n_uavs != 1:
            raise ConfigError(f"n_uavs must be 1 for tabular Q-learning (got {world.n_uavs})")
        if world.horizon is not None or world.has_battery:
            raise ConfigError("horizon and battery_slots are not supported by tabular Q-learning: its table has "
                              "no clock and no battery level (use the recurrent DQN, `cw-marl train`)")
        return self


def table_shape(world: WorldConfig, memory_cap: int) -> tuple[int, int, int, int]:
    """``(N, (2K)^(N-1), 2, 1 + max_degree)``: position, memory index, covered state, action."""
    N = world.n_users
    return (N, memory_count(N, table_digits_per_user(memory_cap)), 2, 1 + world.topology.max_degree)


def table_entries(world: WorldConfig, memory_cap: int) -> int:
    """Reachable state-action pairs: ``sum_z 2 (2K)^(N-1) (1 + degree(z))`` (``16K`` for two users)."""
    N = world.n_users
    deg = (world.topology.travel > 0).sum(axis=1)
    return 2 * memory_count(N, table_digits_per_user(memory_cap)) * int((1 + deg).sum())  # Python ints: no overflow


def check_table_fits(world: WorldConfig, memory_cap: int, limit_bytes: float = DEFAULT_TABLE_LIMIT_BYTES) -> None:
    shape = table_shape(world, memory_cap)
    need = math.prod(shape) * (8 + 8 + 4)  # Q, its average, visit counts
    if need > limit_bytes:
        raise ConfigError(
            f"the Q-table for {world.n_users} users with memory_cap K={memory_cap} has "
            f"{math.prod(shape):,} entries (~{need / 2**30:.1f} GiB), over the limit of {limit_bytes / 2**30:.1f} GiB: "
            "it grows as (2K)^(N-1); lower --memory-cap or use the recurrent DQN (`cw-marl train`)")


# ----------------------------------------------------------------------------- the fused kernel
@functools.cache
def learning_kernel(n_users: int, n_actions: int, robust: bool, lr_exponent: float):
    """The fused stream kernel for ``n_users`` users (one UAV), built on the core's ``advance_copy``.

    ``n_users``, the action count ``1 + max_degree`` and the schedule are compile-time constants (numba
    unrolls the small loops); illegal actions hold ``-inf`` in ``Q`` so the greedy max runs over all."""
    advance = transition_kernels(n_users, 1).advance_copy
    n_axes = n_users - 1
    A = n_actions
    w = float(lr_exponent)
    three_quarters = w == 0.75  # (1 + c)^0.75 = s sqrt(s) with s = sqrt(1 + c): two square roots, no pow

    @numba.njit(inline="always")
    def _state_index(b, z, last_seen, k_since_seen, others, axis_stride, K):  # pragma: no cover - compiled
        flat = 0
        for a in range(n_axes):
            i = others[z, a]
            k = k_since_seen[b, 0, i]
            u = last_seen[b, 0, i]
            never = k < 0  # never observed: "idle, long ago"
            k = K if (never or k > K) else k
            u = 0 if never else u
            flat += (2 * (k - 1) + u) * axis_stride[a]
        return flat

    stable_id(_state_index, f"cw_marl.learners.tabular._state_index[{n_users},{A},{robust},{w}]")

    @numba.njit(cache=True, nogil=True)
    def _learn(n_updates, Q, Qbar, counts, rng, pending_z, pending_s, pending_x, pending_a, pending_r, pending_n,
               actions, user_state, position, origin, remaining, edge_slots, last_seen, k_since_seen, covered, slot,
               p, q, travel, reward, uav_reward, user_service, others, axis_stride, action_target, action_slots,
               degree, K, gamma_pow, epsilon, charging, battery_left):  # pragma: no cover - compiled
        """Run the streams until ``n_updates`` Q-updates are done; return (updates done, slots simulated)."""
        B = user_state.shape[0]
        done = 0
        slots = 0
        while done < n_updates:
            for b in range(B):
                z = position[b, 0]
                x = covered[b, 0]
                s = _state_index(b, z, last_seen, k_since_seen, others, axis_stride, K)
                best = Q[z, s, x, 0]
                arg = 0
                for a in range(1, A):
                    v = Q[z, s, x, a]
                    better = v > best
                    best = v if better else best
                    arg = a if better else arg
                if pending_s[b] >= 0:  # complete the previous decision of this stream
                    pz = pending_z[b]
                    ps = pending_s[b]
                    px = pending_x[b]
                    pa = pending_a[b]
                    c = counts[pz, ps, px, pa] + 1
                    counts[pz, ps, px, pa] = c
                    if robust:
                        if three_quarters:
                            r = math.sqrt(1.0 + c)
                            eta = 1.0 / (r * math.sqrt(r))
                        else:
                            eta = 1.0 / (1.0 + c) ** w
                    else:
                        eta = 1.0 / math.sqrt(1.0 + c)
                    target = pending_r[b] + gamma_pow[pending_n[b]] * best
                    new_q = Q[pz, ps, px, pa] + eta * (target - Q[pz, ps, px, pa])
                    Q[pz, ps, px, pa] = new_q
                    if robust:
                        Qbar[pz, ps, px, pa] += (new_q - Qbar[pz, ps, px, pa]) / c
                    done += 1
                # epsilon-greedy over the legal actions (both draws always made: no branch on chance)
                state, u = _splitmix64(rng[b])
                state, u2 = _splitmix64(state)
                n_act = degree[z] + 1
                explore = u < epsilon
                a_rand = min(int(u2 * n_act), n_act - 1)
                a = a_rand if explore else arg
                actions[b, 0] = action_target[z, a]
                pending_z[b] = z
                pending_s[b] = s
                pending_x[b] = x
                pending_a[b] = a
                pending_n[b] = action_slots[z, a]
                state = advance(b, actions, state, user_state, position, origin, remaining, edge_slots,
                                last_seen, k_since_seen, covered, slot, p, q, travel, reward, uav_reward,
                                user_service, charging, battery_left, 0, 0)
                pending_r[b] = uav_reward[b, 0]
                slots += 1
                while remaining[b, 0] > 0:  # fly the rest of a move now: no decision until arrival
                    actions[b, 0] = position[b, 0]  # in flight: "continue" is the only legal action
                    state = advance(b, actions, state, user_state, position, origin, remaining, edge_slots,
                                    last_seen, k_since_seen, covered, slot, p, q, travel, reward, uav_reward,
                                    user_service, charging, battery_left, 0, 0)
                    slots += 1
                rng[b] = state
        return done, slots

    return _learn


# ----------------------------------------------------------------------------- the learner
class TabularQLearner:
    """Refined Q-learning on ``streams`` parallel copies of ``world`` (one table)."""

    def __init__(self, world: WorldConfig, config: TabularConfig = TabularConfig(),
                 table_limit_bytes: float = DEFAULT_TABLE_LIMIT_BYTES):
        self.world = world
        self.config = config.validated(world)
        K = config.memory_cap
        check_table_fits(world, K, table_limit_bytes)
        N = world.n_users
        shape = table_shape(world, K)
        self.Q = np.zeros(shape)
        self.Qbar = np.zeros(shape) if config.lr_schedule == "robust" else np.zeros((1, 1, 1, 1))
        self.counts = np.zeros(shape, dtype=np.int64)
        self.others = others(N).reshape(N, N - 1)
        self.axis_stride = memory_strides(N, table_digits_per_user(K))
        topo = world.topology
        self.degree = (topo.travel > 0).sum(axis=1).astype(np.int64)
        # action index -> target user and slots (0 = stay); illegal entries stay -inf in Q
        self.action_target = np.ascontiguousarray(topo.action_targets, dtype=np.int64)
        self.action_slots = np.maximum(topo.travel[np.arange(N)[:, None], self.action_target], 1).astype(np.int64)
        for z in range(N):
            self.Q[z, :, :, 1 + self.degree[z]:] = -np.inf
            if config.lr_schedule == "robust":
                self.Qbar[z, :, :, 1 + self.degree[z]:] = -np.inf
        B = config.streams
        # each stream draws its users' transitions and its exploration from its own core stream
        self.core = BatchedCore(world, B, np.random.default_rng(np.random.SeedSequence(config.seed)))
        self.pending_z = np.zeros(B, dtype=np.int64)
        self.pending_s = np.full(B, -1, dtype=np.int64)  # -1: no decision pending yet
        self.pending_x = np.zeros(B, dtype=np.int64)
        self.pending_a = np.zeros(B, dtype=np.int64)
        self.pending_r = np.zeros(B)
        self.pending_n = np.zeros(B, dtype=np.int64)
        self.actions = np.zeros((B, 1), dtype=np.int64)
        self.updates = 0
        self.slots = 0
        self.train_seconds = 0.0

    @property
    def table_size(self) -> int:
        return table_entries(self.world, self.config.memory_cap)

    def train(self, updates: int, progress: bool = False, chunk: int | None = None) -> TabularQLearner:
        """Run until ``updates`` more Q-updates are done (a progress bar with ``progress``)."""
        updates = check_int("iterations", updates, 1)
        chunk = chunk or max(1, min(updates, 50_000_000))
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=updates, unit="upd", unit_scale=True, desc="tabular Q", disable=None)
        c = self.core
        cfg = self.config
        gamma_pow = cfg.gamma ** np.arange(int(self.world.topology.travel.max()) + 1)
        left = updates
        while left > 0:
            n = min(chunk, left)
            t0 = time.perf_counter()
            kernel = learning_kernel(self.world.n_users, self.Q.shape[-1], cfg.lr_schedule == "robust",
                                     cfg.lr_exponent)
            done, slots = kernel(n, self.Q, self.Qbar, self.counts, c.stream, self.pending_z, self.pending_s,
                                 self.pending_x, self.pending_a,
                                 self.pending_r, self.pending_n, self.actions, c.user_state, c.position, c.origin,
                                 c.remaining, c.edge_slots, c.last_seen, c.k_since_seen, c.covered, c.slot,
                                 c._p, c._q, c._travel, c._reward32, c._uav_reward, c._user_service, self.others,
                            self.axis_stride, self.action_target, self.action_slots, self.degree, cfg.memory_cap,
                            gamma_pow, cfg.epsilon, c.charging, c.battery)
            self.train_seconds += time.perf_counter() - t0
            self.updates += done
            self.slots += slots
            left -= done
            if bar is not None:
                bar.update(done)
                bar.set_postfix(rate=f"{self.updates / max(self.train_seconds, 1e-9) / 1e6:.1f}M/s")
        if bar is not None:
            bar.close()
        return self

    @property
    def updates_per_s(self) -> float:
        return self.updates / self.train_seconds if self.train_seconds else 0.0

    def q_table(self) -> np.ndarray:
        """The table the greedy policy reads: ``Q`` (paper) or its running average (robust)."""
        return self.Qbar if self.config.lr_schedule == "robust" else self.Q

    def greedy(self) -> np.ndarray:
        """``[N, S, 2]`` greedy action index (0 = stay, ``1 + a`` = neighbour ``a``; ties -> lowest index)."""
        return self.q_table().argmax(axis=-1).astype(np.int8)

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"format": "cw-marl-tabular", "format_version": FORMAT_VERSION, "world": self.world.env_kwargs(),
                "config": asdict(self.config), "updates": self.updates}
        np.savez_compressed(path, meta=np.array(json.dumps(meta)), Q=self.Q, Qbar=self.Qbar, counts=self.counts)
        return path


@dataclass
class LoadedTable:
    world: WorldConfig
    config: TabularConfig
    Q: np.ndarray
    updates: int

    def greedy(self) -> np.ndarray:
        """Greedy action indices (illegal entries were saved as ``-inf``)."""
        return self.Q.argmax(axis=-1).astype(np.int8)


def train_independent(learners: list[TabularQLearner], updates: int, workers: int = 2,
                      progress: bool = False) -> list[TabularQLearner]:
    """Train independent learners (e.g. one per seed) side by side: the kernel releases the GIL, so
    ``workers`` threads run tables on separate cores. Each result equals training that learner alone."""
    from concurrent.futures import ThreadPoolExecutor

    check_int("workers", workers, 1)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=updates * len(learners), unit="upd", unit_scale=True, desc="tabular Q (seeds)",
                   disable=None)
    chunk = max(1, min(updates, 20_000_000))

    def run(learner: TabularQLearner) -> TabularQLearner:
        left = updates
        while left > 0:
            n = min(chunk, left)
            learner.train(n, chunk=n)
            left -= n
            if bar is not None:
                bar.update(n)
        return learner

    with ThreadPoolExecutor(max_workers=workers) as pool:
        out = list(pool.map(run, learners))
    if bar is not None:
        bar.close()
    return out


def load_table(path: str | Path) -> LoadedTable:
    """Load a table saved by :meth:`TabularQLearner.save`; refuse other formats and versions."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            arrays = {k: data[k] for k in ("Q", "Qbar", "counts")}
    except (OSError, ValueError, KeyError) as exc:
        raise ConfigError(f"{path}: not a cw-marl tabular checkpoint ({exc.__class__.__name__}: {exc})") from None
    if meta.get("format") != "cw-marl-tabular" or meta.get("format_version") != FORMAT_VERSION:
        raise ConfigError(f"{path}: format {meta.get('format')!r} version {meta.get('format_version')!r} is not "
                         f"cw-marl-tabular version {FORMAT_VERSION}")
    world = make_world(**meta["world"])
    config = TabularConfig(**meta["config"])
    Q = arrays["Qbar"] if config.lr_schedule == "robust" else arrays["Q"]
    if Q.shape != table_shape(world, config.memory_cap):
        raise ConfigError(f"{path}: table shape {Q.shape} does not match its own config")
    return LoadedTable(world, config, Q, int(meta.get("updates", 0)))
