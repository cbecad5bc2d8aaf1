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
in the single-channel problem with discount ``gamma``. :func:`whittle_index_table` gives it in closed form
on the channel's reachable beliefs ``T^k(x)`` (derivation: ``docs/baselines.md``);
:func:`whittle_index_numerical` is the definition computed directly (bisection on ``m`` with value
iteration), kept as the test oracle. With travel slots 1 on a complete graph and identical users both
policies reduce to the classical ones.

Acting is one compiled pass over the copies and UAVs that scores only the legal targets (the stay and the
neighbours), with the same floating-point operations, in the same order, as :meth:`_IndexPolicy.scores`
(the readable ``[B, M, N]`` form, kept for tests and inspection): the powers ``lambda^k`` and ``gamma^d``
come from numpy tables, so the two agree to the bit.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numba
import numpy as np

from cw_marl.core import BatchedCore
from cw_marl.model.activity import correlation, forward, stationary_belief
from cw_marl.policies.base import arrival_slots, belief, target_mask

#: beliefs T^k(x) closer than this to b_H are treated as b_H (the index table's last column)
INDEX_TAIL = 1e-9
MAX_INDEX_MEMORY = 400
#: two scores this close count as a tie (ties go to staying, then to the lowest user index)
TIE_TOLERANCE = 1e-12


def _check_channel(p: float, q: float, gamma: float) -> None:
    for name, v in (("p", p), ("q", q)):
        if not (0.0 <= v <= 1.0):
            raise ValueError(f"{name} must be a probability in [0, 1], got {v}")
    if not (0.0 < gamma < 1.0):
        raise ValueError(f"gamma must be in (0, 1) (the discounted index), got {gamma}")
    if abs(q - p) >= 1.0:
        raise ValueError(f"q - p must be in (-1, 1): p={p}, q={q} is a deterministic chain (frozen or "
                         "alternating) whose beliefs never reach b_H")


def index_memory(p: float, q: float) -> int:
    """Number of steps ``K`` after which ``|T^K(x) - b_H| < INDEX_TAIL`` for both ``x`` (at most 400)."""
    lam = abs(q - p)
    if lam < 1e-12:
        return 1
    if lam >= 1.0:
        raise ValueError(f"q - p must be in (-1, 1), got p={p}, q={q}")
    return int(min(MAX_INDEX_MEMORY, max(1, math.ceil(math.log(INDEX_TAIL) / math.log(lam)))))


def _table_beliefs(p: float, q: float, K: int) -> np.ndarray:
    """``[2, K+1]`` the table's beliefs ``T^k(x)``. The table's chain: sensing shows the state ``x'`` and
    leads to ``(x', 1)``; a passive slot leads from ``(x, k)`` to ``(x, min(k+1, K))``, so the last column
    is absorbing (it stands for ``b_H``)."""
    k = np.arange(K + 1)
    return np.stack([forward(0.0, p, q, k), forward(1.0, p, q, k)])


# ------------------------------------------------------------------------------------ the oracle
@lru_cache(maxsize=64)
def _whittle_numerical_cached(p: float, q: float, gamma: float, K: int) -> np.ndarray:
    omega = _table_beliefs(p, q, K)
    k = np.arange(K + 1)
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


def whittle_index_numerical(p: float, q: float, gamma: float, memory: int | None = None) -> np.ndarray:
    """The Whittle index table by its definition (the test oracle of :func:`whittle_index_table`).

    For every table state at once: bisection on the subsidy ``m`` in [-1, 2] (44 halvings), each step a
    value iteration of the single-channel problem ``V = max(omega + gamma (omega V(q) + (1 - omega) V(p)),
    m + gamma V(T omega))`` on the table's chain until it moves by < 1e-13. Slow: ``O(K^2)`` per sweep and
    ``~27.6 / (1 - gamma)`` sweeps per halving (minutes at K = 300).
    """
    _check_channel(float(p), float(q), float(gamma))
    K = index_memory(p, q) if memory is None else _check_memory(memory)
    return _whittle_numerical_cached(float(p), float(q), float(gamma), K).copy()


def _check_memory(memory: int) -> int:
    if int(memory) != memory or memory < 1:
        raise ValueError(f"memory must be an integer >= 1, got {memory}")
    return int(memory)


# ------------------------------------------------------------------------------- the closed form
def _whittle_positive(p: float, q: float, beta: float, K: int) -> np.ndarray:
    """Closed form for ``q > p`` (Liu and Zhao 2010, discounted case, on the table's chain).

    With ``omega`` a table belief, ``c = T(omega)`` and ``D = 1 - beta q``:

    - ``W = omega`` at ``omega = 0`` (below ``p``) and ``omega = 1`` (above ``q``);
    - ``W = omega / (1 - beta (q - omega))`` on the decreasing branch ``T^k(1)``, ``k >= 1`` (beliefs in
      ``(b_H, q]``) and in the absorbing last column of the increasing one, ``T^K(0)`` (from it the belief
      never rises: it stands for ``b_H``);
    - on ``T^k(0)``, ``1 <= k < K`` (``p <= omega < b_H``): the crossing time from ``p`` is ``L = k``,
      ``g = beta^k``, ``u = (omega - beta c) / D``, ``e = (1 - beta) c / D``,
      ``X = ((1 - g) u + g e) / (1 - beta g + beta g e - beta (1 - g)(1 - u))`` (that is ``(1 - beta) V(p)``
      under the threshold policy) and ``W = u + beta (1 - u) X``.
    """
    w = _table_beliefs(p, q, K)
    W = np.empty_like(w)
    W[0, 0], W[1, 0] = 0.0, 1.0
    tail = w[1, 1:]
    W[1, 1:] = tail / (1.0 - beta * (q - tail))
    W[0, K] = w[0, K] / (1.0 - beta * (q - w[0, K]))
    if K >= 2:
        k = np.arange(1, K)
        omega, c = w[0, 1:K], w[0, 2:K + 1]
        D = 1.0 - beta * q
        g = beta ** k
        u = (omega - beta * c) / D
        e = (1.0 - beta) * c / D
        X = ((1.0 - g) * u + g * e) / (1.0 - beta * g + beta * g * e - beta * (1.0 - g) * (1.0 - u))
        W[0, 1:K] = u + beta * (1.0 - u) * X
    return W


def _whittle_threshold_policy(p: float, q: float, beta: float, K: int) -> np.ndarray:
    """Whittle index of every table state from the value of the threshold policy, for any sign of ``q - p``.

    At subsidy ``m = W(omega)`` the optimal single-channel policy senses exactly at the beliefs above
    ``omega`` (indexability with ``W`` increasing: Liu and Zhao prove both for either sign of
    ``q - p``). Its values are affine in ``m``: from a state whose passive beliefs first exceed ``omega``
    after ``L`` slots at belief ``c``, ``V = m (1 - beta^L) / (1 - beta) + beta^L (c + beta (c V(q) +
    (1 - c) V(p)))`` (``V = m / (1 - beta)`` if they never do), a 2 x 2 linear system for ``V(p), V(q)``;
    ``W`` is the ``m`` that makes sensing and passivity equal at ``omega``. Crossing times come from a
    scan of the table's chain (beliefs oscillate when ``q < p``): ``O(K^2)``, exact, no iteration.
    """
    w = _table_beliefs(p, q, K)
    S = 2 * (K + 1)
    omega = w.reshape(S)
    k = np.arange(K + 1)
    idx = np.where(w[:, None, :] > omega[None, :, None], k, K + 1)     # [2, S, K+1]
    first = np.minimum.accumulate(idx[..., ::-1], axis=-1)[..., ::-1]  # first crossing index >= k0
    s = np.arange(S)
    xs, ks = np.divmod(s, K + 1)

    def start(x: np.ndarray, k0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        kc = first[x, s, k0]
        never = kc > K
        g = np.where(never, 0.0, beta ** np.where(never, 0, kc - k0))
        return g, w[x, np.minimum(kc, K)], (1.0 - g) / (1.0 - beta)

    ones = np.ones(S, dtype=np.int64)
    gp, cp, Ap = start(0 * ones, ones)
    gq, cq, Aq = start(ones, ones)
    gn, cn, An = start(xs, np.minimum(ks + 1, K))
    a11, a12 = 1.0 - gp * beta * (1.0 - cp), -gp * beta * cp
    a21, a22 = -gq * beta * (1.0 - cq), 1.0 - gq * beta * cq
    det = a11 * a22 - a12 * a21

    def solve(r1: np.ndarray, r2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (r1 * a22 - a12 * r2) / det, (a11 * r2 - a21 * r1) / det

    Vp0, Vq0 = solve(gp * cp, gq * cq)  # V = V0 + m V1
    Vp1, Vq1 = solve(Ap, Aq)
    act0 = omega + beta * (omega * Vq0 + (1.0 - omega) * Vp0)
    act1 = beta * (omega * Vq1 + (1.0 - omega) * Vp1)
    pas0 = beta * gn * (cn + beta * cn * Vq0 + beta * (1.0 - cn) * Vp0)
    pas1 = 1.0 + beta * (An + gn * beta * (cn * Vq1 + (1.0 - cn) * Vp1))
    return ((act0 - pas0) / (pas1 - act1)).reshape(2, K + 1)


@lru_cache(maxsize=4096)
def _whittle_closed_cached(p: float, q: float, gamma: float, K: int) -> np.ndarray:
    W = _whittle_positive(p, q, gamma, K) if q > p else _whittle_threshold_policy(p, q, gamma, K)
    W.setflags(write=False)
    return W


def whittle_index_table(p: float, q: float, gamma: float, memory: int | None = None) -> np.ndarray:
    """``W[x, k]``: Whittle index at belief ``T^k(x)`` (``k = 0..K``; the last column stands for ``b_H``).

    Closed form (:func:`_whittle_positive` for ``q > p``, the threshold-policy value for ``q <= p``); it
    equals :func:`whittle_index_numerical` on the same chain (``K = memory``, default
    :func:`index_memory`) to ~1e-13. ``W[0, 0] = 0``, ``W[1, 0] = 1``, ``W(p) = p``, ``W(q) = q`` for
    ``q > p`` and ``K >= 2``.
    """
    _check_channel(float(p), float(q), float(gamma))
    K = index_memory(p, q) if memory is None else _check_memory(memory)
    return _whittle_closed_cached(float(p), float(q), float(gamma), K).copy()


def whittle_tables(p, q, gamma: float) -> np.ndarray:
    """``[N, 2, K + 1]``: each user's :func:`whittle_index_table` at its own :func:`index_memory`, padded to
    the largest ``K`` with its last (``b_H``) column, so that ``[j, u, min(k, K)]`` reads any user's index
    (never seen: ``[j, 0, K]``). What the Whittle rule and the network's index inputs look up."""
    memories = [index_memory(float(a), float(b)) for a, b in zip(p, q, strict=True)]
    table = np.empty((len(memories), 2, max(memories) + 1))
    for j, (a, b) in enumerate(zip(p, q, strict=True)):
        w = _whittle_closed_cached(float(a), float(b), float(gamma), memories[j])
        table[j, :, : w.shape[1]] = w
        table[j, :, w.shape[1]:] = w[:, -1:]
    return table


# ------------------------------------------------------------------------------------- policies
@numba.njit(cache=True)
def _index_act_kernel(position, remaining, covered, last_seen, k_since_seen, targets, degree, travel, gpow,
                      lam_pow, b_h, table, whittle, out):  # pragma: no cover - compiled
    """Targets ``[B, M]`` of the index rule; returns -1, or the length ``lam_pow`` needs if it is short.

    The arithmetic is :meth:`_IndexPolicy.scores`'s, entry by entry, for the legal targets only (the stay
    ``targets[z, 0] = z`` and the ``degree[z]`` neighbours); the choice is :meth:`act_from_scores`'s.
    """
    B, M = position.shape
    n_pow = lam_pow.shape[1]
    k_max = table.shape[2] - 1
    score = np.empty(targets.shape[1])
    for b in range(B):
        for m in range(M):
            z = position[b, m]
            if remaining[b, m] > 0:
                out[b, m] = z
                continue
            n_targets = 1 + degree[z]
            best = -np.inf
            for a in range(n_targets):
                j = targets[z, a]
                d = 1 - max(covered[b, m], 0) if j == z else travel[z, j]
                k = k_since_seen[b, m, j]
                if whittle:
                    if k >= 0:
                        idx = table[j, last_seen[b, m, j], min(k + d, k_max)]
                    else:  # never seen: b_H, the last column
                        idx = table[j, 0, k_max]
                else:
                    if k >= n_pow or d >= n_pow:
                        return max(k, d) + 1
                    bel = lam_pow[j, k] * (last_seen[b, m, j] - b_h[j]) + b_h[j] if k >= 0 else b_h[j]
                    idx = lam_pow[j, d] * (bel - b_h[j]) + b_h[j]
                score[a] = gpow[d] * idx
                best = max(best, score[a])
            chosen = z  # the stay on ties, else the lowest user index within the tolerance
            if score[0] < best - TIE_TOLERANCE:
                chosen = -1
                for a in range(1, n_targets):
                    j = targets[z, a]
                    if score[a] >= best - TIE_TOLERANCE and (chosen < 0 or j < chosen):
                        chosen = j
            out[b, m] = chosen
    return -1


class _IndexPolicy:
    """Shared scoring: ``index(core, d)`` gives ``[B, M, N]`` index values ``d`` slots ahead."""

    name = "index"
    _whittle = False

    def __init__(self, gamma: float):
        self.gamma = float(gamma)
        self._world = None

    def reset(self, core: BatchedCore) -> None:
        self._prepare(core)

    def _prepare(self, core: BatchedCore) -> None:
        """Per-world tables for the compiled act: neighbours, degrees, ``gamma^d`` and ``lambda_j^k``."""
        world = core.world
        topo, act = world.topology, world.activity
        self._world = world
        self._targets = np.ascontiguousarray(topo.action_targets, dtype=np.int64)
        self._degree = np.ascontiguousarray((topo.travel > 0).sum(axis=1), dtype=np.int64)
        self._travel = np.ascontiguousarray(topo.travel, dtype=np.int64)
        self._gpow = self.gamma ** np.arange(int(topo.travel.max()) + 2)
        self._lam = correlation(act.p, act.q)
        self._b_h = np.ascontiguousarray(stationary_belief(act.p, act.q))
        self._lam_pow = np.ones((world.n_users, 1))
        self._table = np.zeros((world.n_users, 2, 1))

    def _grow_powers(self, n: int) -> None:
        n = max(n, 2 * self._lam_pow.shape[1], 512)
        self._lam_pow = np.ascontiguousarray(self._lam[:, None] ** np.arange(n))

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
        mask = target_mask(core)
        return np.where(mask, score, -np.inf)

    def act_from_scores(self, core: BatchedCore) -> np.ndarray:
        """:meth:`act` from the ``[B, M, N]`` :meth:`scores` (the readable form; ``act`` is its compiled twin)."""
        s = self.scores(core)
        b, m = np.indices(core.position.shape)
        best = s.max(axis=-1, keepdims=True)
        target = np.argmax(s >= best - TIE_TOLERANCE, axis=-1)
        stay_ties = s[b, m, core.position] >= best[..., 0] - TIE_TOLERANCE
        target = np.where(stay_ties, core.position, target)
        return np.where(core.remaining > 0, core.position, target)

    def act(self, core: BatchedCore) -> np.ndarray:
        """``[B, M]`` targets: the best score; ties go to staying, then to the lowest user index."""
        if self._world is not core.world:
            self.reset(core)
        out = np.empty(core.position.shape, dtype=np.int64)
        while True:
            need = _index_act_kernel(core.position, core.remaining, core.covered, core.last_seen, core.k_since_seen,
                                     self._targets, self._degree, self._travel, self._gpow, self._lam_pow, self._b_h,
                                     self._table, self._whittle, out)
            if need < 0:
                return out
            self._grow_powers(int(need))


class Myopic(_IndexPolicy):
    """Greedy belief: the action whose first collectable slot has the highest discounted expected reward."""

    name = "myopic"

    def reset(self, core: BatchedCore) -> None:
        self._prepare(core)
        self._grow_powers(int(core.world.topology.travel.max()) + 2)

    def index_ahead(self, core: BatchedCore, d: np.ndarray) -> np.ndarray:
        act = core.world.activity
        return forward(belief(core), act.p, act.q, d)


class Whittle(_IndexPolicy):
    """Travel-discounted Whittle index policy (index of each user's own two-state channel)."""

    name = "whittle"
    _whittle = True

    def __init__(self, gamma: float):
        if not (0.0 < float(gamma) < 1.0):
            raise ValueError(f"gamma must be in (0, 1) for the Whittle index (a discounted index), got {gamma}")
        super().__init__(gamma)

    def reset(self, core: BatchedCore) -> None:
        self._prepare(core)
        act = core.world.activity
        self.table = whittle_tables(act.p, act.q, self.gamma)  # [N, 2, Kmax+1], padded with each b_H value
        self._table = self.table

    def index_ahead(self, core: BatchedCore, d: np.ndarray) -> np.ndarray:
        if self._world is not core.world:
            self.reset(core)
        N = core.world.n_users
        Kmax = self.table.shape[2] - 1
        k = core.k_since_seen.astype(np.int64)
        seen = k >= 0
        u = np.where(seen, core.last_seen, 0).astype(np.int64)
        ahead = np.where(seen, np.minimum(k + d, Kmax), Kmax)  # never seen: b_H, the last column
        j = np.broadcast_to(np.arange(N), ahead.shape)
        return self.table[j, u, ahead]
