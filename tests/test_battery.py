"""A battery and a finite mission in the one core: never stranded, the recharge's rules, the adapters' views."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cw_marl.core import BatchedCore, ObservationLayout
from cw_marl.envs.pettingzoo_env import ChaseOrWaitEnv
from cw_marl.model.config import make_world
from cw_marl.model.topology import shortest_travel
from cw_marl.model.validation import ConfigError

TOPOLOGIES = [dict(topology="ring", n_users=5, travel_slots=[1, 2, 3, 1, 2]), dict(topology="line", n_users=4),
              dict(topology="grid", grid="2x3"), dict(topology="geometric", n_users=7, graph_seed=3),
              dict(topology="complete", n_users=4, travel_slots=3)]


@settings(max_examples=30, deadline=None)
@given(topo=st.sampled_from(TOPOLOGIES), slack=st.integers(0, 12), base_pick=st.integers(0, 100),
       recharge=st.integers(1, 6), n_uavs=st.integers(1, 2), seed=st.integers(0, 2**31))
def test_random_legal_actions_never_strand_a_uav(topo, slack, base_pick, recharge, n_uavs, seed):
    """Property: under any legal actions the battery never falls below the slots back to the base."""
    probe = make_world(**topo)
    base = base_pick % probe.n_users
    to_base = shortest_travel(probe.topology.travel)[:, base]
    trip = int(to_base[make_world(**topo, n_uavs=n_uavs).start_positions()].max())
    world = make_world(**topo, n_uavs=n_uavs, battery_slots=max(1, 2 * trip) + slack, base=base,
                       recharge_slots=recharge)
    core = BatchedCore(world, 16, np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 1)
    for _ in range(120):
        mask = core.action_mask()
        assert mask.shape == (16, n_uavs, world.n_users + 1)
        assert (mask.sum(axis=-1) >= 1).all()  # never stuck: a legal action always exists
        actions = np.array([[rng.choice(np.flatnonzero(mask[b, m])) for m in range(n_uavs)] for b in range(16)])
        core.step(actions)
        flying = (core.remaining > 0) & (core.charging == 0)
        need = to_base[core.position] + np.where(flying, core.remaining, 0)
        assert (core.battery >= 0).all()
        assert (core.battery >= need).all()
        assert (core.battery <= world.battery_slots).all()


def test_stranding_moves_are_refused_with_the_mask_in_the_message():
    world = make_world("line", n_users=4, travel_slots=2, battery_slots=8)
    core = BatchedCore(world, 1, np.random.default_rng(0))
    core.step([[1]])
    core.step([[1]])  # over user 1 with 6 left
    core.step([[2]])
    core.step([[2]])  # over user 2 with 4 left: exactly the trip back
    assert (core.position[0, 0], core.battery[0, 0]) == (2, 4)
    assert core.action_mask()[0, 0].tolist() == [0, 1, 0, 0, 0]  # stay or 2 -> 3 would strand it
    with pytest.raises(ValueError, match=r"outside its action mask: allowed targets are \[1\] \(4 = land"):
        core.step([[2]])
    assert (core.position[0, 0], core.battery[0, 0], int(core.slot[0])) == (2, 4, 4)  # nothing changed


def test_a_recharge_takes_its_slots_serves_nothing_and_ends_full_with_the_base_observed():
    world = make_world("ring", n_users=3, travel_slots=1, p=0.9, q=0.95, battery_slots=6, recharge_slots=4)
    core = BatchedCore(world, 32, np.random.default_rng(1))
    core.step(np.zeros((32, 1), dtype=np.int64))  # stay: one unit
    assert (core.battery == 5).all()
    land = world.land_action
    core.step(np.full((32, 1), land))
    assert (core.charging == 1).all() and (core.covered == -1).all()
    for _ in range(3):  # recharging: only the landing action, no reward, no battery used
        assert core.action_mask()[:, 0].tolist() == [[0, 0, 0, 1]] * 32
        with pytest.raises(ValueError, match="outside its action mask"):
            core.step(np.zeros((32, 1), dtype=np.int64))
        r = core.step(np.full((32, 1), land)).uav_reward
        assert not r.any()
    assert (core.charging == 0).all() and (core.battery == 6).all()
    assert (core.k_since_seen[:, 0, 0] == 0).all()  # the base user seen on take-off
    assert (core.k_since_seen[:, 0, 1:] == -1).all()
    assert (core.slot == 5).all()


def test_decision_level_landing_takes_the_recharge_and_the_mission_cuts_the_last_decision():
    world = make_world("ring", n_users=3, travel_slots=3, battery_slots=6, recharge_slots=5, horizon=7)
    core = BatchedCore(world, 4, np.random.default_rng(0))
    r, slots = core.step_decision(np.full((4, 1), world.land_action))
    assert slots.tolist() == [5] * 4 and not r.any() and (core.battery == 6).all()
    r, slots = core.step_decision(np.full((4, 1), 1))  # a flight of 3 with 2 slots of the mission left
    assert slots.tolist() == [2] * 4 and (core.slot == 7).all() and core.terminated().all()


def test_observation_gains_the_mission_block_at_the_end():
    world = make_world("ring", n_users=4, obs_mode="memory", battery_slots=10, recharge_slots=3, horizon=25)
    plain = ObservationLayout(4, "memory")
    L = ObservationLayout.of(world)
    assert L.size == plain.size + 3
    assert (L.slots_left, L.battery_left, L.recharge_left) == (plain.size, plain.size + 1, plain.size + 2)
    core = BatchedCore(world, 2, np.random.default_rng(0))
    core.step([[0], [0]])
    core.step([[1], [4]])  # copy 0 flying; copy 1 lands
    o = core.observations()
    assert o[:, 0, L.slots_left].tolist() == [23, 23]
    assert o[:, 0, L.battery_left].tolist() == [8, 9]
    assert o[:, 0, L.recharge_left].tolist() == [0, 2]  # the landing slot was the first of 3
    assert o[1, 0, L.in_flight] == 0 and o[0, 0, L.in_flight] == 1
    low, high = L.bounds(world)
    assert (high[L.slots_left], high[L.battery_left], high[L.recharge_left]) == (25, 10, 3)


@pytest.mark.parametrize("view", ["neighbour", "target"])
def test_pettingzoo_view_lands_terminates_at_the_horizon_and_masks_stranding_moves(view):
    env = ChaseOrWaitEnv("line", n_users=3, travel_slots=2, battery_slots=4, horizon=12, action_space=view,
                         passive_users=False)
    obs, _ = env.reset(seed=0)
    land = env.n_actions - 1
    assert env.action_space("uav_0").n == 4  # neighbour view: stay, 2 neighbour slots, land; target: 3 users, land
    # over user 0 (the base) with 4: a stay, the move to 1 (2 slots, 2 back) and landing are legal
    assert obs["uav_0"]["action_mask"].tolist() == ([1, 1, 0, 1] if view == "neighbour" else [1, 1, 0, 1])
    obs, *_ = env.step({"uav_0": 1})
    obs, *_ = env.step({"uav_0": 0 if view == "neighbour" else 1})  # over user 1 with 2 left: only the way back
    assert obs["uav_0"]["action_mask"].tolist() == ([0, 1, 0, 0] if view == "neighbour" else [1, 0, 0, 0])
    with pytest.raises(ValueError, match="outside its action mask"):
        env.step({"uav_0": 0 if view == "neighbour" else 1})
    env.step({"uav_0": 1 if view == "neighbour" else 0})
    env.step({"uav_0": 0})
    obs, *_ = env.step({"uav_0": land})
    slots = 5
    while env.agents:
        mask = obs["uav_0"]["action_mask"]
        obs, rewards, terms, truncs, _ = env.step({"uav_0": int(np.flatnonzero(mask)[0])})
        slots += 1
    assert slots == 12 and terms["uav_0"] and not truncs["uav_0"]


@pytest.mark.parametrize("kwargs, field", [
    (dict(battery_slots=5), "battery_slots must be an integer >= 8"),
    (dict(battery_slots=20, base=4), r"base must be an integer in \[0, 3\]"),
    (dict(battery_slots=20, recharge_slots=0), "recharge_slots must be an integer"),
    (dict(horizon=0), "horizon must be an integer"),
    (dict(base=1), "base needs battery_slots"),
    (dict(recharge_slots=3), "recharge_slots needs battery_slots"),
    (dict(battery_slots=7.5), "battery_slots must be an integer"),
])
def test_bad_mission_input_names_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        make_world("line", n_users=4, n_uavs=2, **kwargs)  # UAV 1 starts at user 2, 4 slots from the base


def test_worlds_without_a_mission_keep_their_keywords_and_layout():
    world = make_world("ring", n_users=4)
    assert not {"horizon", "battery_slots", "base", "recharge_slots"} & set(world.env_kwargs())
    assert world.n_actions == 4 and ObservationLayout.of(world).size == 7
    battery = make_world(**make_world("ring", n_users=4, battery_slots=9, base=2, horizon=30).env_kwargs())
    assert (battery.battery_slots, battery.base, battery.recharge_slots, battery.horizon) == (9, 2, 5, 30)


def test_a_battery_recording_shows_the_battery_and_the_recharges(tmp_path):
    """The battery series equals the core's battery slot by slot (an independent replay on the same seed),
    the recharging series marks the recharges, and each landing is a decision line."""
    from test_compare_inspect import _read, _scalars

    from cw_marl import registry
    from cw_marl.viz.episode_recording import episode_seeds, record

    world = make_world("ring", n_users=4, battery_slots=9, recharge_slots=3, p=0.2, q=0.8)
    policy, _ = registry.make_policy("whittle", world, 0.9)
    out = tmp_path / "b.rrd"
    record(world, policy, 0.9, out, slots=60, seed=5)
    core = BatchedCore(world, 1, np.random.default_rng(episode_seeds(5, 1)[0]))
    policy.reset(core)
    battery, charging = [], []
    for _ in range(60):
        battery.append(int(core.battery[0, 0]))
        charging.append(int(core.charging[0, 0]))
        core.step(policy.act(core))
    r = _read(out)
    slots, b = _scalars(r, "/battery")
    assert b[np.argsort(slots)].ravel().tolist() == battery
    slots, c = _scalars(r, "/recharging")
    assert c[np.argsort(slots)].ravel().tolist() == charging and sum(charging) >= 3
    slots, b = _scalars(r, "/belief")  # the other series are still there
    assert np.array_equal(np.sort(slots), np.arange(60)) and b.shape == (60, 4)
    texts = []
    for chunk in r.stream().filter(content="/decisions", has_timeline="slot"):
        texts += [t[0] for t in chunk.to_record_batch().column("TextLog:text").to_pylist()]
    assert any(t.startswith("land at the base") for t in texts)


def test_the_dqn_on_a_battery_world_reads_the_battery_scores_landing_and_continues_a_recharge():
    """An untrained GRU network through the greedy step on the core and through the PettingZoo view: every
    action it emits is legal (the core raises otherwise), a recharge continues with the landing action,
    and the battery enters the features as a fraction of a full one."""
    import torch

    from cw_marl.learners.dqn import DQNConfig, QNetwork, features, mission_of
    from cw_marl.learners.dqn_policy import DQNBatchedPolicy, ObservationChecker

    world = make_world("line", n_users=4, travel_slots=2, battery_slots=14, recharge_slots=4)
    assert mission_of(world) == (("battery_left", 14.0), ("recharge_left", 4.0))
    torch.manual_seed(0)
    net = QNetwork(4, DQNConfig(network="gru").for_world(world), "local", travel=world.topology.travel,
                   activity=(world.activity.p, world.activity.q), mission=mission_of(world))
    assert net.n_actions == 5
    policy = DQNBatchedPolicy(world, net)
    core = BatchedCore(world, 64, np.random.default_rng(0))
    policy.reset(core)
    seen_charging = 0
    for _ in range(150):
        charging = core.charging[:, 0] == 1
        a = policy.act(core)
        assert (a[charging, 0] == 4).all()
        seen_charging += int(charging.sum())
        core.step(a)
    assert seen_charging > 0
    obs = torch.from_numpy(core.observations()[:, 0])
    f = features(obs, torch.ones(64, dtype=torch.int64), 2, "local", None, mission_of(world))
    L = ObservationLayout.of(world)
    assert torch.allclose(f[:, L.battery_left], obs[:, L.battery_left] / 14)
    check = ObservationChecker(world)
    o, m = core.observations()[0, 0], core.action_mask()[0, 0]
    assert check(o.tolist(), m.tolist())[0].shape == (L.size,)
    charging_obs = o.copy()
    charging_obs[L.recharge_left] = 2
    with pytest.raises(ValueError, match="while charging"):
        check(charging_obs, np.array([1, 0, 0, 0, 0]))


def test_mission_flags_on_the_command_line(capsys, tmp_path):
    """Every world command takes the mission flags; bad ones exit 2 with one line naming the field; the
    bound says it is the mission-free one; compare --battery-slots gives one world per battery and its plot."""
    import json

    from cw_marl.cli import main

    def run(*argv):
        try:
            rc = main(list(argv))
        except SystemExit as exc:
            rc = exc.code
        out, err = capsys.readouterr()
        return rc or 0, out, err

    for argv, field in ((("solve", "--topology", "ring", "--n-users", "3", "--battery-slots", "20", "--base", "3"),
                         "base must be an integer in [0, 2]"),
                        (("compare", "--topology", "line", "--n-users", "4", "--n-uavs", "2", "--battery-slots", "3"),
                         "battery_slots must be an integer >= 8"),
                        (("bound", "--n-users", "5", "--battery-slots", "20", "--recharge-slots", "0"),
                         "recharge_slots must be an integer >= 1"),
                        (("train", "--n-users", "4", "--horizon", "0", "--minutes", "1"), "horizon must be an integer"),
                        (("tabular", "--battery-slots", "10"), "not supported by tabular Q-learning")):
        rc, out, err = run(*argv)
        assert rc == 2 and field in err and len(err.strip().splitlines()) == 1, (argv, err)
    rc, out, _ = run("bound", "--n-users", "5", "--battery-slots", "20", "--no-coupled", "--json")
    assert rc == 0 and "mission" in json.loads(out)
    rc, out, _ = run("compare", "--topology", "ring", "--n-users", "6", "--battery-slots", "6,12,48", "--episodes",
                     "300", "--policies", "myopic,always_stay", "--out", str(tmp_path), "--json")
    d = json.loads(out)
    assert rc == 0 and [w["battery_slots"] for w in d["worlds"]] == [6, 12, 48]
    myopic = [r["mean_return"] for r in d["rows"] if r["policy"] == "myopic"]
    assert myopic[0] < myopic[1] < myopic[2]  # a bigger battery is never worth less, here strictly more
    assert (tmp_path / "compare.png").stat().st_size > 10_000


def test_gymnasium_make_takes_the_mission_keywords():
    import gymnasium as gym

    import cw_marl  # noqa: F401  (registers the id)

    env = gym.make("cw_marl/ChaseOrWait-v1", topology="ring", n_users=4, battery_slots=10, horizon=30,
                   action_space="target")
    assert env.action_space.n == 5
    obs, _ = env.reset(seed=0)
    slots, done = 0, False
    while not done:
        obs, _, term, trunc, _ = env.step(int(np.flatnonzero(obs["action_mask"])[-1]))  # lands whenever it can
        slots += 1
        done = term or trunc
    assert (slots, term, trunc) == (30, True, False)


def test_a_slice_that_ends_with_the_mission_trains_its_last_decision_on_its_reward_alone():
    """td_loss on a finite mission: in a slice whose last decision ends the mission the target of that
    decision is its reward (nothing after the end), every other target bootstraps as before; a slice cut
    by truncation does not train its last decision. Checked against a direct loop over the slice."""
    import torch

    from cw_marl.learners.dqn import DQNConfig, QNetwork, feature_size, mission_of, sequence_q_values, td_loss

    world = make_world("ring", n_users=3, travel_slots=2, horizon=200)
    cfg = DQNConfig(network="gru", encoder=8, hidden=8, head=8, slice_len=6, burn_in=0, gamma=0.9).for_world(world)
    torch.manual_seed(0)
    net = QNetwork(3, cfg, "local", travel=world.topology.travel, mission=mission_of(world))
    S, L = 2, cfg.slice_len
    g = torch.Generator().manual_seed(1)
    batch = TensorDict_like(S, L, feature_size(3, "local", cfg.previous_position, mission_of(world)), g)
    batch["terminated"][0, L - 1] = True  # slice 0 ends the mission; slice 1 is cut by truncation
    loss, _ = td_loss(net, net, batch, cfg)
    q = sequence_q_values(net, batch).detach()
    errors = []
    for s in range(S):
        for t in range(L - 1):
            nxt = q[s, t + 1].masked_fill(~batch["action_mask"][s, t + 1], -torch.inf)
            y = batch["reward"][s, t] + 0.9 ** float(batch["slots"][s, t]) * nxt.max()
            errors.append(q[s, t, batch["action"][s, t]] - y)
    errors.append(q[0, L - 1, batch["action"][0, L - 1]] - batch["reward"][0, L - 1])
    expected = torch.stack(errors).pow(2).mean()
    assert torch.allclose(loss, expected, rtol=1e-5)


def TensorDict_like(S, L, D, g):  # noqa: N802 - a batch of replay slices with random contents
    import torch
    from tensordict import TensorDict

    mask = torch.ones(S, L, 3, dtype=torch.bool)
    mask[..., 2] = torch.rand(S, L, generator=g) < 0.5
    return TensorDict({"features": torch.rand(S, L, D, generator=g), "action_mask": mask,
                       "action": torch.randint(0, 2, (S, L), generator=g),
                       "reward": torch.randint(0, 2, (S, L), generator=g).float(),
                       "slots": torch.randint(1, 3, (S, L), generator=g),
                       "recurrent_state": torch.zeros(S, L, 1, 8), "episode_start": torch.zeros(S, L, dtype=torch.bool),
                       "is_init": torch.zeros(S, L, 1, dtype=torch.bool), "traj": torch.zeros(S, L, dtype=torch.int64),
                       "terminated": torch.zeros(S, L, dtype=torch.bool)}, batch_size=[S, L])


def test_video_frames_of_a_battery_episode_carry_the_battery():
    """The frames of a battery episode (render_mode rgb_array, cw-marl render) differ from the same state
    drawn without the battery only in the title line, where the battery is written."""
    from cw_marl.viz.frames import FrameDrawer

    world = make_world("ring", n_users=4, battery_slots=8)
    core = BatchedCore(world, 1, np.random.default_rng(0))
    core.step([[1]])
    drawer = FrameDrawer(world)
    with_battery = drawer.draw(core, 1, 0.0, 0.0)
    from cw_marl.policies.base import belief
    from cw_marl.viz.episode_recording import layout, uav_xy

    plain = drawer.draw_state(core.user_state[0], uav_xy(core, layout(world)), belief(core)[0, :1], 1, 0.0, 0.0)
    differ = np.flatnonzero((with_battery != plain).any(axis=(1, 2)))
    assert differ.size and differ.max() < 0.1 * with_battery.shape[0]  # only the title line at the top


def test_a_learned_fleet_reads_the_battery_lands_and_runs_in_the_envs(tmp_path):
    """An untrained fleet network (M = 2) on a battery world: the flat head scores landing, the batched
    policy and the PettingZoo-facing loaded policy (the service's form) fly it legally, charging UAVs
    continue with the landing action, and the per-target head is refused in one line."""
    import torch

    import cw_marl
    from cw_marl.learners.dqn import mission_of
    from cw_marl.learners.fleet_dqn import FleetDQNConfig, FleetLearner
    from cw_marl.learners.fleet_train import FleetBatchedPolicy, LoadedFleetPolicy, save_fleet_checkpoint

    world = make_world("ring", n_users=4, n_uavs=2, battery_slots=10, recharge_slots=3, obs_mode="memory",
                       max_slots=80)
    cfg = FleetDQNConfig(encoder=16, hidden=16, head=16)
    torch.manual_seed(2)
    learner = FleetLearner(4, 2, cfg, travel=world.topology.travel, mission=mission_of(world))
    assert learner.net.n_actions == 5
    policy = FleetBatchedPolicy(world, learner.net)
    core = BatchedCore(world, 32, np.random.default_rng(0))
    policy.reset(core)
    charging = 0
    for _ in range(80):
        a = policy.act(core)
        assert (a[core.charging == 1] == 4).all()
        charging += int(core.charging.sum())
        core.step(a)
    assert charging > 0
    save_fleet_checkpoint(tmp_path / "f.pt", world, cfg, learner)
    loaded = LoadedFleetPolicy(tmp_path / "f.pt")
    env = cw_marl.ChaseOrWaitEnv(**loaded.env_config)
    obs, _ = env.reset(seed=1)
    loaded.reset()
    while env.agents:
        obs, *_ = env.step(loaded.act(obs))  # the env raises on any action outside the mask
    with pytest.raises(ConfigError, match="per_target"):
        FleetLearner(4, 2, FleetDQNConfig(q_head="per_target"), travel=world.topology.travel,
                     mission=mission_of(world))
