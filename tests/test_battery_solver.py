"""The exact battery solver against independent values: a closed form, value iteration without a battery,
backward induction without one, and Monte Carlo on the core; and the baselines' return-to-base rule."""

from __future__ import annotations

import numpy as np
import pytest

from cw_marl import registry
from cw_marl.evaluate import evaluate, paired_diff
from cw_marl.model.config import make_world
from cw_marl.model.validation import ConfigError
from cw_marl.policies.base import PolicySettings
from cw_marl.solvers.battery import solve_battery
from cw_marl.solvers.finite_horizon import solve_mission
from cw_marl.solvers.value_iteration import solve

USERS = dict(p=[0.1, 0.3, 0.2], q=[0.6, 0.7, 0.65])  # correlations <= 0.5: a memory cap of 12 errs by < 3e-4


def test_always_active_users_give_the_closed_form_of_stay_until_empty_then_recharge():
    """q = 1 and b_H = 1: the base user is always active, so hovering there until the battery is empty and
    recharging is optimal: V = (1 - g^B) / (1 - g) / (1 - g^(B + C)) (a geometric series of cycles)."""
    g, B, C = 0.9, 7, 3
    world = make_world("ring", n_users=3, travel_slots=2, p=0.5, q=1.0, battery_slots=B, recharge_slots=C)
    sol = solve_battery(world, g, 6, tolerance=1e-12)
    assert sol.value_stationary() == pytest.approx((1 - g**B) / (1 - g) / (1 - g ** (B + C)), abs=1e-9)


def test_a_growing_battery_converges_to_the_endless_optimum():
    g = 0.9
    endless = solve(make_world("ring", n_users=3, travel_slots=2, **USERS), g, 12, tolerance=1e-12).value_stationary()
    gaps = []
    for B in (8, 20, 60, 150):
        world = make_world("ring", n_users=3, travel_slots=2, battery_slots=B, recharge_slots=5, **USERS)
        gaps.append(endless - solve_battery(world, g, 12, tolerance=1e-12).value_stationary())
    assert all(a > b for a, b in zip(gaps, gaps[1:], strict=False))  # the battery only ever costs
    assert gaps[0] > 0.05 and 0 <= gaps[-1] < 1e-6


def test_a_battery_longer_than_the_mission_changes_nothing_and_a_long_mission_reaches_the_endless_battery():
    g = 0.9
    plain = make_world("line", n_users=3, travel_slots=2, **USERS)
    mission = solve_mission(plain, g, 40, 12)
    world = make_world("line", n_users=3, travel_slots=2, battery_slots=45, recharge_slots=5, **USERS)
    both = solve_battery(world, g, 12, horizon=40)
    for t in (1, 2, 7, 40):
        assert both.value_stationary(t) == pytest.approx(mission.value_stationary(t), abs=1e-12)
    tight = make_world("line", n_users=3, travel_slots=2, battery_slots=9, recharge_slots=4, **USERS)
    endless = solve_battery(tight, g, 12, tolerance=1e-12).value_stationary()
    long = solve_battery(tight, g, 12, horizon=250)
    assert 0 <= endless - long.value_stationary() <= g**250 / (1 - g)
    assert np.all(np.diff(long.start_values) >= -1e-12)  # more slots left are never worth less


def test_the_battery_optimum_on_the_core_matches_its_exact_value_and_beats_every_safe_baseline():
    g = 0.9
    world = make_world("ring", n_users=3, travel_slots=2, battery_slots=10, recharge_slots=5, **USERS)
    policy, detail = registry.make_policy("optimal", world, g)
    exact = policy.solution.value_stationary()
    opt = evaluate(world, policy, g, episodes=6000, seed=3)
    assert abs(opt.mean_return - exact) < opt.ci95 + 0.002  # the cap's error is far below the CI
    settings = PolicySettings(search_episodes=300, seed=3)
    for name in ("always_stay", "always_move", "round_robin", "myopic", "whittle", "random", "threshold"):
        base, detail = registry.make_policy(name, world, g, settings)
        assert "returns to base" in detail
        ev = evaluate(world, base, g, episodes=6000, seed=3)  # raises if any action strands the UAV
        diff, ci = paired_diff(ev, opt)
        assert diff < ci, name


def test_the_solver_refuses_worlds_it_cannot_hold_with_the_size():
    big = make_world("ring", n_users=5, battery_slots=20)
    with pytest.raises(ConfigError, match="at most 4"):
        solve_battery(big, 0.9, 8)
    world = make_world("ring", n_users=4, battery_slots=400)
    with pytest.raises(ConfigError, match=r"needs about [\d.]+ GiB"):
        solve_battery(world, 0.9, 40, memory_limit_bytes=2**30)
    with pytest.raises(ConfigError, match="battery_slots must be set"):
        solve_battery(make_world("ring", n_users=3), 0.9, 8)


def test_the_planner_plans_with_the_battery_and_improves_on_its_battery_safe():
    """On a battery world the planner's candidates are the mask's (landing included) and its rollouts carry
    the battery: it never strands the UAV, and it beats the return-to-base whittle rule it may plan over."""
    from cw_marl.policies.battery import battery_safe
    from cw_marl.policies.index import Whittle
    from cw_marl.policies.planner import RolloutPlanner

    g = 0.9
    world = make_world("ring", n_users=3, travel_slots=2, battery_slots=8, recharge_slots=3, **USERS)
    base = battery_safe(world, Whittle(g))
    planner = RolloutPlanner(world, g, base, rollouts=32, seed=1)
    ev_base = evaluate(world, battery_safe(world, Whittle(g)), g, episodes=600, seed=4)
    ev_plan = evaluate(world, planner, g, episodes=600, seed=4)  # raises if an action strands the UAV
    diff, ci = paired_diff(ev_plan, ev_base)
    assert diff > ci
    exact = solve_battery(world, g, 12).value_stationary()
    assert ev_plan.mean_return <= exact + ev_plan.ci95
