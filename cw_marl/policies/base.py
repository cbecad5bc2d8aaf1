"""The interface every evaluated policy implements: batched, acting on the core's state.

A policy sees only what the UAVs know: positions, flight state, covered users' states and each UAV's own
memory ``(last_seen, k_since_seen)``; never the hidden states of uncovered users.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from cw_marl.core import BatchedCore
from cw_marl.model.activity import forward


class BatchedPolicy(Protocol):
    name: str

    def reset(self, core: BatchedCore) -> None:
        """Called after the core's reset (all copies start a new episode)."""

    def act(self, core: BatchedCore) -> np.ndarray:
        """``[B, M]`` int64 targets, legal under ``core.action_mask()``."""
        ...


class CandidateBank(Protocol):
    """``C`` candidate policies run side by side (:func:`cw_marl.evaluate.evaluate_candidates`)."""

    names: list[str]

    def subset(self, candidates: np.ndarray) -> BatchedPolicy:
        """One batched policy for a core of ``len(candidates) x B0`` copies in which copies
        ``i B0 .. (i + 1) B0 - 1`` follow candidate ``candidates[i]``."""
        ...


def covered_idle(core: BatchedCore) -> np.ndarray:
    """``[B, M]`` bool: the UAV hovers over a user that is idle now."""
    return core.covered_state() == 0


def memory_age(core: BatchedCore) -> np.ndarray:
    """``[B, M, N]`` slots since each UAV last saw each user; never-seen users count as infinitely old."""
    k = core.k_since_seen.astype(np.float64)
    return np.where(k < 0, np.inf, k)


def belief(core: BatchedCore) -> np.ndarray:
    """``[B, M, N]`` each UAV's belief that each user is active *now*, from its own memory only.

    ``T^k(u)`` (eq. 3) with ``u`` the state last seen ``k`` slots ago; a user never seen has the
    stationary belief ``b_H`` (eq. 5), the law the users start from.
    """
    act = core.world.activity
    u = core.last_seen.astype(np.float64)
    k = core.k_since_seen
    seen = k >= 0
    b = forward(np.where(seen, u, 0.0), act.p, act.q, np.where(seen, k, 0))
    return np.where(seen, b, act.b_H)


def arrival_slots(core: BatchedCore) -> np.ndarray:
    """``[B, M, N]`` slots from now until a hovering UAV would first collect at each user: 1 to stay,
    the edge's travel slots to fly to a neighbour (0 where the target is not a legal action)."""
    travel = core.world.topology.travel[core.position]  # [B, M, N]
    mask = core.action_mask().astype(bool)
    d = np.where(mask, travel, 0)
    b, m = np.indices(core.position.shape)
    d[b, m, core.position] = 1
    return d
