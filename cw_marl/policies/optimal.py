"""The exact optimum as a batched policy: the greedy action of a value-iteration solution, read off the
UAV's own memory (the same capped state the solver uses)."""

from __future__ import annotations

import numpy as np

from cw_marl.core import BatchedCore
from cw_marl.solvers.value_iteration import BeliefMDPSolution


class TablePolicy:
    """Acts by a table over the belief MDP's states (``[N, S, 2]`` action indices, 0 = stay).

    With a solution's greedy table this is the optimal policy (``name="optimal"``); any other table of the
    same shape (a learned one, a threshold rule) runs the same way, so Monte Carlo returns on the core can
    be set beside exact policy evaluation.
    """

    def __init__(self, solution: BeliefMDPSolution, table: np.ndarray | None = None, name: str = "optimal"):
        if solution.space.world.n_uavs != 1:
            raise ValueError("TablePolicy drives one UAV")
        self.solution = solution
        self.table = solution.policy if table is None else table
        self.name = name

    def reset(self, core: BatchedCore) -> None:
        if core.world.n_users != self.solution.space.world.n_users:
            raise ValueError("the policy was solved for another number of users")

    def act(self, core: BatchedCore) -> np.ndarray:
        sol = self.solution
        pos = core.position[:, 0]
        flat = sol.state_of(pos, core.covered[:, 0], core.last_seen[:, 0], core.k_since_seen[:, 0])
        x = np.maximum(core.covered[:, 0], 0)
        a = self.table[pos, flat, x]
        target = sol.action_targets(pos, a)
        return np.where(core.remaining[:, 0] > 0, pos, target)[:, None]
