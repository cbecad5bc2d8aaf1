"""Adapters: PettingZoo, torchrl and gymnasium views of the one core."""

import gc
import pickle
import weakref

import numpy as np
import pytest
import torch
from gymnasium.utils import seeding
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test, parallel_seed_test
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.utils import check_env_specs

from cw_marl import ChaseOrWaitEnv
from cw_marl.envs.gym_env import ChaseOrWaitGymEnv
from cw_marl.envs.torchrl_env import ChaseOrWaitTorchEnv

CONFIGS = {
    "two_user": dict(topology="two_user"),
    "line5": dict(topology="line", n_users=5),
    "ring8": dict(topology="ring", n_users=8),
    "ring6_2uav": dict(topology="ring", n_users=6, n_uavs=2),
    "ring7_3uav": dict(topology="ring", n_users=7, n_uavs=3),
}
VIEWS = [("neighbour", True), ("neighbour", False), ("target", True), ("target", False)]


@pytest.mark.parametrize("obs_mode", ["local", "memory"])
@pytest.mark.parametrize("name", list(CONFIGS))
def test_pettingzoo_api_and_seed_tests(name, obs_mode):
    kw = dict(CONFIGS[name], obs_mode=obs_mode, max_slots=60)
    parallel_api_test(ChaseOrWaitEnv(**kw), num_cycles=200)
    parallel_seed_test(lambda: ChaseOrWaitEnv(**kw), num_cycles=200)


@pytest.mark.parametrize("view,passive", VIEWS)
@pytest.mark.parametrize("name", ["line5", "ring6_2uav", "ring7_3uav"])
def test_pettingzoo_api_and_seed_tests_every_view_and_agent_mode(name, view, passive):
    kw = dict(CONFIGS[name], max_slots=60, action_space=view, passive_users=passive)
    parallel_api_test(ChaseOrWaitEnv(**kw), num_cycles=150)
    parallel_seed_test(lambda: ChaseOrWaitEnv(**kw), num_cycles=150)


@pytest.mark.parametrize("view,passive", VIEWS)
@pytest.mark.parametrize("obs_mode", ["local", "memory"])
@pytest.mark.parametrize("name", list(CONFIGS))
def test_every_observation_lies_in_its_space(name, obs_mode, view, passive):
    env = ChaseOrWaitEnv(**CONFIGS[name], obs_mode=obs_mode, max_slots=80, travel_slots=3, action_space=view,
                         passive_users=passive)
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


def test_passive_users_rewards_are_the_cores_service_in_a_fleet():
    """Two UAVs, often over one user (eq. 6: served once): each user's reward is the core's user_service."""
    env = ChaseOrWaitEnv(topology="ring", n_users=4, n_uavs=2, max_slots=300, q=0.9)
    obs, _ = env.reset(seed=1)
    rng = np.random.default_rng(2)
    served = 0.0
    while env.agents:
        actions = {a: int(rng.choice(np.flatnonzero(obs[a]["action_mask"]))) for a in ("uav_0", "uav_1")}
        obs, rew, *_ = env.step(actions)
        service = env.last_user_service
        assert [rew[f"user_{j}"] for j in range(4)] == service.tolist()
        assert rew["uav_0"] + rew["uav_1"] == float(service.sum())
        served += float(service.sum())
    assert served > 0


def test_pettingzoo_and_batched_env_give_identical_trajectories():
    kw = dict(topology="ring", n_users=6, travel_slots=2, p=[0.1, 0.2, 0.3, 0.1, 0.2, 0.3], q=0.8,
              obs_mode="memory", max_slots=150)
    pz = ChaseOrWaitEnv(**kw, action_space="target")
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
    env = ChaseOrWaitEnv(topology="ring", n_users=5, action_space="target")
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
        ChaseOrWaitEnv(render_mode="video")
    with pytest.raises(ValueError, match="action_space must be 'neighbour' or 'target'"):
        ChaseOrWaitEnv(action_space="users")
    with pytest.raises(ValueError, match="passive_users must be True or False"):
        ChaseOrWaitEnv(passive_users="no")
    nb = ChaseOrWaitEnv(topology="ring", n_users=5)
    nb.reset(seed=0)
    with pytest.raises(ValueError, match=r"action of uav_0 must be an integer in \[0, 2\]"):
        nb.step({"uav_0": 3})
    with pytest.raises(ValueError, match=r"action of uav_0 must be an integer in \[0, 2\]"):
        nb.step({"uav_0": "left"})
    uavs_only = ChaseOrWaitEnv(topology="ring", n_users=5, passive_users=False)
    uavs_only.reset(seed=0)
    with pytest.raises(ValueError, match="unknown agent 'user_1'"):
        uavs_only.step({"uav_0": 0, "user_1": 0})
    with pytest.raises(ValueError, match="agent must be one of"):
        uavs_only.observation_space("user_0")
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


@pytest.mark.parametrize("view", ["neighbour", "target"])
def test_gymnasium_view(view):
    check_env(ChaseOrWaitGymEnv(topology="ring", n_users=5, action_space=view), skip_render_check=True)
    env = ChaseOrWaitGymEnv(topology="line", n_users=4, max_slots=5, action_space=view)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"observation", "action_mask"}
    assert env.action_space.n == (3 if view == "neighbour" else 4)  # stay, left, right / every user
    while True:
        np.testing.assert_array_equal(env.action_masks(), obs["action_mask"].astype(bool))
        legal = np.flatnonzero(env.action_masks())
        obs, r, term, trunc, info = env.step(np.array(legal[-1]))
        assert len(info["user_service"]) == 4 and sum(info["user_service"]) == r
        if term or trunc:
            break
    copy = pickle.loads(pickle.dumps(env))
    assert copy.world.env_kwargs() == env.world.env_kwargs() and copy.action_space == env.action_space
    with pytest.raises(ValueError, match="n_uavs must be 1"):
        ChaseOrWaitGymEnv(n_uavs=2)
    with pytest.raises(ValueError, match="passive_users is not an option"):
        ChaseOrWaitGymEnv(passive_users=False)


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


# ------------------------------------------------------------------ the neighbour view and the agent modes
def test_default_view_is_neighbour_and_metadata_follows_pettingzoo():
    env = ChaseOrWaitEnv(topology="line", n_users=4)
    assert env.metadata["name"] == "chase_or_wait_v1" and env.metadata["render_fps"] > 0
    assert env.action_space("uav_0").n == 3  # 1 + max_degree of a line
    assert env.observation_space("uav_0")["action_mask"].shape == (3,)
    assert env.possible_agents == ["uav_0", "user_0", "user_1", "user_2", "user_3"]
    assert ChaseOrWaitEnv(topology="line", n_users=4, action_space="target").action_space("uav_0").n == 4
    assert ChaseOrWaitEnv(topology="line", n_users=4, n_uavs=2, passive_users=False).possible_agents == \
        ["uav_0", "uav_1"]


def test_neighbour_view_stay_neighbours_padding_and_flight():
    """Line 0 - 1 - 2 - 3 with 3 slots per edge: at an end user index 2 is padding (stay); in flight every
    index continues; indices name the neighbours in increasing order."""
    env = ChaseOrWaitEnv(topology="line", n_users=4, travel_slots=3, passive_users=False)
    obs, _ = env.reset(seed=0)
    c = env.core
    assert c.position[0, 0] == 0 and obs["uav_0"]["action_mask"].tolist() == [1, 1, 0]
    env.step({"uav_0": 2})  # padding: stays over user 0
    assert c.position[0, 0] == 0 and c.remaining[0, 0] == 0
    obs, *_ = env.step({"uav_0": 1})  # the only neighbour of user 0: user 1, 3 slots
    assert c.position[0, 0] == 1 and c.remaining[0, 0] == 2
    assert obs["uav_0"]["action_mask"].tolist() == [1, 0, 0]  # in flight: one distinct action
    for a in (2, 1):  # any index continues
        env.step({"uav_0": a})
    assert c.position[0, 0] == 1 and c.remaining[0, 0] == 0
    assert env.to_target("uav_0", 1) == 0 and env.to_target("uav_0", 2) == 2 and env.to_target("uav_0", 0) == 1
    env.step({"uav_0": 2})  # user 1's neighbours are 0 and 2: index 2 is user 2
    assert c.position[0, 0] == 2 and c.origin[0, 0] == 1


def test_neighbour_view_runs_the_solvers_action_indices_and_reaches_the_exact_optimum():
    """The exact solver's policy table is in action indices (0 = stay, i = i-th neighbour): fed as is to the
    neighbour view (in flight too: any index continues), every episode repeats the optimal policy's episode
    on the core, and the mean return matches the solver's value within its CI (the oracle)."""
    from cw_marl.core import BatchedCore
    from cw_marl.policies.optimal import TablePolicy
    from cw_marl.solvers.value_iteration import solve

    kw = dict(topology="ring", n_users=3, travel_slots=2, p=[0.1, 0.3, 0.2], q=[0.9, 0.7, 0.8], max_slots=90)
    env = ChaseOrWaitEnv(**kw, passive_users=False)
    sol = solve(env.world, 0.9, 10, tolerance=1e-8)
    table_policy = TablePolicy(sol)
    c = env.core
    returns = []
    for seed in range(300):
        env.reset(seed=seed)
        core = BatchedCore(env.world, 1)
        core.rng = seeding.np_random(seed)[0]
        core.reset()
        ret = ref = 0.0
        for t in range(90):
            pos = c.position[:, 0]
            flat = sol.state_of(pos, c.covered[:, 0], c.last_seen[:, 0], c.k_since_seen[:, 0])
            index = int(sol.policy[pos, flat, np.maximum(c.covered[:, 0], 0)][0])
            _, rew, *_ = env.step({"uav_0": index})
            ret += 0.9**t * rew["uav_0"]
            ref += 0.9**t * float(core.step(table_policy.act(core)).uav_reward[0, 0])
        assert ret == pytest.approx(ref, abs=1e-9)
        returns.append(ret)
    se = np.std(returns, ddof=1) / np.sqrt(len(returns))
    assert abs(np.mean(returns) - sol.value_stationary()) < 4 * se + 1e-3


def test_neighbour_view_gives_the_target_views_trajectory():
    """Random distinct actions in the neighbour view, translated with ``to_target`` and played in the target
    view from the same seed: identical observations (but the mask) and rewards."""
    kw = dict(topology="line", n_users=5, travel_slots=[1, 2, 3, 1], obs_mode="memory", max_slots=120)
    nb, tg = ChaseOrWaitEnv(**kw), ChaseOrWaitEnv(**kw, action_space="target")
    o_nb, _ = nb.reset(seed=5)
    o_tg, _ = tg.reset(seed=5)
    rng = np.random.default_rng(1)
    while nb.agents:
        np.testing.assert_array_equal(o_nb["uav_0"]["observation"], o_tg["uav_0"]["observation"])
        a = int(rng.integers(nb.action_space("uav_0").n))
        target = nb.to_target("uav_0", a)
        assert o_tg["uav_0"]["action_mask"][target] == 1
        o_nb, r_nb, *_ = nb.step({"uav_0": a})
        o_tg, r_tg, *_ = tg.step({"uav_0": target})
        assert r_nb == r_tg
    assert not tg.agents


def test_uav_only_agents():
    env = ChaseOrWaitEnv(topology="ring", n_users=6, n_uavs=2, passive_users=False, max_slots=30)
    obs, infos = env.reset(seed=0)
    assert set(obs) == set(infos) == {"uav_0", "uav_1"} == set(env.agents)
    total_service = 0.0
    while env.agents:
        obs, rew, term, trunc, infos = env.step({"uav_0": 0, "uav_1": 1})
        assert set(obs) == set(rew) == set(term) == set(trunc) == {"uav_0", "uav_1"}
        assert float(env.last_user_service.sum()) == rew["uav_0"] + rew["uav_1"]
        total_service += float(env.last_user_service.sum())
    assert total_service > 0


def test_pickle_round_trip_keeps_the_config_and_the_spaces_follow_the_new_env():
    env = ChaseOrWaitEnv(topology="ring", n_users=5, travel_slots=3, obs_mode="memory", action_space="target",
                         max_slots=40)
    env.reset(seed=0)
    env.step({"uav_0": 1})
    copy = pickle.loads(pickle.dumps(env))
    assert copy.world.env_kwargs() == env.world.env_kwargs() and copy.action_view == "target"
    assert copy.metadata == env.metadata
    copy.reset(seed=2)
    copy.step({"uav_0": 4})  # into a flight toward user 4: the only legal target is 4
    space = copy.action_space("uav_0")
    assert {int(space.sample()) for _ in range(20)} == {4}
    assert copy.action_space("uav_0") is space and copy.observation_space("user_0") is copy.observation_space("user_0")


def test_spaces_are_cached_per_instance_not_on_the_class():
    """``functools.cache`` on a method keeps every env alive; per-instance caches let it be collected."""
    env = ChaseOrWaitEnv(topology="ring", n_users=4, action_space="target")
    env.reset(seed=0)
    assert env.action_space("uav_0") is env.action_space("uav_0")
    env.action_space("uav_0").sample()
    ref = weakref.ref(env)
    del env
    gc.collect()
    assert ref() is None


@pytest.mark.parametrize("passive", [True, False])
def test_torchrl_pettingzoo_wrapper(passive):
    env = PettingZooWrapper(ChaseOrWaitEnv(topology="ring", n_users=5, n_uavs=2, max_slots=20,
                                           passive_users=passive), seed=0)
    check_env_specs(env)
    td = env.rollout(25, break_when_any_done=False)
    assert td["uav", "observation", "observation"].shape[:2] == (25, 2)


@pytest.mark.parametrize("name", ["ring8", "ring6_2uav"])
def test_local_observation_table_and_the_kernel_fallback_agree(name, monkeypatch):
    """The env's precomputed "local" observation rows (a table built from the core's kernel) and the
    per-slot kernel call it falls back to for very long edges give the same episode, dict for dict."""
    from cw_marl.envs import pettingzoo_env

    def episode():
        env = ChaseOrWaitEnv(**CONFIGS[name], max_slots=60)
        obs, _ = env.reset(seed=7)
        rng = np.random.default_rng(0)
        out = [obs]
        while env.agents:
            acts = {a: int(rng.choice(np.flatnonzero(obs[a]["action_mask"]))) for a in env.agents
                    if a.startswith("uav")}
            obs, rew, term, trunc, info = env.step(acts)
            out.append((obs, rew, term, trunc))
        return out

    table = episode()
    monkeypatch.setattr(pettingzoo_env, "_LOCAL_TABLE_ENTRIES", 0)
    kernel = episode()
    assert len(table) == len(kernel)
    for a, b in zip(table, kernel, strict=True):
        a, b = (a, b) if isinstance(a, tuple) else ((a,), (b,))
        for da, db in zip(a, b, strict=True):
            assert list(da) == list(db)
            for k in da:
                va, vb = da[k], db[k]
                if isinstance(va, dict):
                    assert va.keys() == vb.keys() and all(np.array_equal(va[f], vb[f]) for f in va)
                else:
                    assert np.array_equal(va, vb)


# ------------------------------------------------------------------------------ exploring starts
@pytest.mark.parametrize("share", [False, True])
def test_reset_at_given_positions_knows_only_the_covered_users(share):
    """core.reset(position=...) puts each copy's UAVs over the given users; each UAV (every UAV, with a
    shared memory) knows exactly the covered users' first states, and the users' draws are those of the
    standard start (the same generator, whatever the positions)."""
    from cw_marl.core import NEVER, BatchedCore
    from cw_marl.model.config import make_world

    world = make_world("ring", 7, 2, n_uavs=2, share_observations=share)
    standard = BatchedCore(world, 5, np.random.default_rng(4))
    moved = BatchedCore(world, 5, np.random.default_rng(4))
    position = np.array([[3, 6], [0, 0], [1, 5], [6, 2], [4, 4]])
    standard.reset()
    moved.reset(position=position)
    np.testing.assert_array_equal(moved.user_state, standard.user_state)
    np.testing.assert_array_equal(moved.position, position)
    np.testing.assert_array_equal(moved.origin, position)
    for b in range(5):
        covered = set(position[b].tolist())
        for m in range(2):
            known = {u for u in range(7) if moved.k_since_seen[b, m, u] != NEVER}
            assert known == (covered if share else {int(position[b, m])})
            for u in known:
                assert moved.k_since_seen[b, m, u] == 0
                assert moved.last_seen[b, m, u] == moved.user_state[b, u]
        assert moved.covered[b].tolist() == moved.user_state[b, position[b]].tolist()
    with pytest.raises(ValueError, match="position must be users 0..6"):
        moved.reset(position=np.full((5, 2), 7))


def test_torchrl_random_start_draws_every_user_and_leaves_the_chains_alone():
    kw = dict(topology="line", n_users=6, travel_slots=1, decision_level=True)
    never = ChaseOrWaitTorchEnv(batch_size=400, seed=2, random_start=0.0, **kw)
    always = ChaseOrWaitTorchEnv(batch_size=400, seed=2, random_start=1.0, **kw)
    half = ChaseOrWaitTorchEnv(batch_size=400, seed=2, random_start=0.5, **kw)
    for env in (never, always, half):
        env.reset()
    assert (never.core.position == 0).all()
    counts = np.bincount(always.core.position.ravel(), minlength=6)
    assert counts.min() > 400 / 6 / 2  # uniform over the 6 users: about 67 each
    off_start = (half.core.position != 0).mean()
    assert 0.3 < off_start < 0.55  # P(moved) x P(drawn user != 0) = 0.5 x 5/6 ~ 0.42
    np.testing.assert_array_equal(always.core.user_state, never.core.user_state)
    check_env_specs(always)
    for bad in (-0.1, 1.5, True, "0.5"):
        with pytest.raises(ValueError, match="random_start must be a probability in"):
            ChaseOrWaitTorchEnv(batch_size=4, random_start=bad, **kw)
