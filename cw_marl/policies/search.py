"""Policy families searched for their best member: memoryless rules and round-robin threshold rules.

Searches rank candidates by Monte Carlo return on common random numbers (one seed for all); the winner
should then be re-evaluated on a fresh seed, since picking the best of many on one seed flatters it.
"""

from __future__ import annotations

import itertools

import numpy as np

from cw_marl.core import BatchedCore
from cw_marl.evaluate import evaluate, evaluate_candidates
from cw_marl.model.config import WorldConfig
from cw_marl.model.validation import check_int
from cw_marl.policies.baselines import RoundRobin, RoundRobinBank


class MemorylessPolicy:
    """Action from the position and the covered user's state only: ``table[z, x]`` is a target user."""

    name = "memoryless"

    def __init__(self, table: np.ndarray):
        self.table = np.asarray(table, dtype=np.int64)

    def reset(self, core: BatchedCore) -> None:
        legal = core.world.topology.stay_or_neighbour
        z = np.arange(core.world.n_users)
        if not np.all(legal[z[:, None], self.table]):
            raise ValueError("memoryless table holds a target that is no neighbour")

    def act(self, core: BatchedCore) -> np.ndarray:
        pos = core.position[:, 0]
        x = np.maximum(core.covered[:, 0], 0)
        return np.where(core.remaining[:, 0] > 0, pos, self.table[pos, x])[:, None]


class MemorylessBank:
    """Several memoryless tables as one :class:`~cw_marl.policies.base.CandidateBank` (one UAV): in a core
    of ``C x B0`` copies, copies ``c B0 .. (c + 1) B0 - 1`` follow ``tables[c]``."""

    name = "memoryless_bank"

    def __init__(self, tables: np.ndarray):
        self.tables = np.asarray(tables, dtype=np.int64)
        if self.tables.ndim != 3 or self.tables.shape[0] == 0 or self.tables.shape[2] != 2:
            raise ValueError(f"tables must be [C >= 1, N, 2] targets, got shape {self.tables.shape}")
        self.names = [MemorylessPolicy.name] * self.tables.shape[0]

    def subset(self, candidates: np.ndarray) -> MemorylessBank:
        return MemorylessBank(self.tables[np.asarray(candidates)])

    def reset(self, core: BatchedCore) -> None:
        C = self.tables.shape[0]
        if core.batch_size % C:
            raise ValueError(f"batch_size {core.batch_size} is not a multiple of the {C} candidates")
        legal = core.world.topology.stay_or_neighbour
        z = np.arange(core.world.n_users)
        if not np.all(legal[z[None, :, None], self.tables]):
            raise ValueError("memoryless table holds a target that is no neighbour")
        self._candidate = np.repeat(np.arange(C), core.batch_size // C)

    def act(self, core: BatchedCore) -> np.ndarray:
        pos = core.position[:, 0]
        x = np.maximum(core.covered[:, 0], 0)
        return np.where(core.remaining[:, 0] > 0, pos, self.tables[self._candidate, pos, x])[:, None]


def best_memoryless(world: WorldConfig, gamma: float, episodes: int = 2000, seed: int = 0,
                    exhaustive_limit: int = 3000) -> tuple[np.ndarray, float]:
    """Best ``a(z, x)`` with "stay over an active user" (Lemma 1) and, over an idle user, stay or one
    neighbour: exhaustive when there are at most ``exhaustive_limit`` rules, else coordinate ascent from
    "move clockwise". Returns the table and its return on the search seed."""
    N = world.n_users
    options = [[z, *world.topology.neighbours(z).tolist()] for z in range(N)]
    n_rules = int(np.prod([len(o) for o in options]))

    def make_table(idle_targets) -> np.ndarray:
        table = np.empty((N, 2), dtype=np.int64)
        table[:, 0] = idle_targets  # x = 0: the chosen target (possibly itself)
        table[:, 1] = np.arange(N)  # x = 1: stay
        return table

    def score(idle_targets) -> float:
        return evaluate(world, MemorylessPolicy(make_table(idle_targets)), gamma, episodes=episodes,
                        seed=seed).mean_return

    if n_rules <= exhaustive_limit:  # every rule on the same episodes, side by side
        rules = list(itertools.product(*options))
        evals = evaluate_candidates(world, MemorylessBank(np.stack([make_table(r) for r in rules])), gamma,
                                    episodes=episodes, seed=seed)
        i = int(np.argmax([ev.mean_return for ev in evals]))  # the first best, as max() over the rules keeps
        return make_table(rules[i]), evals[i].mean_return
    else:
        best = [o[1] for o in options]  # move to the first neighbour
        improved = True
        current = score(best)
        while improved:
            improved = False
            for z in range(N):
                for t in options[z]:
                    cand = list(best)
                    cand[z] = t
                    v = score(cand)
                    if v > current + 1e-12:
                        best, current, improved = cand, v, True
    return make_table(best), score(best)


def best_round_robin_threshold(world: WorldConfig, gamma: float, k_max: int = 12, episodes: int = 2000,
                               seed: int = 0) -> tuple[RoundRobin, float]:
    """The threshold rule of the tabular issue on a graph: stay over an active user; from an idle one
    move toward the neighbour seen longest ago once it was last seen ``k >= k_th`` slots ago. Searched
    over ``k_th`` in ``0..k_max`` and both tie-breaks (in that order; the first best wins).

    All ``2 (k_max + 1)`` candidates run side by side on the same episodes (common random numbers: one
    core, copies per candidate); each candidate's return is the one ``evaluate`` gives it alone.
    """
    check_int("k_max", k_max, 0)
    rules = [RoundRobin(k_th=k, tie_break=tie) for tie in ("low", "high") for k in range(k_max + 1)]
    bank = RoundRobinBank(rules)
    if world.has_battery:  # each candidate with the return-to-base rule it will run with
        from cw_marl.policies.battery import ReturnToBaseBank

        bank = ReturnToBaseBank(bank, world)
    evals = evaluate_candidates(world, bank, gamma, episodes=episodes, seed=seed)
    values = [ev.mean_return for ev in evals]
    i = int(np.argmax(values))  # the first of equal maxima, as a strict-improvement scan would keep
    best = rules[i]
    best.name = "threshold"
    return best, values[i]
