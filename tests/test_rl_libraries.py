"""Libraries nobody here wrote train on the envs: Stable-Baselines3 (PPO, DQN), sb3-contrib (MaskablePPO) on
the gymnasium view, SuperSuit vector envs of a UAV fleet (the ``[rl]`` extra; skipped without it)."""

import numpy as np
import pytest
import torch

sb3 = pytest.importorskip("stable_baselines3", reason="the [rl] extra is not installed: pip install -e '.[rl]'")
sb3_contrib = pytest.importorskip("sb3_contrib", reason="the [rl] extra is not installed: pip install -e '.[rl]'")
ss = pytest.importorskip("supersuit", reason="the [rl] extra is not installed: pip install -e '.[rl]'")

from stable_baselines3.common.env_checker import check_env  # noqa: E402
from stable_baselines3.common.evaluation import evaluate_policy  # noqa: E402

from cw_marl import ChaseOrWaitEnv  # noqa: E402
from cw_marl.envs.gym_env import ChaseOrWaitGymEnv  # noqa: E402

WORLD = dict(topology="ring", n_users=5, p=[0.1, 0.3, 0.2, 0.05, 0.25], q=0.8, obs_mode="memory", max_slots=100)
SMALL = dict(net_arch=[32, 32])
#: a world where waiting at the start is poor: user 0 is rarely active (stationary activity 0.02 / 0.72),
#: its neighbours often (0.5 / 0.6), one slot away; a learner that does not learn to leave stays near
#: always-stay's return
COLD_START = dict(topology="ring", n_users=3, travel_slots=1, p=[0.02, 0.5, 0.5], q=[0.3, 0.9, 0.9],
                  obs_mode="memory", max_slots=100)


def _return_of(env, act, episodes: int = 5) -> float:
    """The mean undiscounted episode return of ``act(obs) -> action`` (what ``evaluate_policy`` reports)."""
    total = 0.0
    for e in range(episodes):
        obs, _ = env.reset(seed=100 + e)
        done = False
        while not done:
            obs, r, term, trunc, _ = env.step(act(obs))
            total += float(r)
            done = term or trunc
    return total / episodes


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny networks: more threads only contend on the shared cores
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("view", ["neighbour", "target"])
def test_sb3_env_checker(view):
    check_env(ChaseOrWaitGymEnv(**WORLD, action_space=view))


@pytest.mark.slow
def test_sb3_ppo_learns_on_the_default_view():
    """The default view never refuses an action: PPO samples Discrete(1 + max_degree) freely (it crashed at
    slot 0 on the target view). It learns: a short run leaves the cold start user, beating always-stay."""
    env = ChaseOrWaitGymEnv(**COLD_START)
    model = sb3.PPO("MultiInputPolicy", env, n_steps=256, batch_size=64, n_epochs=4, seed=0, device="cpu",
                    policy_kwargs=SMALL)
    model.learn(4096)
    assert model.num_timesteps >= 4096
    mean, _ = evaluate_policy(model, env, n_eval_episodes=5)
    stay = _return_of(env, lambda obs: 0)  # action 0 = stay
    assert mean > 1.2 * stay, (mean, stay)


@pytest.mark.slow
def test_sb3_dqn_learns_on_the_default_view():
    """DQN's epsilon-greedy draws ``action_space.sample()`` (it crashed at slot 101 on the target view)."""
    env = ChaseOrWaitGymEnv(**WORLD)
    model = sb3.DQN("MultiInputPolicy", env, learning_starts=500, buffer_size=5000, train_freq=8, seed=0,
                    device="cpu", policy_kwargs=SMALL)
    model.learn(2500)
    assert model.num_timesteps >= 2500 and model.replay_buffer.size() >= 2000
    # and it learns: a short run on the cold-start world beats always-stay
    env = ChaseOrWaitGymEnv(**COLD_START)
    model = sb3.DQN("MultiInputPolicy", env, learning_starts=500, buffer_size=10_000, train_freq=4,
                    exploration_fraction=0.3, seed=0, device="cpu", policy_kwargs=SMALL)
    model.learn(6000)
    mean, _ = evaluate_policy(model, env, n_eval_episodes=5)
    assert mean > 2 * _return_of(env, lambda obs: 0), mean


@pytest.mark.slow
@pytest.mark.parametrize("view", ["neighbour", "target"])
def test_maskable_ppo_learns_and_acts_inside_the_mask(view):
    """``action_masks()`` feeds sb3-contrib's MaskablePPO; in the target view it is what keeps it legal."""
    from sb3_contrib.common.maskable.utils import get_action_masks

    env = ChaseOrWaitGymEnv(**WORLD, action_space=view)
    model = sb3_contrib.MaskablePPO("MultiInputPolicy", env, n_steps=256, batch_size=64, n_epochs=2, seed=0,
                                    device="cpu", policy_kwargs=SMALL)
    model.learn(2048)
    assert model.num_timesteps >= 2048
    obs, _ = env.reset(seed=3)
    for _ in range(200):
        masks = get_action_masks(env)
        action, _ = model.predict(obs, action_masks=masks, deterministic=False)
        assert masks[int(action)]
        obs, _, term, trunc, _ = env.step(action)
        if term or trunc:
            obs, _ = env.reset()


def _fleet(**kw):
    return ChaseOrWaitEnv(topology="ring", n_users=6, n_uavs=2, obs_mode="memory", max_slots=50,
                          passive_users=False, **kw)


def test_supersuit_refuses_passive_users_and_vectorises_the_uav_only_fleet():
    with pytest.raises(AssertionError, match="observation spaces not consistent"):
        ss.pettingzoo_env_to_vec_env_v1(ChaseOrWaitEnv(topology="ring", n_users=6, n_uavs=2))
    vec = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(_fleet()), 3, num_cpus=0, base_class="gymnasium")
    assert vec.num_envs == 6  # 3 copies x 2 UAVs
    obs, _ = vec.reset(seed=0)
    assert obs["observation"].shape == (6, 4 * 6 + 3) and obs["action_mask"].shape == (6, 3)
    total = 0.0
    for t in range(120):  # across two automatic resets (max_slots = 50)
        obs, rew, term, trunc, _ = vec.step(np.full(6, t % 3))
        total += float(rew.sum())
        assert rew.shape == (6,) and not term.any()
    assert total > 0


def test_supersuit_subprocess_vector_env_pickles_the_env():
    """``num_cpus > 0`` runs the copies in worker processes: the env goes there by pickle (EzPickle)."""
    vec = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(_fleet()), 2, num_cpus=2, base_class="gymnasium")
    try:
        obs, _ = vec.reset(seed=1)
        for _ in range(60):
            obs, rew, term, trunc, _ = vec.step(np.zeros(4, dtype=np.int64))
        assert obs["observation"].shape == (4, 27) and trunc.shape == (4,)
    finally:
        vec.close()


@pytest.mark.slow
def test_sb3_ppo_trains_a_fleet_through_supersuit():
    """Parameter sharing over the fleet's UAVs: SuperSuit's SB3 vector env, PPO learns a few thousand steps."""
    vec = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(_fleet()), 2, num_cpus=0,
                                base_class="stable_baselines3")
    torch.manual_seed(0)  # no seed= : SB3 would call vec.seed(), which SuperSuit 3.11's wrapper lacks
    model = sb3.PPO("MultiInputPolicy", vec, n_steps=128, batch_size=128, n_epochs=2, device="cpu",
                    policy_kwargs=SMALL)
    model.learn(2048)
    assert model.num_timesteps >= 2048
