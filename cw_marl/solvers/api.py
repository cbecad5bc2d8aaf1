"""One entry point for "solve this world exactly": the closed form where it applies, value iteration else.

The JSON shape (``to_json``) is stable: other tools and ``cw-marl compare`` consume it.
"""

from __future__ import annotations

import math
import time

import numpy as np

from cw_marl.model.config import WorldConfig
from cw_marl.model.validation import ConfigError
from cw_marl.solvers import closed_form as cf
from cw_marl.solvers.belief_mdp import cap_error, memory_cap_for
from cw_marl.solvers.memory import belief_state_count
from cw_marl.solvers.value_iteration import BeliefMDPSolution, solve, two_user_thresholds

METHODS = ("closed_form", "value_iteration")
#: Default budget of states for value iteration when no memory cap is given.
DEFAULT_STATE_BUDGET = 3e7


def default_memory_cap(world: WorldConfig, tolerance: float | None = None) -> int:
    """Cap ``K`` with ``cap_error <= tolerance`` (1e-12 for two users, 1e-3 otherwise), lowered if needed
    to fit :data:`DEFAULT_STATE_BUDGET` states (the resulting ``cap_error`` is reported)."""
    N = world.n_users
    tol = tolerance if tolerance is not None else (1e-12 if N == 2 else 1e-3)
    K = memory_cap_for(world, tol)
    n_min = int(world.topology.travel.max()) + 1
    while K > n_min and belief_state_count(N, K) > DEFAULT_STATE_BUDGET:
        K -= 1
    return K


def is_two_user(world: WorldConfig) -> bool:
    return world.n_users == 2 and world.n_uavs == 1


def solve_world(world: WorldConfig, gamma: float, method: str | None = None, memory_cap: int | None = None,
                tolerance: float = 1e-9, progress: bool = False) -> dict:
    """Solve and return the stable JSON-able summary (see ``docs/RESULTS.md`` for the fields)."""
    if method is not None and method not in METHODS:
        raise ConfigError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if world.n_uavs > 1:
        if method == "closed_form":
            raise ConfigError("method 'closed_form' applies to one UAV only; a fleet is solved by team value "
                             "iteration (--method value_iteration)")
        return solve_team_world(world, gamma, memory_cap=memory_cap, tolerance=tolerance, progress=progress)
    method = method or ("closed_form" if is_two_user(world) else "value_iteration")
    if method == "closed_form":
        if not is_two_user(world):
            raise ConfigError("method 'closed_form' applies to the two-user topology with one UAV only; "
                             "use --method value_iteration")
        t0 = time.perf_counter()
        sol = cf.solve_two_user(world.activity.p, world.activity.q, int(world.topology.travel[0, 1]), gamma,
                                world.reward)
        seconds = time.perf_counter() - t0
        pr = sol.problem
        return {"method": "closed_form", "regime": [sol.regime(0), sol.regime(1)],
                "k_th": [None if k == math.inf else int(k) for k in sol.k_th],
                "b_th": list(sol.b_th), "b_L": [pr.b_L(0), pr.b_L(1)], "b_H": [pr.b_H(0), pr.b_H(1)],
                "value_stationary": sol.value_stationary(), "gamma": gamma, "solve_seconds": seconds}
    K = memory_cap if memory_cap is not None else default_memory_cap(world)
    vi = solve(world, gamma, K, tolerance=tolerance, progress=progress)
    out = summary_value_iteration(vi)
    return out


def solve_team_world(world: WorldConfig, gamma: float, memory_cap: int | None = None, tolerance: float = 1e-9,
                     progress: bool = False) -> dict:
    """The exact team optimum of ``n_uavs`` UAVs with one shared memory (team value iteration, modified
    policy iteration with 5 evaluation sweeps). Default cap: the smallest ``K`` with ``cap_error <= 3e-3``
    (the rule of the optimum rows of ``cw-marl compare``), never lowered to fit: a world over the memory
    limit is refused with the estimate."""
    from cw_marl.solvers.team_value_iteration import TEAM_CAP_ERROR, solve_team, team_memory_cap

    if world.n_uavs > 1 and not world.share_observations:
        raise ConfigError("share_observations must be True for the exact team optimum: the belief MDP of a fleet "
                         "holds one team memory")
    K = memory_cap if memory_cap is not None else team_memory_cap(world, TEAM_CAP_ERROR)
    sol = solve_team(world, gamma, K, tolerance=tolerance, progress=progress, evaluation_sweeps=5)
    return {"method": "team_value_iteration", "value_stationary": sol.value_stationary(), "gamma": gamma,
            "n_uavs": world.n_uavs, "share_observations": world.share_observations, "memory_cap": K,
            "cap_error": cap_error(world, K), "error_bound": sol.error_bound, "n_states": sol.space.n_states,
            "sweeps": sol.sweeps, "evaluation_sweeps": sol.extras.get("evaluation_sweeps", 0),
            "solve_seconds": sol.solve_seconds}


def summary_value_iteration(vi: BeliefMDPSolution) -> dict:
    world = vi.space.world
    out = {"method": "value_iteration", "value_stationary": vi.value_stationary(), "gamma": vi.gamma,
           "memory_cap": vi.memory_cap, "cap_error": cap_error(world, vi.memory_cap),
           "error_bound": vi.error_bound, "n_states": vi.space.n_states, "sweeps": vi.sweeps,
           "solve_seconds": vi.solve_seconds}
    if is_two_user(world):
        k_th, regime = two_user_thresholds(vi)
        act = world.activity
        n = int(world.topology.travel[0, 1])
        # b_th from value iteration: the belief at the first k where moving is optimal (indexed by the
        # uncovered user); the exact continuous threshold lies in (T^{k_th - 1}(0), T^{k_th}(0)].
        b_th = [None, None]
        for c in (0, 1):
            u = 1 - c
            b_th[u] = float(act.b_H[u]) if k_th[c] is None else float(act.forward(0.0, k_th[c], user=u))
        out.update(regime=regime, k_th=k_th, b_th=b_th, b_L=[float(x) for x in act.forward(0.0, n)],
                   b_H=[float(x) for x in act.b_H])
    return out


def to_builtin(obj):
    if isinstance(obj, dict):
        return {k: to_builtin(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_builtin(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj
