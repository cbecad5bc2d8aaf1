"""The solver and the core describe the same world: Monte Carlo on the core matches exact values."""

import numpy as np
import pytest

from cw_marl.evaluate import evaluate
from cw_marl.model import make_world
from cw_marl.policies.baselines import AlwaysStay
from cw_marl.policies.optimal import TablePolicy
from cw_marl.policies.threshold import TwoUserThreshold
from cw_marl.solvers.api import default_memory_cap, solve_world
from cw_marl.solvers.closed_form import solve_two_user
from cw_marl.solvers.value_iteration import solve


def _within(ev, exact, se=4.0):
    assert abs(ev.mean_return - exact) < se * ev.ci95 / 1.96, (ev.mean_return, ev.ci95, exact)


def test_optimal_two_user_policy_on_the_core_matches_the_closed_form_value():
    world = make_world("two_user", travel_slots=3, p=0.1, q=0.9)
    sol = solve(world, 0.9, default_memory_cap(world), tolerance=1e-10)
    ev = evaluate(world, TablePolicy(sol), 0.9, episodes=20000, seed=1)
    _within(ev, solve_two_user(0.1, 0.9, 3, 0.9).value_stationary())
    ev_thr = evaluate(world, TwoUserThreshold([4, 4]), 0.9, episodes=20000, seed=1)
    _within(ev_thr, sol.value_stationary())
    # common random numbers: the same user trajectories, so the optimal policy never loses on average
    assert np.mean(ev.returns - ev_thr.returns) == pytest.approx(0.0, abs=0.02)


def test_optimal_ring_policy_on_the_core_matches_value_iteration():
    world = make_world("ring", 4, 2, [0.1, 0.2, 0.15, 0.3], [0.9, 0.8, 0.85, 0.75])
    sol = solve(world, 0.9, 12, tolerance=1e-8)
    ev = evaluate(world, TablePolicy(sol), 0.9, episodes=20000, seed=2)
    # the cap replaces beliefs older than K by b_H: the optimum of the capped MDP differs by <= cap effects
    _within(ev, sol.value_stationary(), se=5.0)


def test_policy_evaluation_is_exact_for_always_stay_and_the_greedy_policy():
    world = make_world("ring", 4, 2, 0.2, 0.8)
    sol = solve(world, 0.9, 8, tolerance=1e-10)
    stay = solve(world, 0.9, 8, tolerance=1e-10, policy=np.zeros_like(sol.policy))
    # never moving: V(0, .) and V(1, .) are eqs. (23)-(24)
    p, q, g = 0.2, 0.8, 0.9
    v0 = p * g / ((1 - g) * (1 - (q - p) * g))
    v1 = (1 - (1 - p) * g) / ((1 - g) * (1 - (q - p) * g))
    assert np.allclose(stay.V[..., 0], v0, atol=1e-8) and np.allclose(stay.V[..., 1], v1, atol=1e-8)
    again = solve(world, 0.9, 8, tolerance=1e-10, policy=sol.policy)
    assert np.abs(again.V - sol.V).max() < 1e-8
    ev = evaluate(world, AlwaysStay(), 0.9, episodes=4000, seed=0)
    _within(ev, stay.value_stationary())


def test_point_queries_agree_with_the_sweep_kernel():
    world = make_world("ring", 5, [1, 2, 1, 3, 2], [0.1, 0.2, 0.3, 0.1, 0.25], 0.8)
    sol = solve(world, 0.9, 6, tolerance=1e-9)
    rng = np.random.default_rng(0)
    z = rng.integers(0, 5, 300)
    flat = rng.integers(0, sol.space.s_mem, 300)
    for x in (0, 1):
        qv = sol.q_values(z, x, flat)
        best = qv.max(axis=1)
        assert np.allclose(best, sol.V[z, flat, x], atol=1e-8)
        assert np.array_equal(qv.argmax(axis=1), sol.policy[z, flat, x])


def test_lemma1_on_rings_and_lines_staying_over_an_active_user():
    for world in (make_world("ring", 4, 2, [0.1, 0.3, 0.2, 0.05], [0.9, 0.7, 0.85, 0.6]),
                  make_world("line", 3, [1, 3], 0.2, 0.8)):
        sol = solve(world, 0.9, 8, tolerance=1e-8)
        assert np.all(sol.policy[..., 1] == 0)


def test_solve_refuses_too_large_problems_before_allocating():
    with pytest.raises(ValueError, match=r"needs about [0-9.]+ GiB .* over the limit"):
        solve_world(make_world("ring", 6, 2), 0.9, memory_cap=40)
    with pytest.raises(ValueError, match="too large for exact solution.*learner"):
        solve_world(make_world("ring", 9, 2), 0.9)
    with pytest.raises(ValueError, match="memory_cap"):
        solve_world(make_world("ring", 4, 3), 0.9, memory_cap=2)
    # a decentralised fleet has no belief MDP of its own (each UAV its own memory): only the team one
    with pytest.raises(ValueError, match="share_observations must be True"):
        solve_world(make_world("ring", 4, 2, n_uavs=2), 0.9)
    with pytest.raises(ValueError, match="closed_form"):
        solve_world(make_world("ring", 4, 2), 0.9, method="closed_form")

