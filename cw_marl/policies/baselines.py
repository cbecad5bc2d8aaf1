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
