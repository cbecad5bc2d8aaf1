"""Baseline policies from the paper and the literature (see ``docs/`` for their definitions)."""

from __future__ import annotations

import numba
import numpy as np

from cw_marl.core import BatchedCore
from cw_marl.policies.base import covered_idle, memory_age, target_mask


class AlwaysStay:
    """Never leave the start user (the paper's Case I taken everywhere)."""

    name = "always_stay"

    def reset(self, core: BatchedCore) -> None:
        pass

    def act(self, core: BatchedCore) -> np.ndarray:
        return core.position.copy()


class RandomPolicy:
    """Uniform over the legal actions every slot (in flight the only legal action is the target)."""

    name = "random"

    def __init__(self, seed: int | None = 0):
        self._rng = np.random.default_rng(seed)

    def reset(self, core: BatchedCore) -> None:
        pass

    def act(self, core: BatchedCore) -> np.ndarray:
        # one uniform draw per copy, UAV and user (the stream is the same whatever the mask), the largest
        # legal one wins: argmax of ``u * mask``, compiled
        u = self._rng.random((core.batch_size, core.world.n_uavs, core.world.n_users))
        out = np.empty(core.position.shape, dtype=np.int64)
        legal = np.ascontiguousarray(core.world.topology.stay_or_neighbour)
        _masked_argmax_kernel(u, core.position, core.remaining, legal, out)
        return out


@numba.njit(cache=True)
def _masked_argmax_kernel(u, position, remaining, legal, out):  # pragma: no cover - compiled
    """``out[b, m] = argmax_j u[b, m, j] mask[b, m, j]`` (the first maximum) with the core's action mask:
    hovering, the stay and the neighbours; in flight, only the target."""
    B, M, N = u.shape
    for b in range(B):
        for m in range(M):
            z = position[b, m]
            flying = remaining[b, m] > 0
            best = -1.0
            arg = 0
            for j in range(N):
                ok = (j == z) if flying else legal[z, j] != 0
                v = u[b, m, j] if ok else 0.0
                if v > best:
                    best = v
                    arg = j
            out[b, m] = arg


@numba.njit(cache=True)
def _round_robin_kernel(position, remaining, covered, k_since_seen, targets, degree, k_th, tie_high,
                        out):  # pragma: no cover - compiled
    """:meth:`RoundRobin.act` for per-copy thresholds ``k_th [B]`` and tie-breaks ``tie_high [B]``: from an
    idle covered user, the neighbour seen longest ago (never seen = infinitely long ago; among equals the
    lowest index, or the highest where ``tie_high``) if it was last seen ``k >= k_th`` slots ago."""
    B, M = position.shape
    for b in range(B):
        for m in range(M):
            z = position[b, m]
            out[b, m] = z
            if remaining[b, m] > 0 or covered[b, m] != 0 or degree[z] == 0:
                continue
            oldest = -1.0
            target = z
            for a in range(1, 1 + degree[z]):  # neighbours in increasing index order
                j = targets[z, a]
                k = k_since_seen[b, m, j]
                age = np.inf if k < 0 else float(k)
                if age > oldest or (tie_high[b] and age == oldest):
                    oldest = age
                    target = j
            if oldest >= k_th[b]:
                out[b, m] = target


def round_robin_act(core: BatchedCore, k_th: np.ndarray, tie_high: np.ndarray) -> np.ndarray:
    """``[B, M]`` targets of the (threshold) round-robin rule with per-copy ``k_th`` and tie-breaks."""
    topo = core.world.topology
    out = np.empty(core.position.shape, dtype=np.int64)
    _round_robin_kernel(core.position, core.remaining, core.covered, core.k_since_seen,
                        np.ascontiguousarray(topo.action_targets, dtype=np.int64), _degree(topo),
                        np.ascontiguousarray(k_th, dtype=np.float64), np.ascontiguousarray(tie_high, dtype=np.bool_),
                        out)
    return out


def _degree(topology) -> np.ndarray:
    return np.ascontiguousarray((topology.travel > 0).sum(axis=1), dtype=np.int64)


class RoundRobin:
    """Stay over an active user; from an idle user move at once toward the neighbour seen longest ago.

    Ties (e.g. two never-seen neighbours) go to the neighbour with the lowest user index
    (``tie_break="low"``) or the highest (``"high"``); the tie-break changes returns, so quote it. With
    ``k_th > 0`` it waits until the target was last seen at least ``k_th`` slots ago: a threshold rule
    on the paper's ``k`` (eqs. 46-47), counted from the last sighting, not from arrival.
    """

    name = "round_robin"

    def __init__(self, k_th: int = 0, tie_break: str = "low"):
        if tie_break not in ("low", "high"):
            raise ValueError(f"tie_break must be 'low' or 'high', got {tie_break!r}")
        self.k_th = k_th
        self.tie_break = tie_break

    def reset(self, core: BatchedCore) -> None:
        pass

    def act(self, core: BatchedCore) -> np.ndarray:
        B = core.batch_size
        return round_robin_act(core, np.full(B, float(self.k_th)), np.full(B, self.tie_break == "high"))

    def act_reference(self, core: BatchedCore) -> np.ndarray:
        """:meth:`act` on ``[B, M, N]`` arrays (the readable form of the compiled rule, for tests)."""
        mask = target_mask(core)
        age = memory_age(core)
        N = core.world.n_users
        neighbour = mask.copy()
        b, m = np.indices(core.position.shape)
        neighbour[b, m, core.position] = False
        # the oldest neighbour; among equally old ones the lowest or highest index
        older = np.where(neighbour, age, -1.0)
        oldest = older.max(axis=-1, keepdims=True)
        candidates = neighbour & (older == oldest)
        idx = np.arange(N)
        if self.tie_break == "low":
            target = np.where(candidates, idx, N).min(axis=-1)
        else:
            target = np.where(candidates, idx, -1).max(axis=-1)
        target = np.clip(target, 0, N - 1)
        target_age = np.take_along_axis(age, target[..., None], axis=-1)[..., 0]
        move = covered_idle(core) & (target_age >= self.k_th) & neighbour.any(axis=-1)
        return np.where(move, target, core.position)


class RoundRobinBank:
    """Several round-robin rules as one :class:`~cw_marl.policies.base.CandidateBank`: in a core of
    ``C x B0`` copies, copies ``c B0 .. (c + 1) B0 - 1`` follow rule ``c`` (one compiled pass for all)."""

    name = "round_robin_bank"

    def __init__(self, rules: list[RoundRobin]):
        if not rules:
            raise ValueError("rules must hold at least one RoundRobin")
        self.rules = list(rules)
        self.names = [r.name for r in self.rules]

    def subset(self, candidates: np.ndarray) -> RoundRobinBank:
        return RoundRobinBank([self.rules[int(c)] for c in candidates])

    def reset(self, core: BatchedCore) -> None:
        C = len(self.rules)
        if core.batch_size % C:
            raise ValueError(f"batch_size {core.batch_size} is not a multiple of the {C} candidates")
        B0 = core.batch_size // C
        self._k_th = np.repeat([float(r.k_th) for r in self.rules], B0)
        self._tie_high = np.repeat([r.tie_break == "high" for r in self.rules], B0)

    def act(self, core: BatchedCore) -> np.ndarray:
        if getattr(self, "_k_th", None) is None or self._k_th.shape[0] != core.batch_size:
            self.reset(core)
        return round_robin_act(core, self._k_th, self._tie_high)


class AlwaysMove:
    """The paper's "always move" regime (Case III) taken everywhere: stay over an active user (Lemma 1);
    from an idle one leave at once, keeping the direction of travel (clockwise on a ring from the standard
    start, bouncing at a line's ends). It never waits, unlike a threshold rule with ``k_th > n``."""

    name = "always_move"

    def reset(self, core: BatchedCore) -> None:
        self._came_from = np.full(core.position.shape, -1, dtype=np.int64)

    def act(self, core: BatchedCore) -> np.ndarray:
        if getattr(self, "_came_from", None) is None or self._came_from.shape != core.position.shape:
            self.reset(core)
        topo = core.world.topology
        targets = topo.action_targets[core.position]  # [B, M, 1 + max_degree]
        degree = _degree(topo)[core.position]
        first = targets[..., 1]
        second = np.where(degree >= 2, targets[..., 2 % targets.shape[-1]], first)
        ahead = np.where(first == self._came_from, second, first)
        move = (core.remaining == 0) & covered_idle(core) & (degree > 0)
        out = np.where(move, ahead, core.position)
        self._came_from = np.where(move, core.position, self._came_from)
        return out


def next_hops(travel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(dist [N, N], hop [N, N])``: shortest travel slots between users, and the first user on a
    shortest route from ``z`` to ``j`` (``hop[z, z] = z``; ties to the lowest index)."""
    from cw_marl.model.topology import shortest_travel

    dist = shortest_travel(travel)
    t = np.where(travel > 0, travel, np.inf).astype(np.float64)
    # per z: [k, j], the first edge z -> k then the shortest route k -> j (a row at a time: N^2 memory, not N^3)
    hop = np.stack([np.argmin(t[z][:, None] + dist, axis=0) for z in range(len(travel))])
    np.fill_diagonal(hop, np.arange(len(travel)))
    return dist, hop


class HeadForBest:
    """Fly to the user where staying for ever is worth most, and stay there (a planner base, issue 31).

    At each decision over user ``z`` with beliefs ``b`` (eq. 3), the value of flying to ``j`` (``d =
    dist(z, j)`` slots, 0 for ``z``) and staying for ever is ``gamma^d R (b_H / (1 - gamma) + (T^d(b_j) -
    b_H) / (1 - gamma rho))`` (the discounted sum of ``T^t``, eq. 3, ``rho = q - p``); the UAV takes the
    first edge of a shortest route to the best ``j``, or stays when ``j = z``. Re-decided at every
    decision, so a user that turns out idle is left when another's value is higher."""

    name = "head_for_best"

    def __init__(self, gamma: float):
        from cw_marl.model.validation import check_real

        self.gamma = check_real("gamma", gamma, 0.0, 1.0, low_open=True, high_open=True)
        self._world = None

    def reset(self, core: BatchedCore) -> None:
        if self._world is not core.world:
            self._world = core.world
            self._dist, self._hop = next_hops(core.world.topology.travel)

    def act(self, core: BatchedCore) -> np.ndarray:
        from cw_marl.policies.base import belief

        self.reset(core)
        act = core.world.activity
        g = self.gamma
        rho = act.q - act.p
        d = self._dist[core.position]  # [B, M, N]
        b = belief(core)
        arrive = act.b_H + rho ** d * (b - act.b_H)
        value = g ** d * core.world.reward * (act.b_H / (1 - g) + (arrive - act.b_H) / (1 - g * rho))
        best = np.argmax(value, axis=-1)
        out = self._hop[core.position, best]
        return np.where(core.remaining == 0, out, core.position)
