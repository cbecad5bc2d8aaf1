"""Baselines and policy-family searches act legally and rank as they should."""

import numpy as np
import pytest

from cw_marl.core import BatchedCore
from cw_marl.evaluate import evaluate, horizon_for
from cw_marl.model import make_world
from cw_marl.policies.baselines import AlwaysStay, RandomPolicy, RoundRobin
from cw_marl.policies.search import MemorylessPolicy, best_memoryless, best_round_robin_threshold

HOTCOLD = make_world("ring", 5, 2, [0.3, 0.05, 0.3, 0.05, 0.3], [0.9, 0.6, 0.9, 0.6, 0.9])


@pytest.mark.parametrize("policy", [AlwaysStay(), RandomPolicy(0), RoundRobin(), RoundRobin(3, "high")])
def test_baselines_only_take_legal_actions(policy):
    world = make_world("line", 4, [1, 2, 3], 0.2, 0.8)
    core = BatchedCore(world, 64, np.random.default_rng(0))
    policy.reset(core)
    for _ in range(60):
        a = policy.act(core)
        assert np.all(np.take_along_axis(core.action_mask(), a[..., None], axis=-1) == 1)
        core.step(a)


def test_round_robin_goes_to_the_neighbour_seen_longest_ago():
    world = make_world("ring", 4, 1, 0.2, 0.8)
    core = BatchedCore(world, 1, np.random.default_rng(0))
    core.covered[:] = 0
    core.k_since_seen[0, 0] = [0, 5, 9, 2]
    core.last_seen[0, 0] = [0, 0, 0, 0]
    assert RoundRobin().act(core)[0, 0] == 1  # neighbours 1 (k=5) and 3 (k=2)
    core.k_since_seen[0, 0] = [0, -1, 9, -1]  # both never seen: the tie-break decides
    assert RoundRobin(tie_break="low").act(core)[0, 0] == 1
    assert RoundRobin(tie_break="high").act(core)[0, 0] == 3


def test_horizon_makes_the_tail_negligible():
    T = horizon_for(0.9)
    assert 0.9**T < 1e-6 <= 0.9 ** (T - 1)


def test_searches_find_rules_at_least_as_good_as_their_starting_points():
    table, v = best_memoryless(HOTCOLD, 0.9, episodes=400, seed=1)
    assert table.shape == (5, 2) and np.all(table[:, 1] == np.arange(5))
    rr = evaluate(HOTCOLD, RoundRobin(), 0.9, episodes=400, seed=1).mean_return
    assert v >= evaluate(HOTCOLD, AlwaysStay(), 0.9, episodes=400, seed=1).mean_return
    thr, v_thr = best_round_robin_threshold(HOTCOLD, 0.9, k_max=4, episodes=400, seed=1)
    assert v_thr >= rr - 1e-12 and thr.name == "threshold"
    with pytest.raises(ValueError, match="no neighbour"):
        MemorylessPolicy(np.array([[2, 0], [1, 1], [2, 2], [3, 3], [4, 4]])).reset(BatchedCore(HOTCOLD, 2))
