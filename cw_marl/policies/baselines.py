"""Baseline policies from the paper and the literature (see ``docs/`` for their definitions)."""

from __future__ import annotations

import numpy as np

from cw_marl.core import BatchedCore
from cw_marl.policies.base import covered_idle, memory_age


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
        mask = core.action_mask().astype(np.float64)
        u = self._rng.random(mask.shape) * mask
        return u.argmax(axis=-1)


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
        mask = core.action_mask().astype(bool)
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
        targets = core.world.topology.action_targets[core.position]  # [B, M, 1 + max_degree]
        degree = (core.world.topology.travel[core.position] > 0).sum(axis=-1)
        first = targets[..., 1]
        second = np.where(degree >= 2, targets[..., 2 % targets.shape[-1]], first)
        ahead = np.where(first == self._came_from, second, first)
        move = (core.remaining == 0) & covered_idle(core) & (degree > 0)
        out = np.where(move, ahead, core.position)
        self._came_from = np.where(move, core.position, self._came_from)
        return out
