"""Adapters: PettingZoo, torchrl and gymnasium views of the one core."""

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test, parallel_seed_test
from torchrl.envs.utils import check_env_specs

from cw_marl import ChaseOrWaitEnv
from cw_marl.envs.gym_env import ChaseOrWaitGymEnv
from cw_marl.envs.torchrl_env import ChaseOrWaitTorchEnv

CONFIGS = {
    "two_user": dict(topology="two_user"),
    "line5": dict(topology="line", n_users=5),
    "ring8": dict(topology="ring", n_users=8),
    "ring6_2uav": dict(topology="ring", n_users=6, n_uavs=2),
}


@pytest.mark.parametrize("obs_mode", ["local", "memory"])
@pytest.mark.parametrize("name", list(CONFIGS))
def test_pettingzoo_api_and_seed_tests(name, obs_mode):
    kw = dict(CONFIGS[name], obs_mode=obs_mode, max_slots=60)
    parallel_api_test(ChaseOrWaitEnv(**kw), num_cycles=200)
    parallel_seed_test(lambda: ChaseOrWaitEnv(**kw), num_cycles=200)


@pytest.mark.parametrize("obs_mode", ["local", "memory"])
@pytest.mark.parametrize("name", list(CONFIGS))
def test_every_observation_lies_in_its_space(name, obs_mode):
    env = ChaseOrWaitEnv(**CONFIGS[name], obs_mode=obs_mode, max_slots=80, travel_slots=3)
    rng = np.random.default_rng(0)
    for episode in range(3):
        obs, _ = env.reset(seed=episode)
        while env.agents:
            for agent in env.agents:
                assert env.observation_space(agent).contains(obs[agent]), (agent, obs[agent])
            actions = {a: env.action_space(a).sample(obs[a]["action_mask"]) if a.startswith("uav")
                       else 0 for a in env.agents}
            if rng.random() < 0.5:  # passive users may be left out
                actions = {a: v for a, v in actions.items() if a.startswith("uav")}
            obs, *_ = env.step(actions)


def test_passive_users_observe_themselves_and_are_rewarded_for_service():
    env = ChaseOrWaitEnv(topology="ring", n_users=4, max_slots=200)
    obs, _ = env.reset(seed=3)
    total_uav = total_users = 0.0
    while env.agents:
        state = env.core.user_state[0].copy()
        for j in range(4):
            assert obs[f"user_{j}"][0] == state[j]
        obs, rew, *_ = env.step({"uav_0": 0})
        total_uav += rew["uav_0"]
        total_users += sum(rew[f"user_{j}"] for j in range(4))
        assert rew["user_0"] == rew["uav_0"] and rew["user_1"] == 0.0
    assert total_uav == total_users > 0


def test_pettingzoo_and_batched_env_give_identical_trajectories():
    kw = dict(topology="ring", n_users=6, travel_slots=2, p=[0.1, 0.2, 0.3, 0.1, 0.2, 0.3], q=0.8,
              obs_mode="memory", max_slots=150)
    pz = ChaseOrWaitEnv(**kw)
    tr = ChaseOrWaitTorchEnv(batch_size=1, seed=11, **kw)
    obs, _ = pz.reset(seed=11)
    td = tr.reset()
    rng = np.random.default_rng(0)
    for _ in range(150):
        np.testing.assert_array_equal(obs["uav_0"]["observation"], td["uav", "observation"][0, 0].numpy())
        np.testing.assert_array_equal(obs["uav_0"]["action_mask"].astype(bool), td["uav", "action_mask"][0, 0].numpy())
        a = int(rng.choice(np.flatnonzero(obs["uav_0"]["action_mask"])))
        obs, rew, *_ = pz.step({"uav_0": a})
        td["uav", "action"] = torch.tensor([[a]])
        td = tr.step(td)
        assert rew["uav_0"] == td["next", "uav", "reward"][0, 0, 0].item()
        td = td["next"]
    assert td["truncated"].all() and not pz.agents


def test_pettingzoo_bad_input():
    env = ChaseOrWaitEnv(topology="ring", n_users=5)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="outside its action mask"):
        env.step({"uav_0": 2})
    with pytest.raises(ValueError, match="no entry for uav_0"):
        env.step({})
    with pytest.raises(ValueError, match="unknown agent"):
        env.step({"uav_0": 0, "uav_9": 0})
    with pytest.raises(ValueError, match="passive agent user_1 must be 0"):
        env.step({"uav_0": 0, "user_1": 1})
    with pytest.raises(ValueError, match="agent must be one of"):
        env.observation_space("uav_7")
    with pytest.raises(ValueError, match="render_mode"):
        ChaseOrWaitEnv(render_mode="rgb_array")
    short = ChaseOrWaitEnv(topology="two_user", max_slots=2)
    short.reset(seed=0)
    short.step({"uav_0": 0})
    short.step({"uav_0": 0})
    with pytest.raises(ValueError, match="finished episode"):
        short.step({"uav_0": 0})


def test_torchrl_specs_and_partial_reset():
    env = ChaseOrWaitTorchEnv(batch_size=16, seed=0, topology="ring", n_users=6, n_uavs=2, obs_mode="memory",
                              max_slots=25)
    check_env_specs(env)
    td = env.rollout(60, break_when_any_done=False)
    assert td.batch_size == torch.Size([16, 60])
    assert td["next", "uav", "reward"].shape == (16, 60, 2, 1)
    assert td["next", "truncated"].sum() == 16 * 2  # slots 25 and 50
    with pytest.raises(ValueError, match="outside its action mask"):
        env.reset()
        bad = env.reset()
        bad["uav", "action"] = torch.full((16, 2), 3)  # user 3 is no neighbour of 0 or 1... for uav_0
        env.step(bad)


def test_torchrl_env_check_two_user():
    check_env_specs(ChaseOrWaitTorchEnv(batch_size=4, seed=1, topology="two_user", max_slots=10))


def test_gymnasium_view():
    check_env(ChaseOrWaitGymEnv(topology="ring", n_users=5), skip_render_check=True)
    env = ChaseOrWaitGymEnv(topology="line", n_users=3, max_slots=5)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"observation", "action_mask"}
    with pytest.raises(ValueError, match="n_uavs must be 1"):
        ChaseOrWaitGymEnv(n_uavs=2)


def test_render_ansi():
    env = ChaseOrWaitEnv(topology="ring", n_users=4, render_mode="ansi")
    env.reset(seed=0)
    env.step({"uav_0": 1})
    assert "uav_0 0->1" in env.render()


def test_decision_level_env_specs_and_slots():
    env = ChaseOrWaitTorchEnv(batch_size=8, seed=0, decision_level=True, topology="ring", n_users=5,
                              travel_slots=3, max_slots=40)
    check_env_specs(env)
    td = env.rollout(30, break_when_any_done=False)
    slots = td["next", "slots"]
    moved = td["uav", "action"] != td["uav", "observation"][..., :5].argmax(-1)
    assert torch.all(slots[moved[..., 0]] == 3) and torch.all(slots[~moved[..., 0]] == 1)
    with pytest.raises(ValueError, match="n_uavs = 1"):
        ChaseOrWaitTorchEnv(batch_size=2, decision_level=True, n_uavs=2, topology="ring", n_users=4)


def test_slot_level_and_decision_level_views_give_the_same_returns():
    """A copy's users depend only on its seed and slot count, so a deterministic policy sees the same
    trajectory in both views: per-episode discounted returns agree to float precision."""
    from cw_marl.core import BatchedCore
    from cw_marl.model import make_world
    from cw_marl.policies.baselines import RoundRobin

    world = make_world("ring", 5, [1, 2, 3, 2, 1], [0.1, 0.3, 0.2, 0.05, 0.25], 0.8)
    gamma, T = 0.9, 120
    policy = RoundRobin(k_th=2)
    slot_core = BatchedCore(world, 64, np.random.default_rng(9))
    dec_core = BatchedCore(world, 64, np.random.default_rng(9))
    slot_ret = np.zeros(64)
    for t in range(T):
        slot_ret += gamma**t * slot_core.step(policy.act(slot_core)).uav_reward[:, 0]
    dec_ret = np.zeros(64)
    elapsed = np.zeros(64, dtype=np.int64)
    while elapsed.min() < T:
        r, slots = dec_core.step_decision(policy.act(dec_core))
        dec_ret += np.where(elapsed < T, gamma**elapsed * r, 0.0)
        elapsed += slots
    np.testing.assert_allclose(slot_ret, dec_ret, rtol=1e-6, atol=1e-6)
