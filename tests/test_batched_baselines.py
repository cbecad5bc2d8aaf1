"""The batched baselines: compiled acts equal their readable forms; candidate banks equal one-by-one runs."""

import numpy as np
import pytest

from cw_marl.core import BatchedCore
from cw_marl.evaluate import evaluate, evaluate_candidates, replicated_core
from cw_marl.model import make_world
from cw_marl.policies.baselines import RandomPolicy, RoundRobin, RoundRobinBank
from cw_marl.policies.search import MemorylessPolicy, best_memoryless, best_round_robin_threshold

WORLDS = [make_world("line", 5, [1, 2, 3, 1], 0.2, 0.8),
          make_world("ring", 8, 2, [0.3, 0.05] * 4, [0.9, 0.6] * 4, n_uavs=2),
          make_world("ring", 6, 1, [0.1, 0.2, 0.04] * 2, [0.97, 0.8, 0.99] * 2)]


@pytest.mark.parametrize("world", WORLDS, ids=["line", "ring8_two_uavs", "ring6_sticky"])
@pytest.mark.parametrize(("k_th", "tie"), [(0, "low"), (0, "high"), (3, "low"), (7, "high")])
def test_round_robin_act_is_its_readable_rule(world, k_th, tie):
    core = BatchedCore(world, 128, np.random.default_rng(4))
    pol = RoundRobin(k_th, tie)
    for _ in range(200):
        a = pol.act(core)
        assert np.array_equal(a, pol.act_reference(core))
        core.step(a)


def test_random_policy_is_the_argmax_of_masked_uniforms():
    world = WORLDS[1]
    core = BatchedCore(world, 64, np.random.default_rng(2))
    pol = RandomPolicy(5)
    twin = np.random.default_rng(5)
    for _ in range(100):
        a = pol.act(core)
        mask = core.action_mask().astype(np.float64)
        assert np.array_equal(a, (twin.random(mask.shape) * mask).argmax(axis=-1))
        core.step(a)


def test_replicated_core_copies_every_copy_state_and_stream():
    world = WORLDS[1]
    core = BatchedCore(world, 5, np.random.default_rng(9))
    core.step(core.position.copy())
    big = replicated_core(core, 3)
    for _ in range(30):
        small_r = core.step(core.position.copy()).uav_reward
        big_r = big.step(big.position.copy()).uav_reward
        assert np.array_equal(np.tile(small_r, (3, 1)), big_r)
        assert np.array_equal(np.tile(core.user_state, (3, 1)), big.user_state)


def test_candidate_bank_returns_equal_one_by_one_evaluations():
    """Every candidate's returns, CI and hit rate are those of its own ``evaluate`` (same chunks, same
    streams), also when the candidates are split into groups and episodes into chunks."""
    world = WORLDS[2]
    rules = [RoundRobin(k, tie) for tie in ("low", "high") for k in (0, 2, 5)]
    evs = evaluate_candidates(world, RoundRobinBank(rules), 0.9, episodes=300, seed=4, batch_size=128,
                              max_user_copies=2 * 128 * world.n_users)
    for rule, ev in zip(rules, evs, strict=True):
        alone = evaluate(world, RoundRobin(rule.k_th, rule.tie_break), 0.9, episodes=300, seed=4, batch_size=128)
        assert np.array_equal(ev.returns, alone.returns)
        assert (ev.mean_return, ev.ci95, ev.hit_rate) == (alone.mean_return, alone.ci95, alone.hit_rate)


def test_threshold_search_is_the_best_of_its_candidates_one_by_one():
    """The batched search picks what evaluating every candidate alone and keeping the first best picks."""
    world = WORLDS[2]
    best, best_v = None, -np.inf
    for tie in ("low", "high"):
        for k in range(6):
            v = evaluate(world, RoundRobin(k, tie), 0.9, episodes=200, seed=3).mean_return
            if v > best_v:
                best, best_v = (k, tie), v
    pol, v = best_round_robin_threshold(world, 0.9, k_max=5, episodes=200, seed=3)
    assert (pol.k_th, pol.tie_break) == best and v == best_v and pol.name == "threshold"


def test_bad_search_and_evaluation_sizes_are_refused():
    with pytest.raises(ValueError, match="k_max"):
        best_round_robin_threshold(WORLDS[0], 0.9, k_max=-1, episodes=10)
    with pytest.raises(ValueError, match="episodes"):
        evaluate(WORLDS[0], RoundRobin(), 0.9, episodes=0)
    with pytest.raises(ValueError, match="rules"):
        RoundRobinBank([])


def test_memoryless_search_is_the_best_of_its_rules_one_by_one():
    """The exhaustive memoryless search (all rules side by side) keeps what evaluating each rule alone and
    taking the first best keeps, with the same return."""
    import itertools

    world = make_world("ring", 4, 2, [0.3, 0.05] * 2, [0.9, 0.6] * 2)
    options = [[z, *world.topology.neighbours(z).tolist()] for z in range(4)]
    best, best_v = None, -np.inf
    for idle in itertools.product(*options):
        table = np.stack([np.array(idle), np.arange(4)], axis=1)
        v = evaluate(world, MemorylessPolicy(table), 0.9, episodes=150, seed=2).mean_return
        if v > best_v:
            best, best_v = table, v
    table, v = best_memoryless(world, 0.9, episodes=150, seed=2)
    assert np.array_equal(table, best) and v == best_v
