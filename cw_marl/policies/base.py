"""The interface every evaluated policy implements: batched, acting on the core's state.

A policy sees only what the UAVs know: positions, flight state, covered users' states and each UAV's own
memory ``(last_seen, k_since_seen)``; never the hidden states of uncovered users.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from cw_marl.core import BatchedCore
from cw_marl.model.activity import forward
from cw_marl.model.validation import ConfigError, check_int, check_real
from cw_marl.models import FOLDER as SHIPPED_MODELS

#: The exact optimum is solved on the spot up to this many users by default (ring N = 6 takes ~1 min and
#: ~1 GiB here); ``max_exact_users`` raises it up to the solver's limit of 8.
DEFAULT_MAX_EXACT_USERS = 5


class PolicyUnavailableError(Exception):
    """A policy that cannot run on this world; the message goes into the table."""


@dataclass
class PolicySettings:
    """What building and evaluating a policy takes; the defaults of ``cw-marl compare`` and of a sweep's
    ``[evaluate]`` table (one home: both read them from here)."""

    episodes: int = 4000                # Monte Carlo episodes, common random numbers from ``seed``
    seed: int = 0
    search_episodes: int = 2000         # for the best k_th of the threshold rule (on seed + 1)
    models_dir: Path = SHIPPED_MODELS   # the shipped checkpoints (package data cw_marl.models)
    dqn_model: Path | None = None       # this checkpoint is the dqn row (instead of a search of models_dir)
    train: bool = False                 # train a DQN where no checkpoint matches the world
    train_minutes: float = 10.0
    tabular_updates: int = 200_000_000
    max_exact_users: int = DEFAULT_MAX_EXACT_USERS
    progress: bool = True

    def validated(self) -> PolicySettings:
        check_int("episodes", self.episodes, 2)
        check_int("search_episodes", self.search_episodes, 2)
        check_int("tabular_updates", self.tabular_updates, 1)
        check_int("max_exact_users", self.max_exact_users, 2, 8)
        check_int("seed", self.seed, 0)
        if not isinstance(self.train, bool):
            raise ConfigError(f"train must be true or false, got {self.train!r}")
        check_real("train_minutes", self.train_minutes, 0.0, 1e6, low_open=True)
        return self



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


def target_mask(core: BatchedCore) -> np.ndarray:
    """``[B, M, N]`` bool: the legal target users (the core's mask without a battery world's landing action,
    which a target-scoring rule does not score; :class:`~cw_marl.policies.battery.ReturnToBase` lands)."""
    return core.action_mask()[..., :core.world.n_users].astype(bool)


def arrival_slots(core: BatchedCore) -> np.ndarray:
    """``[B, M, N]`` slots from now until a hovering UAV would first collect at each user: 1 to stay,
    the edge's travel slots to fly to a neighbour (0 where the target is not a legal action)."""
    travel = core.world.topology.travel[core.position]  # [B, M, N]
    mask = target_mask(core)
    d = np.where(mask, travel, 0)
    b, m = np.indices(core.position.shape)
    d[b, m, core.position] = 1
    return d
