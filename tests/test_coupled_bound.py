"""The position-coupled bound (cw_marl/bounds/coupled.py, docs/theory.md 6.4): its pieces against independent
computations, its validity against the exact oracle for the program's multipliers and for arbitrary ones, and
its refusals. The 200-world check of tests/test_bounds.py covers it too (it is one of ``upper_bounds``)."""

from __future__ import annotations

import subprocess
import sys
from collections import deque

import numpy as np
import pytest
from test_bounds import cap_value_error, oracle_cap, world_draws  # the oracle's helpers (same folder)

from cw_marl.bounds import upper_bounds
from cw_marl.bounds.coupled import ConfigError, ProgramTooLargeError, _info, coupled_bound, dual_bound, memory_of
from cw_marl.bounds.lagrangian import lagrangian_bound
from cw_marl.bounds.positions import position_graph, time_to_reach
from cw_marl.evaluate import evaluate
from cw_marl.model import graph, line, make_world, ring
from cw_marl.policies.baselines import RoundRobin
from cw_marl.policies.index import Whittle
from cw_marl.solvers.value_iteration import solve

pytestmark = pytest.mark.usefixtures("one_numba_thread")  # tests/conftest.py


# ------------------------------------------------------------------------- the position graph
def _slot_walk_times(topology, j: int) -> dict:
    """Independent: breadth-first search over (position, slot) with moves spelled out from the edge list,
    the first slot at which the UAV can hover over ``j`` from every position (keyed as in the docstring)."""
    moves: dict = {}
    for a, b, n in topology.edges:
        for i, k in ((a, b), (b, a)):
            chain = [("hover", i)] + [("edge", i, k, s) for s in range(n - 1, 0, -1)] + [("hover", k)]
            for x, y in zip(chain, chain[1:], strict=False):
                moves.setdefault(x, set()).add(y)
    for i in range(topology.n_users):
        moves.setdefault(("hover", i), set()).add(("hover", i))
    # reverse BFS from hover(j)
    back: dict = {}
    for x, ys in moves.items():
        for y in ys:
            back.setdefault(y, set()).add(x)
    dist = {("hover", j): 0}
    todo = deque([("hover", j)])
    while todo:
        y = todo.popleft()
        for x in back.get(y, ()):
            if x not in dist:
                dist[x] = dist[y] + 1
                todo.append(x)
    return dist


@pytest.mark.parametrize("topology", [line(4, [1, 3, 2]), ring(5, [2, 1, 3, 1, 2]),
                                      graph(4, [(0, 1, 2), (1, 2, 1), (0, 2, 3), (2, 3, 2)])])
def test_time_to_reach_matches_a_slot_by_slot_search(topology):
    g = position_graph(topology)
    assert g.n_positions == topology.n_users + 2 * sum(n - 1 for _, _, n in topology.edges)
    reach = time_to_reach(g, topology)
    for j in range(topology.n_users):
        want = _slot_walk_times(topology, j)
        for z in range(g.n_positions):
            key = ("hover", z) if g.is_hover[z] else ("edge", int(g.edge_from[z]), int(g.edge_to[z]),
                                                      int(g.slots_left[z]))
            assert reach[j, z] == want[key], (j, key)


# ------------------------------------------------------------------------- the stale relaxation
@pytest.mark.parametrize("p,q,K", [(0.02, 0.97, 5), (0.3, 0.9, 3), (0.2, 0.25, 1)])
def test_stale_mixture_reproduces_the_belief_of_eq_3(p, q, K):
    U, nxt, prob, arrive, first = _info(K, p, q)
    b_h = p / (1 - (q - p))
    for x in (0, 1):
        dist = np.zeros(U)
        dist[first[x]] = 1.0  # one slot after leaving a user seen in state x
        for k in range(1, K + 30):
            # the belief of x next slot, averaged over the relaxation's information states, is T^(k+1)(x)
            want = b_h + (q - p) ** (k + 1) * (x - b_h)
            assert float(dist @ arrive) == pytest.approx(want, abs=1e-12), (x, k)
            new = np.zeros(U)
            np.add.at(new, nxt[:, 0], dist * prob[:, 0])
            np.add.at(new, nxt[:, 1], dist * prob[:, 1])
            dist = new


def test_memory_is_what_the_chain_needs_and_at_most_the_cap():
    K = memory_of(np.array([0.02, 0.3, 0.2]), np.array([0.98, 0.9, 0.25]), 48)
    # rho = 0.96 needs 226 slots (capped at 48); 0.6^18 = 1.02e-4 > 1e-4 >= 0.6^19; 0.05^3 > 1e-4 >= 0.05^4
    np.testing.assert_array_equal(K, [48, 19, 4])


# ------------------------------------------------------------------------- validity and tightness
def _optimum(world, gamma):
    K = oracle_cap(world, gamma, world.n_users)
    sol = solve(world, gamma, K, tolerance=1e-6)
    return sol.value_stationary(), sol.value_stationary() - cap_value_error(world, gamma, K)


def test_coupled_bound_is_above_the_optimum_and_below_whittle_travel():
    for _, world, gamma in world_draws(16, seed=5, sizes=(0.3, 0.4, 0.2, 0.1)):
        optimum, lower = _optimum(world, gamma)
        cb = coupled_bound(world, gamma)
        assert cb.value >= lower - 1e-9, (cb, optimum, world.env_kwargs())
        # the certificate (our own Bellman sweeps on the solver's duals) agrees with the solver's optimum
        assert cb.value == pytest.approx(cb.lp_value, rel=1e-6, abs=1e-7)
        # measured on every draw, not a theorem: the position coupling never loses to the travel relaxation
        assert cb.value <= lagrangian_bound(world, gamma).value * (1 + 1e-6) + 1e-7


def test_where_the_simplex_runs_out_of_time_the_interior_point_method_gives_the_same_certified_bound(monkeypatch):
    from cw_marl.bounds import coupled

    for _, world, gamma in world_draws(3, seed=21, sizes=(0.0, 0.5, 0.5, 0.0)):
        optimum, lower = _optimum(world, gamma)
        simplex = coupled_bound(world, gamma)
        assert simplex.method == "highs-ds"
        with monkeypatch.context() as m:
            m.setattr(coupled, "SIMPLEX_SECONDS", 1e-7)  # the simplex stops at once
            ipm = coupled_bound(world, gamma)
        assert ipm.method == "highs-ipm"
        # both certified from their own duals, the same program's optimum, and above the exact optimum
        assert ipm.value == pytest.approx(simplex.value, rel=1e-6, abs=1e-7)
        assert ipm.value >= lower - 1e-9


def test_every_multiplier_gives_a_bound_above_the_optimum():
    # the Lagrangian theorem itself, independent of the program: random multipliers of both signs
    rng = np.random.default_rng(0)
    for _, world, gamma in world_draws(4, seed=11, sizes=(0.5, 0.5, 0.0, 0.0)):
        optimum, lower = _optimum(world, gamma)
        window = 3
        for scale in (0.1, 1.0):
            lam = rng.normal(0.0, scale, (world.n_users, 2 * window + 2))
            assert dual_bound(world, gamma, lam, window=window, memory=6) >= lower - 1e-7
        # at the program's multipliers the dual value is the certified bound
        cb = coupled_bound(world, gamma, window=window, memory=6)
        assert cb.value >= lower - 1e-9


def test_compare_rings_within_ten_percent_of_the_optimum():
    # the N = 3..5 comparison rings (docs/RESULTS.md, "How near the optimum at 128 users?")
    for n in (3, 4, 5):
        for p, q in ((0.2, 0.8), ([0.3, 0.05], [0.9, 0.6])):
            pp = p if np.isscalar(p) else [p[i % 2] for i in range(n)]
            qq = q if np.isscalar(q) else [q[i % 2] for i in range(n)]
            world = make_world("ring", n, 2, pp, qq)
            optimum = solve(world, 0.9, 12, tolerance=1e-8).value_stationary()
            cb = coupled_bound(world, 0.9).value
            assert optimum - 1e-6 <= cb <= 1.10 * optimum, (n, p, cb, optimum)


def test_coupled_bound_above_monte_carlo_returns_at_large_n():
    p, q = [0.2, 0.2, 0.3, 0.02], [0.3, 0.3, 0.9, 0.97]  # two fast users, a hot and a sticky one, repeated
    world = make_world("ring", 32, 3, p * 8, q * 8)
    cb = coupled_bound(world, 0.95).value
    for policy in (RoundRobin(), Whittle(0.95)):
        ev = evaluate(world, policy, 0.95, episodes=512, seed=3)
        assert ev.mean_return - 3 * ev.ci95 <= cb, (policy.name, ev.mean_return, cb)
    # and it is tighter than the travel relaxation on a ring whose good users are far apart
    assert cb < lagrangian_bound(world, 0.95).value


# ------------------------------------------------------------------------- refusals
def test_fleets_are_refused_in_one_line_and_skipped_by_upper_bounds():
    world = make_world("ring", 6, 2, 0.2, 0.8, n_uavs=2)
    with pytest.raises(ConfigError, match="n_uavs must be 1"):
        coupled_bound(world, 0.9)
    out = upper_bounds(world, 0.9)
    assert "coupled" not in out["bounds"] and out["details"]["coupled"].startswith("skipped: n_uavs = 2")


def test_a_program_too_large_is_refused_with_its_size():
    world = make_world("ring", 128, 3, 0.02, 0.98)
    with pytest.raises(ProgramTooLargeError, match=r"window=100000.*GiB"):
        coupled_bound(world, 0.9, window=100_000)
    with pytest.raises(ProgramTooLargeError):  # asked for: refused, not skipped
        upper_bounds(world, 0.9, window=100_000)
    with pytest.raises(ConfigError, match="window"):
        coupled_bound(world, 0.9, window=0)
    cmd = [sys.executable, "-m", "cw_marl.cli", "bound", "--topology", "ring", "--n-users", "128", "--window",
           "100000"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode == 2 and "GiB" in res.stderr and len(res.stderr.strip().splitlines()) == 1
