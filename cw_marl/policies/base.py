"""The interface every evaluated policy implements: batched, acting on the core's state.

A policy sees only what the UAVs know: positions, flight state, covered users' states and each UAV's own
memory ``(last_seen, k_since_seen)``; never the hidden states of uncovered users.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from cw_marl.core import BatchedCore


class BatchedPolicy(Protocol):
    name: str

    def reset(self, core: BatchedCore) -> None:
        """Called after the core's reset (all copies start a new episode)."""

    def act(self, core: BatchedCore) -> np.ndarray:
        """``[B, M]`` int64 targets, legal under ``core.action_mask()``."""
        ...


def covered_idle(core: BatchedCore) -> np.ndarray:
    """``[B, M]`` bool: the UAV hovers over a user that is idle now."""
    return core.covered_state() == 0


def memory_age(core: BatchedCore) -> np.ndarray:
    """``[B, M, N]`` slots since each UAV last saw each user; never-seen users count as infinitely old."""
    k = core.k_since_seen.astype(np.float64)
    return np.where(k < 0, np.inf, k)
