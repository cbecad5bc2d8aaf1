"""The rollout planner (cw_marl/policies/planner.py): a batched policy on the core, agreeing with the exact
optimum (value iteration) where the optimum's choice is clear, and near it in return."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from cw_marl.core import BatchedCore
from cw_marl.evaluate import evaluate, paired_ratio
from cw_marl.model import line, make_world
from cw_marl.policies.base import belief
from cw_marl.policies.index import Whittle
from cw_marl.policies.planner import RolloutPlanner, base_candidate, decision_latency
from cw_marl.registry import PolicySettings, PolicyUnavailableError, make_policy
from cw_marl.solvers.value_iteration import solve

pytestmark = pytest.mark.usefixtures("one_numba_thread")  # tests/conftest.py
ROOT = Path(__file__).resolve().parent.parent


def run_slots(world, policy, batch: int, slots: int, seed: int = 0):
    core = BatchedCore(world, batch, np.random.default_rng(seed))
    policy.reset(core)
    for _ in range(slots):
        yield core
        core.step(policy.act(core))


def test_planner_acts_legally_and_leaves_the_real_core_untouched():
    world = make_world("line", 4, [1, 2, 3], [0.1, 0.3, 0.05, 0.2], [0.9, 0.7, 0.95, 0.8])
    planner = RolloutPlanner(world, 0.9, Whittle(0.9), rollouts=8, horizon=20, seed=1)
    fields = ("user_state", "position", "origin", "remaining", "last_seen", "k_since_seen", "covered", "slot",
              "stream")
    for core in run_slots(world, planner, batch=16, slots=30):
        before = {f: getattr(core, f).copy() for f in fields}
        action = planner.act(core)
        assert action.shape == (16, 1)
        mask = core.action_mask()
        assert np.all(mask[np.arange(16), 0, action[:, 0]] == 1)
        for f in fields:
            np.testing.assert_array_equal(getattr(core, f), before[f], err_msg=f)
    assert planner.decisions > 0


def test_planner_takes_the_optimal_action_where_the_optimum_is_clear():
    """States reached by the optimum on a hot/cold line; where value iteration's best action beats every
    other by more than 0.3 (a clear choice), the planner (no margin, many rollouts) takes it."""
    world = make_world("line", 3, 2, [0.3, 0.05, 0.3], [0.9, 0.6, 0.9])
    gamma = 0.9
    sol = solve(world, gamma, 20, tolerance=1e-8)
    planner = RolloutPlanner(world, gamma, base_candidate("whittle", gamma), rollouts=256, margin=0.0, seed=3)
    from cw_marl.policies.optimal import TablePolicy

    optimal = TablePolicy(sol)
    agree = clear = 0
    for core in run_slots(world, optimal, batch=64, slots=25, seed=5):
        hovering_idle = (core.remaining[:, 0] == 0) & (core.covered[:, 0] == 0)
        rows = np.flatnonzero(hovering_idle)
        if rows.size == 0:
            continue
        pos = core.position[rows, 0]
        flat = sol.state_of(pos, core.covered[rows, 0], core.last_seen[rows, 0], core.k_since_seen[rows, 0])
        qv = sol.q_values(pos, 0, flat)
        ordered = np.sort(qv, axis=1)
        sure = ordered[:, -1] - ordered[:, -2] > 0.3
        if not sure.any():
            continue
        targets, returns = planner.action_values(core, rows[sure])
        chosen = targets[np.arange(targets.shape[0]), np.argmax(returns.mean(axis=2), axis=1)]
        best = sol.action_targets(pos[sure], np.argmax(qv[sure], axis=1))
        agree += int((chosen == best).sum())
        clear += int(sure.sum())
    assert clear >= 20
    assert agree == clear


def test_rollout_users_are_drawn_from_the_exact_belief():
    world = make_world("ring", 4, 2, [0.1, 0.4, 0.2, 0.05], [0.9, 0.6, 0.8, 0.95])
    core = BatchedCore(world, 1, np.random.default_rng(0))
    for _ in range(7):  # wander so that memories differ
        core.step(np.array([[core.world.topology.neighbours(int(core.position[0, 0]))[0]
                             if core.remaining[0, 0] == 0 else core.position[0, 0]]]))
    while core.remaining[0, 0] > 0:
        core.step(core.position.copy())
    b = belief(core)[0, 0]
    act = world.activity
    k = core.k_since_seen[0, 0]
    u = core.last_seen[0, 0]
    # the belief written out from eqs. (3) and (5), independently of cw_marl.model.activity
    expect = np.where(k >= 0, act.b_H + (act.q - act.p) ** np.maximum(k, 0) * (u - act.b_H), act.b_H)
    np.testing.assert_allclose(b, expect, atol=1e-12)
    planner = RolloutPlanner(world, 0.9, Whittle(0.9), rollouts=20_000, horizon=1, seed=2)
    users = planner.sample_users(core, np.array([0]))[0]  # [R, N]
    freq = users.mean(axis=0)
    assert np.all(np.abs(freq - b) <= 4 * np.sqrt(b * (1 - b) / 20_000) + 1e-12)
    z = int(core.position[0, 0])
    assert np.all(users[:, z] == core.covered[0, 0])
    # a one-slot rollout of staying earns exactly the covered user's observed state
    _, returns = planner.action_values(core, np.array([0]))
    assert returns[0, 0].mean() == pytest.approx(float(core.covered[0, 0]), abs=1e-12)


def test_planner_is_near_the_optimum_on_a_small_ring():
    world = make_world("ring", 3, 2, [0.3, 0.05, 0.3], [0.9, 0.6, 0.9])
    sol = solve(world, 0.9, 20, tolerance=1e-8)
    from cw_marl.policies.optimal import TablePolicy

    planner = RolloutPlanner(world, 0.9, base_candidate("whittle", 0.9), rollouts=32, seed=0)
    ev = evaluate(world, planner, 0.9, episodes=400, seed=11)
    opt = evaluate(world, TablePolicy(sol), 0.9, episodes=400, seed=11)
    ratio, ci = paired_ratio(ev, opt)
    assert ratio >= 0.98 - ci


def test_registry_builds_the_planner_with_its_latency_and_refuses_fleets():
    world = make_world("ring", 3, 2, 0.2, 0.8)
    policy, detail = make_policy("planner", world, 0.9, PolicySettings(search_episodes=50, episodes=50))
    assert policy.name == "planner" and "ms/decision" in detail
    assert decision_latency(RolloutPlanner(world, 0.9, Whittle(0.9), rollouts=4, horizon=10), decisions=3) > 0
    with pytest.raises(PolicyUnavailableError):
        make_policy("planner", make_world("ring", 4, 2, 0.2, 0.8, n_uavs=2), 0.9, PolicySettings(search_episodes=50))
    with pytest.raises(ValueError, match="rollouts"):
        RolloutPlanner(world, 0.9, Whittle(0.9), rollouts=0)


# ----------------------------------------------------------------------- bases: head_for_best, a checkpoint
def test_next_hops_follow_a_shortest_route():
    from cw_marl.policies.baselines import next_hops

    dist, hop = next_hops(line(4, [1, 3, 2]).travel)
    np.testing.assert_array_equal(dist[0], [0, 1, 4, 6])
    assert hop[0, 3] == 1 and hop[3, 0] == 2 and hop[2, 2] == 2


def test_head_for_best_flies_to_the_best_stay_and_stays():
    from cw_marl.policies.baselines import HeadForBest

    # a line of 4: the start user and its neighbours are cold, user 3 is sticky and often active
    world = make_world(line(4, 2), p=[0.05, 0.05, 0.05, 0.3], q=[0.2, 0.2, 0.2, 0.97])
    pol = HeadForBest(0.95)
    core = BatchedCore(world, 4, np.random.default_rng(0))
    core.reset()
    pol.reset(core)
    at = []
    for _ in range(60):
        a = pol.act(core)
        core.step(a)
        at.append(core.position[:, 0].copy())
    assert (np.array(at[-20:]) == 3).all()  # there after 3 edges of 2 slots, and staying


def test_stay_value_of_head_for_best_is_the_sum_of_eq_3():
    # the closed form in HeadForBest: sum_t gamma^t T^t(b) = b_H / (1 - gamma) + (b - b_H) / (1 - gamma rho)
    p, q, g, b = 0.1, 0.85, 0.93, 0.9
    rho, b_h = q - p, p / (1 - (q - p))
    direct = sum(g ** t * (b_h + rho ** t * (b - b_h)) for t in range(2000))
    assert b_h / (1 - g) + (b - b_h) / (1 - g * rho) == pytest.approx(direct, rel=1e-10)


def test_a_checkpoint_base_forks_its_memory_for_the_rollouts():
    from cw_marl.checkpoints import load

    world = make_world("ring", 4, 2, 0.2, 0.8)
    base = load(ROOT / "models" / "compare_ring4_homogeneous.pt").batched
    core = BatchedCore(world, 3, np.random.default_rng(1))
    core.reset()
    base.reset(core)
    for _ in range(5):
        core.step(base.act(core))
    fork = base.fork(np.array([2, 0]), 3)
    assert torch.equal(fork.memory.state[:3], base.memory.state[[2, 2, 2]])
    assert torch.equal(fork.memory.state[3:], base.memory.state[[0, 0, 0]])
    fork.memory.state += 1  # a fork's memory is its own
    assert not torch.equal(fork.memory.state[:1], base.memory.state[2:3])
    planner = RolloutPlanner(world, 0.9, base, rollouts=8, seed=0)
    ev = evaluate(world, planner, 0.9, episodes=8, seed=0)
    assert np.isfinite(ev.mean_return) and planner.decisions > 0
