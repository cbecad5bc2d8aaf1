"""The batched dynamics core: statistics, timing of rewards and flights, memory, validation."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cw_marl.core import NEVER, BatchedCore
from cw_marl.model import make_world


def test_user_chains_match_p_q_and_b_h_within_4_standard_errors():
    p = np.array([0.1, 0.3, 0.05, 0.2])
    q = np.array([0.9, 0.6, 0.8, 0.95])
    world = make_world("ring", 4, 2, p, q)
    B, T = 4000, 260  # >= 1e6 transitions per user
    core = BatchedCore(world, B, np.random.default_rng(123))
    n01 = np.zeros(4)
    n0 = np.zeros(4)
    n11 = np.zeros(4)
    n1 = np.zeros(4)
    active = np.zeros(4)
    for _ in range(T):
        before = core.user_state.copy()
        active += before.sum(axis=0)
        core.step(core.position)
        after = core.user_state
        n0 += (before == 0).sum(axis=0)
        n01 += ((before == 0) & (after == 1)).sum(axis=0)
        n1 += (before == 1).sum(axis=0)
        n11 += ((before == 1) & (after == 1)).sum(axis=0)
    assert (n0 + n1).min() >= 1e6
    p_hat, q_hat = n01 / n0, n11 / n1
    assert np.all(np.abs(p_hat - p) < 4 * np.sqrt(p * (1 - p) / n0))
    assert np.all(np.abs(q_hat - q) < 4 * np.sqrt(q * (1 - q) / n1))
    b_h = p / (1 - q + p)
    # successive states are correlated: the variance of the mean carries the factor (1 + lam) / (1 - lam)
    lam = q - p
    se = np.sqrt(b_h * (1 - b_h) / (B * T) * (1 + lam) / (1 - lam))
    assert np.all(np.abs(active / (B * T) - b_h) < 4 * se)


def test_always_stay_earns_r_exactly_when_user_0_is_active():
    world = make_world("ring", 5, 2, [0.2, 0.1, 0.3, 0.2, 0.1], 0.8, reward=2.5)
    core = BatchedCore(world, 64, np.random.default_rng(0))
    for _ in range(300):
        active = core.user_state[:, 0] == 1
        r = core.step(np.zeros((64, 1), dtype=np.int64)).uav_reward[:, 0]
        np.testing.assert_array_equal(r, np.where(active, 2.5, 0.0))


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_move_over_n_slots_gives_n_slots_without_reward_or_observation(n):
    world = make_world("two_user", travel_slots=n, p=0.999, q=1.0 - 1e-9)  # users almost always active
    core = BatchedCore(world, 1, np.random.default_rng(1))
    core.user_state[:] = 1
    core.step(np.array([[1]]))  # slot 0: decide to move from user 0 to user 1
    rewards = [0.0]
    for _t in range(1, n):  # in flight: no observation, only "continue" is legal
        assert core.remaining[0, 0] == n - _t
        assert core.covered[0, 0] == -1
        assert core.action_mask()[0, 0].tolist() == [0, 1]
        rewards.append(float(core.step(np.array([[1]])).uav_reward[0, 0]))
    # slot n: hovering over user 1, which was observed on arrival
    assert core.remaining[0, 0] == 0 and core.position[0, 0] == 1
    assert core.k_since_seen[0, 0, 1] == 0 and core.k_since_seen[0, 0, 0] == n
    assert len(rewards) == n and sum(rewards) == 0.0
    assert core.covered[0, 0] == core.user_state[0, 1]


def test_memory_counts_slots_since_seen_and_never_seen_is_explicit():
    world = make_world("line", 3, 1)
    core = BatchedCore(world, 1, np.random.default_rng(0))
    assert core.k_since_seen[0, 0].tolist() == [0, NEVER, NEVER]
    assert core.last_seen[0, 0].tolist()[1:] == [NEVER, NEVER]
    core.step(np.array([[0]]))
    core.step(np.array([[1]]))  # n = 1: hovering over user 1 next slot
    assert core.k_since_seen[0, 0].tolist() == [1, 0, NEVER]
    core.step(np.array([[1]]))
    assert core.k_since_seen[0, 0].tolist() == [2, 0, NEVER]
    assert core.slot[0] == 3


def test_two_uavs_on_one_active_user_serve_it_once_lowest_index_rewarded():
    world = make_world("two_user", travel_slots=1, n_uavs=2, p=0.99, q=0.999999)
    core = BatchedCore(world, 1, np.random.default_rng(0))
    assert core.position[0].tolist() == [0, 1]
    core.step(np.array([[0, 0]]))  # uav_1 flies to user 0 (one slot)
    for _ in range(20):
        active = core.user_state[0, 0] == 1
        res = core.step(np.array([[0, 0]]))
        assert res.uav_reward[0].tolist() == ([1.0, 0.0] if active else [0.0, 0.0])
        assert res.user_service[0, 0] == (1.0 if active else 0.0)


def test_illegal_action_raises_and_changes_nothing():
    world = make_world("ring", 6, 2)
    core = BatchedCore(world, 3, np.random.default_rng(0))
    before = (core.user_state.copy(), core.position.copy(), core.slot.copy())
    with pytest.raises(ValueError, match="outside its action mask: allowed targets are \\[0, 1, 5\\]"):
        core.step(np.array([[0], [3], [0]]))
    assert np.array_equal(core.user_state, before[0]) and np.array_equal(core.slot, before[2])
    core.step(np.array([[1], [1], [1]]))  # all fly to user 1 (2 slots)
    with pytest.raises(ValueError, match="allowed targets are \\[1\\]"):
        core.step(np.array([[1], [0], [1]]))  # in flight only "continue" is legal


def test_standard_start_positions_and_stationary_draw():
    world = make_world("ring", 6, 2, n_uavs=4)
    assert world.start_positions().tolist() == [0, 1, 3, 4]
    core = BatchedCore(world, 20000, np.random.default_rng(5))
    assert core.position[0].tolist() == [0, 1, 3, 4]
    assert abs(core.user_state.mean() - 0.5) < 0.01
    assert np.all(core.slot == 0)


@given(st.integers(0, 2**32 - 1), st.sampled_from(["two_user", "line", "ring"]), st.integers(2, 6),
       st.integers(1, 3), st.integers(1, 3))
@settings(max_examples=40, deadline=None)
def test_masks_never_empty_and_memory_consistent_under_random_play(seed, topo, n_users, n_slots, n_uavs):
    n_users = 2 if topo == "two_user" else n_users
    world = make_world(topo, None if topo == "two_user" else n_users, n_slots, n_uavs=min(n_uavs, n_users))
    core = BatchedCore(world, 8, np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 1)
    for _ in range(40):
        mask = core.action_mask()
        assert np.all(mask.sum(axis=-1) >= 1)
        actions = (rng.random(mask.shape) * mask).argmax(-1)
        core.step(actions)
        hovering = core.remaining == 0
        b, m = np.nonzero(hovering)
        assert np.all(core.k_since_seen[b, m, core.position[b, m]] == 0)
        assert np.all(core.last_seen[b, m, core.position[b, m]] == core.user_state[b, core.position[b, m]])


def test_advance_is_step_without_the_copies():
    """``advance`` + ``last_*`` (the PettingZoo env's per-slot path) equals ``step`` on a twin core."""
    world = make_world("ring", 5, 2, [0.1, 0.3, 0.2, 0.5, 0.05], [0.9, 0.7, 0.8, 0.6, 0.95], n_uavs=2)
    a, b = (BatchedCore(world, 16, np.random.default_rng(4)) for _ in range(2))
    rng = np.random.default_rng(0)
    total = 0.0
    for _ in range(60):
        mask = a.action_mask()
        acts = np.array([[rng.choice(np.flatnonzero(mask[i, m])) for m in range(2)] for i in range(16)])
        res = a.step(acts)
        b.advance(acts)
        assert np.array_equal(res.uav_reward, b.last_uav_reward)
        assert np.array_equal(res.user_service, b.last_user_service)
        total += float(res.uav_reward.sum())
    assert np.array_equal(a.user_state, b.user_state) and np.array_equal(a.k_since_seen, b.k_since_seen)
    assert total > 0  # the UAVs served someone: the comparison saw non-zero rewards
    with pytest.raises(ValueError, match="outside its action mask"):
        b.advance(np.full((16, 2), 99))


def test_advance_from_the_action_buffer_and_after_a_state_array_is_replaced():
    """``advance()`` (no argument) steps with :attr:`action_buffer`, and a state array assigned anew is the
    one the next slot advances (the cached kernel arguments follow the assignment)."""
    world = make_world("ring", 4, 2, [0.1, 0.3, 0.2, 0.5], [0.9, 0.7, 0.8, 0.6])
    a, b = (BatchedCore(world, 8, np.random.default_rng(7)) for _ in range(2))
    rng = np.random.default_rng(1)
    for t in range(40):
        mask = a.action_mask()
        acts = np.array([[rng.choice(np.flatnonzero(mask[i, 0]))] for i in range(8)])
        a.advance(acts)
        b.action_buffer[:] = acts
        b.advance()
        if t == 20:  # replace every state array of b by a copy: the old arrays must stop changing
            old = b.remaining
            for name in ("user_state", "position", "origin", "remaining", "edge_slots", "last_seen", "k_since_seen",
                         "covered", "slot", "stream"):
                setattr(b, name, getattr(b, name).copy())
            frozen = old.copy()
        assert np.array_equal(a.last_uav_reward, b.last_uav_reward)
        for name in ("user_state", "position", "remaining", "k_since_seen", "slot"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert np.array_equal(old, frozen)  # the replaced array was left alone after the replacement
    assert not np.array_equal(b.slot, 0)


def test_transition_kernels_compiled_in_one_process_are_loaded_from_disk_in_the_next(tmp_path):
    """The per-(N, M) kernels close over numba dispatchers; with their fixed ids (core.stable_id) a new
    process loads them from the disk cache instead of compiling again (without: a miss and new cache files
    in every process)."""
    import os
    import subprocess
    import sys

    script = (
        "import numpy as np\n"
        "from cw_marl.core import BatchedCore\n"
        "from cw_marl.model import make_world\n"
        "core = BatchedCore(make_world('ring', 7, 2, [0.2] * 7, [0.8] * 7), 4, np.random.default_rng(0))\n"
        "core.step_decision(core.position.copy())\n"
        "k = core._kernels.decision\n"
        "print(sum(k.stats.cache_hits.values()), sum(k.stats.cache_misses.values()))\n"
    )
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    runs = [subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
            .stdout.split() for _ in range(2)]
    assert runs[0] == ["0", "1"]  # the first process compiles and writes the cache
    assert runs[1] == ["1", "0"]  # the next one loads it
