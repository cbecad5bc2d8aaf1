"""Threshold structure read off a policy: a learned table or the exact solution, side by side.

Every rule counts ``k`` = slots since the target user was last seen (idle), as in eqs. 46-47; the waiting
time at an idle user of Fig. 9 is a different quantity and is named ``wait`` where reported.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from cw_marl.learners.tabular_policy import table_digits, table_index
from cw_marl.model.config import WorldConfig
from cw_marl.solvers.belief_mdp import digit_of
from cw_marl.solvers.value_iteration import BeliefMDPSolution

#: decide(z, x, u [N], k [N]) -> target user, for one hovering UAV
Decide = Callable[[int, int, np.ndarray, np.ndarray], int]


def table_decider(world: WorldConfig, greedy: np.ndarray, memory_cap: int) -> Decide:
    def decide(z: int, x: int, u: np.ndarray, k: np.ndarray) -> int:
        d = table_digits(np.asarray(u), np.asarray(k), memory_cap)
        a = int(greedy[z, int(table_index(world, memory_cap, np.array(z), d)), x])
        return int(world.topology.action_targets[z, a])

    return decide


def solution_decider(sol: BeliefMDPSolution) -> Decide:
    space = sol.space

    def decide(z: int, x: int, u: np.ndarray, k: np.ndarray) -> int:
        d = digit_of(np.asarray(u), np.asarray(k), space.K)
        a = int(sol.policy[z, int(space.memory_index(z, d)), x])
        return int(space.world.topology.action_targets[z, a])

    return decide


def two_user_k_th(decide: Decide, n: int, k_max: int) -> list[int | None]:
    """Per covered user: the smallest ``k`` in ``[n, k_max]`` at which moving from it (idle) is chosen."""
    out: list[int | None] = []
    for c in (0, 1):
        found = None
        for k in range(n, k_max + 1):
            u = np.zeros(2, dtype=np.int64)
            kk = np.zeros(2, dtype=np.int64)
            kk[1 - c] = k
            if decide(c, 0, u, kk) == 1 - c:
                found = k
                break
        out.append(found)
    return out


def line3_above_a(decide: Decide, n: int, k_max: int) -> dict:
    """Table 2: UAV over idle A (0) of the line A-B-C; B and C last seen idle ``k_B``, ``k_C`` ago.

    Returns the staircase ``{k_C: smallest k_B at which it moves to B}`` over ``k_B in [n, k_max]`` and
    ``k_C in [2n, k_max]`` (C is at least ``2n`` slots behind), and the corner ``(k_B^th, k_C^th)``: the
    smallest ``k_B`` at which it ever moves and the smallest ``k_C`` at which it does so there.
    """
    stair: dict[int, int | None] = {}
    for kc in range(2 * n, k_max + 1):
        stair[kc] = None
        for kb in range(n, k_max + 1):
            if decide(0, 0, np.zeros(3, np.int64), np.array([0, kb, kc])) == 1:
                stair[kc] = kb
                break
    moves = [kb for kb in stair.values() if kb is not None]
    if not moves:
        return {"staircase": stair, "k_B_th": None, "k_C_th": None}
    kb_th = min(moves)
    kc_th = min(kc for kc, kb in stair.items() if kb == kb_th)
    return {"staircase": stair, "k_B_th": kb_th, "k_C_th": kc_th}


def line3_above_b(decide: Decide, n: int, k_max: int) -> dict:
    """Table 3: UAV over idle B (1), C (2) seen longer ago than A (0). For each ``k_A``: the smallest
    ``k_C > k_A`` at which it moves to C; ``k_C_th`` = the smallest over ``k_A``; and how often a move goes
    to the neighbour seen longer ago."""
    stair: dict[int, int | None] = {}
    toward_older = 0
    moves = 0
    for ka in range(n, k_max + 1):
        stair[ka] = None
        for kc in range(ka + 1, k_max + 1):
            t = decide(1, 0, np.zeros(3, np.int64), np.array([ka, 0, kc]))
            if t != 1:
                moves += 1
                toward_older += t == 2
                if t == 2 and stair[ka] is None:
                    stair[ka] = kc
    found = [kc for kc in stair.values() if kc is not None]
    return {"staircase": stair, "k_C_th": min(found) if found else None,
            "moves_toward_older": (toward_older / moves) if moves else None}


def ring_rule(decide: Decide, world: WorldConfig, k_max: int) -> dict:
    """Ring: over idle user 0 with its two neighbours last seen idle ``k_left``, ``k_right`` ago (others
    long ago): how often a move goes to the neighbour seen longer ago, and the smallest ``k`` of the older
    neighbour at which it moves, given the other neighbour was just left (``k = n``)."""
    N = world.n_users
    left, right = N - 1, 1
    n = int(world.topology.travel[0, 1])
    toward_older = moves = 0
    threshold = None
    for kl in range(n, k_max + 1):
        for kr in range(n, k_max + 1):
            if kl == kr:
                continue
            k = np.full(N, k_max, dtype=np.int64)
            k[0] = 0
            k[left], k[right] = kl, kr
            t = decide(0, 0, np.zeros(N, np.int64), k)
            if t != 0:
                moves += 1
                toward_older += t == (left if kl > kr else right)
    for ko in range(n + 1, k_max + 1):
        k = np.full(N, k_max, dtype=np.int64)
        k[0] = 0
        k[right], k[left] = n, ko
        if decide(0, 0, np.zeros(N, np.int64), k) != 0:
            threshold = ko
            break
    return {"moves_toward_older": (toward_older / moves) if moves else None, "k_th_older": threshold}


def threshold_readout(world: WorldConfig, greedy: np.ndarray, memory_cap: int) -> dict:
    """The threshold structure of a learned table in the form this world has one: ``k_th`` per user for two
    users (eqs. 46-47), the rule above A and above B for a line of three, the ring rule on a ring
    (``cw-marl tabular`` prints it); ``{"k_th": None}`` elsewhere."""
    decide = table_decider(world, greedy, memory_cap)
    out: dict = {"k_th": None}
    if world.n_users == 2:
        out["k_th"] = two_user_k_th(decide, int(world.topology.travel[0, 1]), memory_cap)
    elif world.topology.name == "line" and world.n_users == 3:
        n = int(world.topology.travel[0, 1])
        out["threshold_rule"] = {"above_A": line3_above_a(decide, n, memory_cap),
                                 "above_B": line3_above_b(decide, n, memory_cap)}
    elif world.topology.name == "ring":
        out["threshold_rule"] = ring_rule(decide, world, memory_cap)
    return out
