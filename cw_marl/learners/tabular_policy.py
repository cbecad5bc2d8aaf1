"""Learned Q-tables as policies: on the batched core (Monte Carlo) and on the belief MDP (exact returns).

A table state is ``(z, x, (u_i, min(k_i, K)))`` with never-seen users as ``(0, K)`` (see
:mod:`cw_marl.learners.tabular`). On the belief MDP of the solver (cap ``K_vi >= K``) each state maps to
the table state the UAV would be in: digits ``(u, k < K_vi)`` map to ``(u, min(k, K))``; the "stationary"
digit (``k >= K_vi`` or never seen) maps to ``(0, K)``. The one approximation: a user last seen *active*
more than ``K_vi`` slots ago is treated as seen idle; with ``K_vi`` large such states carry belief
``b_H`` within ``cap_error`` either way.
"""

from __future__ import annotations

import numpy as np

from cw_marl.core import BatchedCore
from cw_marl.model.config import WorldConfig
from cw_marl.solvers.belief_mdp import BeliefStateSpace
from cw_marl.solvers.memory import memory_index, memory_strides, table_digits_per_user
from cw_marl.solvers.value_iteration import BeliefMDPSolution, solve


def table_digits(last_seen: np.ndarray, k_since_seen: np.ndarray, K: int) -> np.ndarray:
    """Table digit ``2 (min(k, K) - 1) + u`` of each user; never seen -> ``(0, K)``."""
    never = k_since_seen < 0
    k = np.where(never, K, np.minimum(k_since_seen, K))
    u = np.where(never, 0, last_seen)
    return 2 * (np.maximum(k, 1) - 1) + u


def table_index(world: WorldConfig, K: int, position: np.ndarray, digits: np.ndarray) -> np.ndarray:
    """Flat table memory index in each UAV's frame (``digits [..., N]``, the covered user's ignored)."""
    return memory_index(position, digits, table_digits_per_user(K))


class TabularPolicy:
    """The greedy policy of a learned table ``greedy [N, (2K)^(N-1), 2]`` on the batched core."""

    name = "tabular_q"

    def __init__(self, world: WorldConfig, greedy: np.ndarray, memory_cap: int):
        self.world = world
        self.greedy = greedy
        self.K = memory_cap

    def reset(self, core: BatchedCore) -> None:
        if core.world.n_users != self.world.n_users or core.world.n_uavs != 1:
            raise ValueError("the table was learned for another world")

    def act(self, core: BatchedCore) -> np.ndarray:
        pos = core.position[:, 0]
        digits = table_digits(core.last_seen[:, 0], core.k_since_seen[:, 0], self.K)
        s = table_index(self.world, self.K, pos, digits)
        x = np.maximum(core.covered[:, 0], 0)
        a = self.greedy[pos, s, x]
        target = self.world.topology.action_targets[pos, a]
        return np.where(core.remaining[:, 0] > 0, pos, target)[:, None]


def table_on_belief_mdp(greedy: np.ndarray, memory_cap: int, space: BeliefStateSpace) -> np.ndarray:
    """The table's greedy actions over the solver's states: ``[N, S_vi, 2]``."""
    K = memory_cap
    if space.K < K:
        raise ValueError(f"the solver's memory cap ({space.K}) must be at least the table's ({K})")
    d = space.digits.astype(np.int64)
    stationary = d == space.stationary
    k = np.where(stationary, K, np.minimum(d // 2 + 1, K))
    u = np.where(stationary, 0, d % 2)
    t = 2 * (k - 1) + u
    flat_tab = (t * memory_strides(space.world.n_users, table_digits_per_user(K))).sum(axis=1)
    return np.ascontiguousarray(greedy[:, flat_tab, :])


def exact_return(world: WorldConfig, gamma: float, greedy: np.ndarray, memory_cap: int,
                 solver_cap: int | None = None, tolerance: float = 1e-9) -> BeliefMDPSolution:
    """Exact policy evaluation of a learned table on the belief MDP (``.value_stationary()`` is its
    expected discounted return from the standard start)."""
    from cw_marl.solvers.api import default_memory_cap

    K_vi = solver_cap or max(memory_cap, default_memory_cap(world))
    space = BeliefStateSpace(world, K_vi)
    policy = table_on_belief_mdp(greedy, memory_cap, space)
    return solve(world, gamma, K_vi, tolerance=tolerance, policy=policy)


#: :func:`exact_return_if_small` evaluates a table exactly up to this many belief-MDP states
EXACT_RETURN_MAX_STATES = 5_000_000


def exact_return_if_small(world: WorldConfig, gamma: float, greedy: np.ndarray, memory_cap: int,
                          max_states: int = EXACT_RETURN_MAX_STATES) -> float | None:
    """The table's exact expected return from the standard start (:func:`exact_return` at the solver cap
    ``max(K, default_memory_cap)``), or ``None`` where that belief MDP has more than ``max_states`` states."""
    from cw_marl.solvers.api import default_memory_cap
    from cw_marl.solvers.memory import belief_state_count

    K_vi = max(memory_cap, default_memory_cap(world))
    if belief_state_count(world.n_users, K_vi) > max_states:
        return None
    return exact_return(world, gamma, greedy, memory_cap, solver_cap=K_vi).value_stationary()
