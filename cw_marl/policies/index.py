"""Index baselines from the Markov-channel literature, made travel-aware: myopic and Whittle index.

Both score every legal action by the index of its target user at the first slot the UAV could collect
there, discounted by the slots until then, and take the best:

- staying over the covered user: it is collectable now if it is active (score = index at belief 1,
  undiscounted), else next slot (``gamma`` x index at ``T(0) = p``);
- flying to a neighbour ``j`` over ``n`` slots: ``gamma^n`` x index at ``T^n(b_j)``, ``b_j`` the UAV's
  belief from its memory (:func:`cw_marl.policies.base.belief`).

The *myopic* index is the belief itself (the expected reward of that slot: Zhao, Krishnamachari and Liu,
IEEE TWC 2008). The *Whittle* index ``W(omega)`` of a two-state channel (Liu and Zhao, IEEE T-IT 2010) is
the passive subsidy ``m`` at which sensing the channel at belief ``omega`` and leaving it are equally good
in the single-channel problem with discount ``gamma``; :func:`whittle_index_table` computes it by
bisection on ``m`` with value iteration on the channel's reachable beliefs ``T^k(x)``, so it holds for
both positively and negatively correlated users. With travel slots 1 on a complete graph and identical
users both policies reduce to the classical ones.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from cw_marl.core import BatchedCore
from cw_marl.model.activity import forward
from cw_marl.policies.base import arrival_slots, belief

#: beliefs T^k(x) closer than this to b_H are treated as b_H (the index table's last column)
INDEX_TAIL = 1e-9
MAX_INDEX_MEMORY = 400


def index_memory(p: float, q: float) -> int:
    """Number of steps ``K`` after which ``|T^K(x) - b_H| < INDEX_TAIL`` for both ``x`` (at most 400)."""
    lam = abs(q - p)
    if lam < 1e-12:
        return 1
    return int(min(MAX_INDEX_MEMORY, max(1, math.ceil(math.log(INDEX_TAIL) / math.log(lam)))))


@lru_cache(maxsize=256)
def _whittle_cached(p: float, q: float, gamma: float, K: int) -> np.ndarray:
    k = np.arange(K + 1)
    omega = np.stack([forward(0.0, p, q, k), forward(1.0, p, q, k)])  # [2, K+1]: belief T^k(x)
    S = 2 * (K + 1)
    w = omega.reshape(S)
    nxt = np.concatenate([np.minimum(k + 1, K), K + 1 + np.minimum(k + 1, K)])  # passive: (x, k) -> (x, k+1)
    seen_idle, seen_active = 1, K + 2  # after sensing: belief T(x') = state (x', 1)
    lo = np.full(S, -1.0)
    hi = np.full(S, 2.0)
    iters = int(math.ceil(math.log(1e-12) / math.log(gamma))) + 10

    def active_minus_passive(m: np.ndarray) -> np.ndarray:
        # one single-channel problem per target state, each with its own subsidy m[i]
        V = np.zeros((S, S))
        for _ in range(iters):
            active = w + gamma * (w * V[:, [seen_active]] + (1.0 - w) * V[:, [seen_idle]])
            passive = m[:, None] + gamma * V[:, nxt]
            V_new = np.maximum(active, passive)
            if np.max(np.abs(V_new - V)) < 1e-13:
                V = V_new
                break
            V = V_new
        i = np.arange(S)
        act = w + gamma * (w * V[i, seen_active] + (1.0 - w) * V[i, seen_idle])
        pas = m + gamma * V[i, nxt]
        return act - pas

    if np.any(active_minus_passive(lo) < 0) or np.any(active_minus_passive(hi) > 0):
        raise ValueError(f"Whittle index outside [-1, 2] for p={p}, q={q}: the channel is not indexable here")
    for _ in range(44):  # 3 / 2^44 < 1e-12
        mid = 0.5 * (lo + hi)
        d = active_minus_passive(mid)
        lo = np.where(d > 0, mid, lo)
        hi = np.where(d > 0, hi, mid)
    return (0.5 * (lo + hi)).reshape(2, K + 1)


def whittle_index_table(p: float, q: float, gamma: float, memory: int | None = None) -> np.ndarray:
    """``W[x, k]``: Whittle index at belief ``T^k(x)`` (``k = 0..K``; the last column stands for ``b_H``).

    ``W[0, 0] = 0`` and ``W[1, 0] = 1`` exactly (a known state gives no information to gain).
    """
    K = index_memory(p, q) if memory is None else int(memory)
    return _whittle_cached(float(p), float(q), float(gamma), K).copy()


class _IndexPolicy:
    """Shared scoring: ``index(core, d)`` gives ``[B, M, N]`` index values ``d`` slots ahead."""

    name = "index"

    def __init__(self, gamma: float):
        self.gamma = float(gamma)

    def reset(self, core: BatchedCore) -> None:
        pass

    def index_ahead(self, core: BatchedCore, d: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def scores(self, core: BatchedCore) -> np.ndarray:
        """``[B, M, N]`` score of flying to (or staying at) each user; ``-inf`` where illegal."""
        d = arrival_slots(core)
        b, m = np.indices(core.position.shape)
        x = np.maximum(core.covered, 0).astype(np.int64)
        # the covered user: collectable now if active (d = 0), else next slot
        d[b, m, core.position] = 1 - x
        score = self.gamma ** d * self.index_ahead(core, d)
        mask = core.action_mask().astype(bool)
        return np.where(mask, score, -np.inf)

    def act(self, core: BatchedCore) -> np.ndarray:
        # ties go to staying, then to the lowest user index
        s = self.scores(core)
        b, m = np.indices(core.position.shape)
        best = s.max(axis=-1, keepdims=True)
        target = np.argmax(s >= best - 1e-12, axis=-1)
        stay_ties = s[b, m, core.position] >= best[..., 0] - 1e-12
        target = np.where(stay_ties, core.position, target)
        return np.where(core.remaining > 0, core.position, target)


class Myopic(_IndexPolicy):
    """Greedy belief: the action whose first collectable slot has the highest discounted expected reward."""

    name = "myopic"

    def index_ahead(self, core: BatchedCore, d: np.ndarray) -> np.ndarray:
        act = core.world.activity
        return forward(belief(core), act.p, act.q, d)


class Whittle(_IndexPolicy):
    """Travel-discounted Whittle index policy (index of each user's own two-state channel)."""

    name = "whittle"

    def __init__(self, gamma: float):
        super().__init__(gamma)
        self._tables: dict = {}

    def reset(self, core: BatchedCore) -> None:
        act = core.world.activity
        self.K = np.array([index_memory(p, q) for p, q in zip(act.p, act.q, strict=True)])
        Kmax = int(self.K.max())
        # [N, 2, Kmax+1]: each user's table padded with its b_H value
        self.table = np.empty((act.n_users, 2, Kmax + 1))
        for j, (p, q) in enumerate(zip(act.p, act.q, strict=True)):
            W = whittle_index_table(p, q, self.gamma, int(self.K[j]))
            self.table[j, :, : W.shape[1]] = W
            self.table[j, :, W.shape[1]:] = W[:, -1:]

    def index_ahead(self, core: BatchedCore, d: np.ndarray) -> np.ndarray:
        if not hasattr(self, "table") or self.table.shape[0] != core.world.n_users:
            self.reset(core)
        N = core.world.n_users
        Kmax = self.table.shape[2] - 1
        k = core.k_since_seen.astype(np.int64)
        seen = k >= 0
        u = np.where(seen, core.last_seen, 0).astype(np.int64)
        ahead = np.where(seen, np.minimum(k + d, Kmax), Kmax)  # never seen: b_H, the last column
        j = np.broadcast_to(np.arange(N), ahead.shape)
        return self.table[j, u, ahead]
