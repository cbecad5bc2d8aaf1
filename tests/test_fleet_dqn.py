"""The learned fleet (cw_marl/learners/fleet_dqn.py, fleet_train.py): shapes, masks, loss, checkpoints, learning."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cw_marl.core import BatchedCore, ObservationLayout
from cw_marl.envs.torchrl_env import ChaseOrWaitTorchEnv
from cw_marl.evaluate import evaluate
from cw_marl.learners.dqn import DQNConfig, QNetwork
from cw_marl.learners.dqn_policy import save_checkpoint
from cw_marl.learners.fleet_dqn import (
    FleetCollector,
    FleetDQNConfig,
    FleetLearner,
    FleetQNetwork,
    explore,
    feature_size,
    fleet_features,
    greedy,
    make_replay,
    td_loss,
    training_batch,
    training_world,
)
from cw_marl.learners.fleet_train import (
    FleetBatchedPolicy,
    load_fleet,
    load_fleet_policy,
    save_fleet_checkpoint,
    train_fleet,
    value_scale,
)
from cw_marl.model import make_world
from cw_marl.model.validation import ConfigError
from cw_marl.registry import make_policy

TINY = FleetDQNConfig(batch_envs=8, replay_frames=4096, slice_len=8, slices_per_batch=16, burn_in=2, encoder=16,
                      hidden=16, head=16, qmix_embed=8, max_slots=30)


def _world(n_uavs=2, share=True, n_users=4):
    return make_world(topology="ring", n_users=n_users, travel_slots=2, p=0.2, q=0.8, n_uavs=n_uavs,
                      share_observations=share)


def _batch(cfg=TINY, world=None, mixer="vdn"):
    torch.manual_seed(0)
    world = world or _world()
    cfg = FleetDQNConfig(**{**cfg.to_dict(), "mixer": mixer})
    learner = FleetLearner(world.n_users, world.n_uavs, cfg, 1.0, world.topology.travel)
    env = ChaseOrWaitTorchEnv(batch_size=cfg.batch_envs, seed=0, world=training_world(world, cfg.max_slots))
    collector = FleetCollector(env, learner.net)
    replay = make_replay(cfg)
    for _ in range(6):
        replay.extend(collector.collect(16, eps=0.5))
    return learner, training_batch(replay, cfg), cfg


def test_features_and_q_values_have_one_row_per_uav():
    world = _world(n_uavs=3, n_users=6)
    core = BatchedCore(world, 5, np.random.default_rng(0))
    obs = torch.from_numpy(core.observations("memory"))
    for see in (False, True):
        feats = fleet_features(obs, see_others=see)
        assert feats.shape == (5, 3, feature_size(6, 3, see))
        D = ObservationLayout(6, "memory").size
        assert torch.equal(feats[..., D:D + 3], torch.eye(3).expand(5, 3, 3))  # the UAV's index, one-hot
    others = fleet_features(obs, see_others=True)[..., -6:]
    # UAVs start over users 0, 2, 4: UAV 0 sees the other two at 2 and 4
    assert others[0, 0].tolist() == [0, 0, 1, 0, 1, 0]
    for dueling in (False, True):
        net = FleetQNetwork(6, 3, FleetDQNConfig(encoder=8, hidden=8, head=8, dueling=dueling))
        q, state = net.step(fleet_features(obs), net.initial_state(5))
        assert q.shape == (5, 3, 6) and state.shape == (5, 3, 8)
        q_seq = net.sequence(fleet_features(obs)[:, None], net.initial_state(5))
        assert q_seq.shape == (5, 1, 3, 6) and torch.allclose(q_seq[:, 0], q, atol=1e-6)


def test_sequence_q_values_equal_a_step_by_step_recompute_from_the_stored_states():
    learner, batch, _ = _batch()
    net = learner.net
    with torch.no_grad():
        q_seq = net.sequence(batch["features"], batch["recurrent_state"][:, 0])
        state = batch["recurrent_state"][:, 0]
        for t in range(batch.shape[1]):
            q, state_next = net.step(batch["features"][:, t], state)
            assert (q - q_seq[:, t]).abs().max() < 1e-5
            if t + 1 < batch.shape[1]:  # the collector stored exactly this state (slices follow time)
                assert (state_next - batch["recurrent_state"][:, t + 1]).abs().max() < 1e-5
                assert (batch["traj"][:, t + 1] == batch["traj"][:, 0]).all()
            state = state_next


def test_only_legal_targets_are_chosen_and_uavs_in_flight_continue():
    world = _world()
    core = BatchedCore(world, 64, np.random.default_rng(1))
    net = FleetQNetwork(world.n_users, world.n_uavs, TINY)
    policy = FleetBatchedPolicy(world, net)
    policy.reset(core)
    for _ in range(40):
        mask = torch.from_numpy(core.action_mask().astype(bool))
        q = torch.randn(64, 2, world.n_users) * 100
        for a in (explore(q, mask, 1.0), explore(q, mask, 0.3), greedy(q, mask)):
            assert mask.gather(-1, a[..., None]).all()
        flying = core.remaining > 0
        act = policy.act(core)
        assert np.array_equal(act[flying], core.position[flying])
        core.step(act)  # raises on an illegal action


def test_vdn_mixes_by_the_sum_and_its_target_sums_the_uavs_next_values():
    learner, batch, cfg = _batch(mixer="vdn")
    q = torch.randn(7, 3, 2, 1)
    feats = torch.randn(7, 3, 2, feature_size(4, 2))
    assert torch.allclose(learner.mix(q, feats), q.sum(dim=-2))
    qmix = FleetLearner(4, 2, FleetDQNConfig(mixer="qmix", encoder=8, hidden=8, head=8, qmix_embed=4))
    assert qmix.mix(q, feats).shape == (7, 3, 1)
    indep = FleetLearner(4, 2, FleetDQNConfig(mixer="independent", encoder=8, hidden=8, head=8))
    assert torch.equal(indep.mix(q, feats), q)
    # the VDN loss recomputed by hand: r_t + gamma r_{t+1} + ... + gamma^n sum_m Q'_m(t + n, a*_m), a*_m the
    # online net's best legal target at t + n (that slot's mask)
    n = cfg.n_step
    assert n >= 2
    target = FleetLearner(4, 2, FleetDQNConfig(**{**cfg.to_dict(), "mixer": "vdn"}))
    loss, _ = td_loss(learner, target, batch, cfg)
    with torch.no_grad():
        s0 = batch["recurrent_state"][:, 0]
        q_on = learner.net.sequence(batch["features"], s0)
        q_tg = target.net.sequence(batch["features"], s0)
        S, L, M, N = q_on.shape
        pred = np.zeros((S, L - n))
        y = np.zeros((S, L - n))
        for s in range(S):
            for t in range(L - n):
                for m in range(M):
                    legal = batch["action_mask"][s, t + n, m].numpy()
                    a_star = int(np.where(legal, q_on[s, t + n, m].numpy(), -np.inf).argmax())
                    y[s, t] += cfg.gamma ** n * float(q_tg[s, t + n, m, a_star])
                    pred[s, t] += float(q_on[s, t, m, int(batch["action"][s, t, m])])
                y[s, t] += sum(cfg.gamma ** i * float(batch["reward"][s, t + i]) for i in range(n))
        trained = (np.arange(L - n)[None] >= cfg.burn_in) | batch["episode_start"][:, :1].numpy()
    assert float(loss.detach()) == pytest.approx(float(np.mean((pred - y)[trained] ** 2)), rel=1e-4)


@pytest.mark.parametrize("mixer", ["independent", "qmix"])
def test_independent_and_qmix_losses_train_every_weight(mixer):
    learner, batch, cfg = _batch(mixer=mixer)
    loss, _ = td_loss(learner, learner, batch, cfg)
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in learner.parameters())


def test_collector_reward_is_the_team_reward():
    world = _world(n_uavs=2, share=False)
    net = FleetQNetwork(4, 2, TINY)
    env = ChaseOrWaitTorchEnv(batch_size=4, seed=3, world=training_world(world, 30))
    twin = ChaseOrWaitTorchEnv(batch_size=4, seed=3, world=training_world(world, 30))
    twin.reset()
    torch.manual_seed(0)
    rows = FleetCollector(env, net).collect(12, eps=1.0)
    for t in range(12):
        out = twin.step(_action_td(rows["action"][:, t]))["next"]
        assert torch.equal(rows["reward"][:, t], out["uav", "reward"][..., 0].sum(-1))


def _action_td(action):
    from tensordict import TensorDict

    return TensorDict({("uav", "action"): action}, batch_size=[action.shape[0]])


def test_checkpoint_round_trip_and_refusals(tmp_path):
    world = _world()
    cfg = FleetDQNConfig(**{**TINY.to_dict(), "mixer": "qmix", "scale_values": True})
    learner = FleetLearner(4, 2, cfg, value_scale(world, cfg))
    path = save_fleet_checkpoint(tmp_path / "fleet.pt", world, cfg, learner)
    blob = torch.load(path, weights_only=True)
    assert blob["n_uavs"] == 2 and blob["mixer"] == "qmix" and blob["learner"]["mixer"] == "qmix"
    w2, cfg2, l2 = load_fleet(path)
    assert w2.env_kwargs() == world.env_kwargs() and cfg2 == cfg
    assert float(l2.net.value_scale) == pytest.approx(1.0 / (1.0 - 0.9))  # R / (1 - gamma), from the file
    for a, b in zip(learner.state_dict().values(), l2.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    ev = [evaluate(world, FleetBatchedPolicy(world, n), 0.9, episodes=64, seed=0, batch_size=64).mean_return
          for n in (learner.net, load_fleet_policy(path).net)]
    assert ev[0] == ev[1]
    with pytest.raises(ConfigError, match=r"^n_uavs: .* trained for n_uavs = 2, this world has n_uavs = 3"):
        load_fleet_policy(path, _world(n_uavs=3))
    with pytest.raises(ConfigError, match=r"^n_users: .* trained for n_users = 4"):
        load_fleet_policy(path, _world(n_users=5))
    single = make_world(topology="ring", n_users=4, travel_slots=2)
    dqn_cfg = DQNConfig(encoder=8, hidden=8, head=8)
    one = save_checkpoint(tmp_path / "one.pt", single, dqn_cfg, QNetwork(4, dqn_cfg, travel=single.topology.travel))
    with pytest.raises(ConfigError, match=r"^n_uavs: .*single-UAV DQN checkpoint .* cannot fly a fleet of 2") as exc:
        load_fleet_policy(one, world)
    assert "\n" not in str(exc.value)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="not a readable"):
        load_fleet(tmp_path / "junk.pt")
    with pytest.raises(ConfigError, match="no such checkpoint"):
        load_fleet(tmp_path / "absent.pt")
    with pytest.raises(ConfigError, match="^mixer"):
        FleetDQNConfig(mixer="sum").validated()


def test_a_short_training_run_beats_random_and_writes_its_run_folder(tmp_path):
    world = _world()
    cfg = FleetDQNConfig(total_frames=40_960, eps_frames=30_000, learning_starts=4096, eval_every_frames=20_480,
                         eval_episodes=500, seed=0)
    result = train_fleet(world, cfg, "fleet_test", logs_dir=tmp_path)
    for name in ("metrics.csv", "evaluations.csv", "best.pt", "last.pt", "run.json", "learning_curve.png"):
        assert (result.run_dir / name).is_file()
    assert result.run_dir.parent == tmp_path / "runs"
    random_policy, _ = make_policy("random", world, 0.9)
    ev_random = evaluate(world, random_policy, 0.9, episodes=1000, seed=7).mean_return
    ev_fleet = evaluate(world, load_fleet_policy(result.model_path), 0.9, episodes=1000, seed=7).mean_return
    # random ~2.0 here (flights earn nothing); always staying ~10.0, the team optimum 10.46
    assert ev_fleet > 2.5 * ev_random


def test_remember_keeps_the_top_evaluations_best_first_and_the_earlier_of_a_tie():
    from cw_marl.learners.offpolicy import remember

    learner = FleetLearner(4, 2, TINY)
    kept: list[dict] = []
    for frames, ret in enumerate([1.0, 3.0, 2.0, 3.0, 0.5, 4.0]):
        remember(kept, 3, learner, ret, frames, frames)
    assert [(c["eval_return"], c["frames"]) for c in kept] == [(4.0, 5), (3.0, 1), (3.0, 3)]
    remember(kept, 3, learner, 4.0, 5, 5)  # the final evaluation of a run that stopped right after one
    assert [c["frames"] for c in kept] == [5, 1, 3]
    name, live = next(iter(learner.named_parameters()))
    with torch.no_grad():
        live.add_(1.0)  # the kept weights are a copy, not a view of the live ones
    assert not torch.equal(kept[0]["weights"][name], live)


def test_the_final_selection_rescores_the_top_networks_and_the_last_on_new_episodes(tmp_path):
    """``select_top = 2``: the two best training-time evaluations and the last network are evaluated again
    on ``select_episodes`` episodes of SELECT_SEED; best.pt is the one best there, and evaluating it anew on
    those episodes gives the return selection.csv records for it."""
    import csv

    from cw_marl.learners.offpolicy import SELECT_SEED

    world = _world()
    cfg = FleetDQNConfig(**{**TINY.to_dict(), "total_frames": 12_288, "learning_starts": 1024, "eps_frames": 8192,
                            "eval_every_frames": 2048, "eval_episodes": 64, "select_top": 2,
                            "select_episodes": 300})
    result = train_fleet(world, cfg, "select_test", logs_dir=tmp_path)
    with (result.run_dir / "evaluations.csv").open() as f:
        evals = [(int(r["frames"]), float(r["eval_return"])) for r in csv.DictReader(f)]
    with (result.run_dir / "selection.csv").open() as f:
        rows = list(csv.DictReader(f))
    top = sorted(evals, key=lambda e: -e[1])[:2]
    expected_frames = {e[0] for e in top} | {evals[-1][0]}
    assert {int(r["frames"]) for r in rows} == expected_frames and len(rows) == len(expected_frames)
    chosen = [r for r in rows if r["chosen"] == "1"]
    assert len(chosen) == 1
    assert float(chosen[0]["select_return"]) == max(float(r["select_return"]) for r in rows)
    again = evaluate(world, load_fleet_policy(result.run_dir / "best.pt"), 0.9, episodes=300, seed=SELECT_SEED,
                     batch_size=300).mean_return
    assert again == pytest.approx(float(chosen[0]["select_return"]), abs=1e-12)
    blob = torch.load(result.run_dir / "best.pt", weights_only=True)
    assert blob["frames"] == int(chosen[0]["frames"]) and blob["select_episodes"] == 300
    info = json.loads((result.run_dir / "run.json").read_text())
    assert info["selection"]["frames"] == int(chosen[0]["frames"]) and info["selection"]["candidates"] == len(rows)
    with pytest.raises(ConfigError, match="^select_top must be an integer >= 0"):
        FleetDQNConfig(select_top=-1).validated()


def test_the_registry_builder_finds_a_checkpoint_of_this_world_or_says_why(tmp_path):
    from cw_marl import checkpoints
    from cw_marl.registry import PolicySettings, PolicyUnavailableError, make_policy

    def build_fleet_policy(world, gamma, settings):
        return make_policy("fleet_dqn", world, gamma, settings)

    world = _world()
    settings = PolicySettings(models_dir=tmp_path, progress=False)
    with pytest.raises(PolicyUnavailableError, match="no checkpoint"):
        build_fleet_policy(world, 0.9, settings)
    with pytest.raises(PolicyUnavailableError, match="n_uavs >= 2"):
        build_fleet_policy(_world(n_uavs=1), 0.9, settings)
    cfg = FleetDQNConfig(**TINY.to_dict())
    path = save_fleet_checkpoint(tmp_path / "mine.pt", world, cfg, FleetLearner(4, 2, cfg))
    assert checkpoints.format_of(path).kind == "fleet_dqn"
    with pytest.raises(ConfigError, match="no such checkpoint"):
        checkpoints.format_of(tmp_path / "absent.pt")
    policy, detail = build_fleet_policy(world, 0.9, settings)
    assert detail == str(path) and isinstance(policy, FleetBatchedPolicy)
    with pytest.raises(PolicyUnavailableError):  # another world: not this checkpoint
        build_fleet_policy(_world(share=False), 0.9, settings)


def test_cli_trains_a_fleet_evaluates_it_and_refuses_what_it_cannot_fly(tmp_path, monkeypatch, capsys):
    """``cw-marl train --n-uavs 2`` trains the learned fleet into logs/runs/; ``cw-marl evaluate`` runs it
    (same return as the evaluator on its policy) and refuses another fleet size in one line (exit 2)."""

    from cw_marl.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["train", "--topology", "ring", "--n-users", "4", "--n-uavs", "2", "--minutes", "0.03",
                 "--no-optimum", "--run", "f", "--out", "pub/f.pt", "--json"]) == 0
    trained = json.loads(capsys.readouterr().out)
    assert trained["n_uavs"] == 2 and trained["mixer"] == "vdn" and trained["stopped_by"] == "minutes"
    model = trained["model"]
    assert Path(model) == Path("pub/f.pt") and trained["published"] == model  # --out publishes best.pt there
    assert (Path(trained["run_dir"]) / "best.pt").read_bytes() == Path(model).read_bytes()
    assert main(["promote", trained["run_dir"], "--out", "pub/g.pt", "--json"]) == 0  # promote: fleets too
    assert json.loads(capsys.readouterr().out)["published"].endswith("g.pt") and Path("pub/g.pt").is_file()
    assert main(["inspect", "--model", model, "--out", "f.rrd", "--episodes", "1", "--slots", "30", "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)["files"][0]  # inspect flies the learned fleet (every UAV)
    assert Path(rec["path"]).is_file() and rec["slots"] == 30
    assert main(["evaluate", "--model", model, "--episodes", "300", "--seed", "3", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    world = load_fleet_policy(model).world
    want = evaluate(world, load_fleet_policy(model), 0.9, episodes=300, seed=3).mean_return
    assert got["mean_return"] == pytest.approx(want, rel=1e-12)
    for argv, field in ((["evaluate", "--model", model, "--n-uavs", "3"], "n_uavs"),
                        (["train", "--n-users", "4", "--mixer", "vdn"], "n_uavs"),
                        (["train", "--n-users", "4", "--n-uavs", "2", "--network", "mlp"], "network"),
                        (["inspect", "--model", model, "--n-uavs", "3"], "n_uavs"),
                        (["train", "--n-users", "4", "--n-uavs", "2", "--out", model], "--out")):  # exists
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"error: {field}" in err[0]


def test_settings_torchrl_would_crash_on_are_refused_naming_the_field():
    with pytest.raises(ConfigError, match="^max_slots"):  # no slice fits in an episode
        FleetDQNConfig(max_slots=10, slice_len=20).validated()
    with pytest.raises(ConfigError, match="^replay_frames"):  # not one episode per env copy
        FleetDQNConfig(replay_frames=100, batch_envs=64).validated()


def test_previous_position_is_where_each_uav_came_from_in_training_and_in_evaluation():
    """With ``previous_position`` the collector's stored features end with each UAV's previous user, one-hot:
    zeros until it first moves, then the user it left (checked against the core's own flights: the origin
    the core reports in flight), and the evaluators' policy builds the same features on the same episode."""
    from cw_marl.learners.dqn import copy_network
    from cw_marl.learners.fleet_dqn import network_features

    world = _world(n_users=5)
    cfg = FleetDQNConfig(**{**TINY.to_dict(), "previous_position": True})
    torch.manual_seed(1)
    net = FleetLearner(5, 2, cfg).net
    core = BatchedCore(world, 6, np.random.default_rng(2))
    policy = FleetBatchedPolicy(world, net)
    policy.reset(core)
    expected = np.zeros((6, 2, 5))
    moved = 0
    for _ in range(40):
        obs = torch.from_numpy(core.observations("memory"))
        tracker_before = policy.previous.prev.clone()
        flying = core.remaining > 0
        origin = core.origin.copy()
        # the core says where a UAV in flight came from (origin); a hovering UAV keeps its last one
        for bb, mm in zip(*np.nonzero(flying), strict=True):
            expected[bb, mm] = np.eye(5)[origin[bb, mm]]
        actions = policy.act(core)
        assert np.array_equal(policy.previous.prev.numpy(), expected), "previous position"
        feats = network_features(net, obs, policy.previous)
        assert feats.shape[-1] == feature_size(5, 2, False, True)
        assert torch.equal(feats[..., -5:], policy.previous.prev)
        moved += int((policy.previous.prev != tracker_before).any())
        core.step(actions)
    assert moved > 0
    # the collector stores the same kind of features, and a short run trains with them
    learner, batch, _ = _batch(cfg=cfg, world=world)
    prev = batch["features"][..., -5:]
    assert set(prev.unique().tolist()) <= {0.0, 1.0} and (prev.sum(-1) <= 1).all() and prev.sum() > 0
    starts = batch["episode_start"][:, 0]
    assert (prev[starts, 0] == 0).all()  # an episode's first slot: no previous position yet
    loss, _ = td_loss(learner, copy_network(learner), batch, cfg)
    assert torch.isfinite(loss)


def test_the_per_target_head_reads_each_targets_own_entries_and_round_trips():
    """``q_head = "per_target"``: target ``j``'s inputs are the UAV's own memory entries of ``j`` and the
    travel slots to ``j`` (checked against the core's observation and the topology's edges, not the
    network's slicing), its Q-values agree step by step and over a sequence, one weight set serves every
    target, and a checkpoint rebuilds it (the travel slots come from the world, not the weights)."""
    from cw_marl.learners.fleet_dqn import PreviousPosition, network_features, target_inputs
    from cw_marl.learners.networks import TRAVEL_SCALE

    world = make_world(topology="line", n_users=5, travel_slots=[1, 2, 3, 4], p=0.3, q=0.7, n_uavs=2,
                       share_observations=True)
    core = BatchedCore(world, 16, np.random.default_rng(4))
    rng = np.random.default_rng(5)
    for _ in range(25):  # somewhere in an episode: memories and flights under way
        core.step(np.where(core.remaining > 0, core.position,
                           [[rng.choice(np.flatnonzero(row)) for row in b] for b in core.action_mask()]))
    cfg = FleetDQNConfig(**{**TINY.to_dict(), "q_head": "per_target", "see_others": True, "previous_position": True})
    torch.manual_seed(0)
    learner = FleetLearner(5, 2, cfg, 1.0, world.topology.travel)
    obs = torch.from_numpy(core.observations("memory"))
    feats = network_features(learner.net, obs, PreviousPosition(obs))
    x = target_inputs(feats, 5, 2, learner.net.travel, True, True)
    assert x.shape == (16, 2, 5, 8)
    raw = core.observations("memory")
    lay = ObservationLayout(5, "memory")
    for b in range(16):
        for m in range(2):
            here = int(np.argmax(raw[b, m, lay.position]))
            for j in range(5):
                want = [float(j == here), float(j == here) * raw[b, m, lay.covered_active],
                        raw[b, m, lay.seen][j], raw[b, m, lay.last_seen][j],
                        min(raw[b, m, lay.k_since_seen][j] / 50.0, 1.0),
                        world.topology.travel[here, j] / TRAVEL_SCALE,
                        float(sum(core.position[b, o] == j for o in range(2) if o != m)), 0.0]
                assert x[b, m, j].tolist() == pytest.approx(want, abs=1e-6), (b, m, j)
    q, state = learner.net.step(feats, learner.net.initial_state(16))
    q_seq = learner.net.sequence(feats[:, None].expand(16, 3, 2, -1), learner.net.initial_state(16))
    assert q.shape == (16, 2, 5) and torch.allclose(q_seq[:, 0], q, atol=1e-6)
    # one MLP for every target: its weights do not depend on N
    head = sum(p.numel() for p in learner.net.head.parameters())
    bigger = FleetLearner(9, 2, cfg, 1.0, make_world(topology="ring", n_users=9, n_uavs=2).topology.travel)
    assert sum(p.numel() for p in bigger.net.head.parameters()) == head
    # a checkpoint: same weights, same evaluation, travel rebuilt from the world
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = save_fleet_checkpoint(Path(tmp) / "pt.pt", world, cfg, learner)
        assert "net.travel" not in torch.load(path, weights_only=True)["model"]
        w2, cfg2, l2 = load_fleet(path)
        assert cfg2.q_head == "per_target" and torch.equal(l2.net.travel, learner.net.travel)
        ev = [evaluate(world, FleetBatchedPolicy(world, n), 0.9, episodes=64, seed=0, batch_size=64).mean_return
              for n in (learner.net, l2.net)]
        assert ev[0] == ev[1]
    # and it trains: every weight gets a gradient from the loss
    learner, batch, cfg = _batch(cfg=FleetDQNConfig(**{**TINY.to_dict(), "q_head": "per_target"}))
    loss, _ = td_loss(learner, learner, batch, cfg)
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in learner.parameters())
    with pytest.raises(ConfigError, match="^dueling applies to q_head = 'flat' only"):
        FleetDQNConfig(q_head="per_target", dueling=True).validated()
    with pytest.raises(ConfigError, match="^q_head must be one of"):
        FleetDQNConfig(q_head="pointer").validated()


def test_the_per_target_head_values_exactly_the_targets_a_uav_may_choose():
    """Its candidates are the topology's action targets (stay, then the neighbours), every legal target is a
    candidate, and a non-candidate's Q-value is 0 (masked wherever used)."""
    from cw_marl.learners.fleet_dqn import PreviousPosition, network_features
    from cw_marl.model.topology import action_targets_of

    world = make_world(topology="grid", n_users=6, grid="2x3", n_uavs=2, share_observations=True)
    cfg = FleetDQNConfig(**{**TINY.to_dict(), "q_head": "per_target"})
    table = FleetLearner(6, 2, cfg, 1.0, world.topology.travel).net.candidates.numpy()
    assert np.array_equal(table, action_targets_of(world.topology.travel))
    assert np.array_equal(table, world.topology.action_targets)
    # the table by hand: on the 2x3 grid user 0 has neighbours 1 and 3, user 4 has 1, 3 and 5
    assert table[0].tolist() == [0, 1, 3, 0] and table[4].tolist() == [4, 1, 3, 5]
    net = FleetLearner(6, 2, cfg, 1.0, world.topology.travel).net
    core = BatchedCore(world, 32, np.random.default_rng(0))
    policy = FleetBatchedPolicy(world, net)
    policy.reset(core)
    for _ in range(30):
        obs = torch.from_numpy(core.observations("memory"))
        q, _ = net.step(network_features(net, obs, PreviousPosition(obs)), net.initial_state(32))
        legal = core.action_mask().astype(bool)
        cand = np.zeros_like(legal)
        for b in range(32):
            for m in range(2):
                cand[b, m, world.topology.action_targets[obs[b, m, :6].argmax()]] = True
        assert (cand | ~legal).all()
        assert (q.detach().numpy()[~cand] == 0).all()
        core.step(policy.act(core))


def test_cli_fleet_settings_come_from_a_fleet_learner_table_and_one_uav_keys_are_refused(tmp_path, monkeypatch,
                                                                                         capsys):
    """``cw-marl train --config F --n-uavs M`` reads the fleet learner's settings from ``[fleet_learner]``
    (flags win over it); a ``[learner]`` key of the one-UAV learner is refused in one line, not ignored."""

    from cw_marl.cli import main

    monkeypatch.chdir(tmp_path)
    Path("f.toml").write_text('name = "pt"\n[env]\ntopology = "ring"\nn_users = 4\nn_uavs = 2\n'
                              '[learner]\ngamma = 0.85\n[fleet_learner]\nq_head = "per_target"\n'
                              'previous_position = true\nseed = 3\n')
    assert main(["train", "--config", "f.toml", "--minutes", "0.03", "--no-optimum", "--seed", "4", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    info = json.loads((Path(res["run_dir"]) / "run.json").read_text())
    learner = info["learner"]
    assert learner["q_head"] == "per_target" and learner["previous_position"] is True
    assert learner["gamma"] == 0.85 and learner["seed"] == 4  # [learner] gamma; --seed over [fleet_learner]
    _, cfg, l2 = load_fleet(res["model"])
    assert cfg.q_head == "per_target" and l2.net.q_head == "per_target"
    for text, field in (('[env]\nn_users = 4\nn_uavs = 2\n[learner]\nlr = 0.01\n', "learner"),
                        ('[env]\nn_users = 4\nn_uavs = 2\n[fleet_learner]\nq_head = "pointer"\n', "q_head"),
                        ('[env]\nn_users = 4\nn_uavs = 2\n[fleet_learner]\nwidth = 3\n', "unknown fleet learner"),
                        ('[env]\nn_users = 4\nshare_observations = true\n', "share_observations")):
        Path("bad.toml").write_text(text)
        assert main(["train", "--config", "bad.toml", "--minutes", "0.03", "--no-optimum"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"error: {field}" in err[0], err


def test_others_distance_is_each_candidates_travel_to_the_nearest_other_uav():
    """``others_distance``: per candidate target, the travel from it to the nearest user another UAV hovers
    over or heads for, in diameter units: on a line with edges of 1, 2, 3 and 4 slots the users sit at
    0, 1, 3, 6 and 10 slots, so the travel between two of them is the difference (an independent source,
    not the network's Floyd-Warshall). It adds one target input, checkpoints rebuild it from the world, and
    it is refused without the per-target head or without see_others."""
    from cw_marl.learners.fleet_dqn import PreviousPosition, network_features

    world = make_world(topology="line", n_users=5, travel_slots=[1, 2, 3, 4], p=0.3, q=0.7, n_uavs=3,
                       share_observations=True)
    at = np.array([0.0, 1.0, 3.0, 6.0, 10.0])
    core = BatchedCore(world, 16, np.random.default_rng(7))
    rng = np.random.default_rng(8)
    cfg = FleetDQNConfig(**{**TINY.to_dict(), "q_head": "per_target", "see_others": True, "others_distance": True})
    torch.manual_seed(0)
    learner = FleetLearner(5, 3, cfg, 1.0, world.topology.travel)
    checked = 0
    for _ in range(20):
        core.step(np.where(core.remaining > 0, core.position,
                           [[rng.choice(np.flatnonzero(row)) for row in b] for b in core.action_mask()]))
        obs = torch.from_numpy(core.observations("memory"))
        feats = network_features(learner.net, obs, PreviousPosition(obs))
        cand = learner.net.candidates[feats[..., :5].argmax(dim=-1)]
        near = learner.net.nearest_other(cand, feats[..., learner.net.others_block]).numpy()
        for b in range(16):
            for m in range(3):
                others = [core.position[b, o] for o in range(3) if o != m]
                for c, j in enumerate(cand[b, m].tolist()):
                    assert near[b, m, c] == pytest.approx(min(abs(at[j] - at[i]) for i in others) / 10.0)
                    checked += 1
    assert checked == 20 * 16 * 3 * 3
    plain = FleetLearner(5, 3, FleetDQNConfig(**{**cfg.to_dict(), "others_distance": False}), 1.0,
                         world.topology.travel)
    assert learner.net.head["target"].in_features == plain.net.head["target"].in_features + 1
    # the head is fed exactly that as its last target input, for the candidates in their order
    seen = []
    hook = learner.net.head["target"].register_forward_hook(lambda mod, args, out: seen.append(args[0]))
    q, _ = learner.net.step(feats, learner.net.initial_state(16))
    hook.remove()
    assert q.shape == (16, 3, 5) and seen[0].shape == (16, 3, 3, plain.net.head["target"].in_features + 1)
    assert torch.equal(seen[0][..., -1], torch.from_numpy(near))
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = save_fleet_checkpoint(Path(tmp) / "od.pt", world, cfg, learner)
        assert "net.distance" not in torch.load(path, weights_only=True)["model"]
        _, cfg2, l2 = load_fleet(path)
        assert cfg2.others_distance and torch.equal(l2.net.distance, learner.net.distance)
    for bad in ({"q_head": "flat", "see_others": True}, {"q_head": "per_target", "see_others": False}):
        with pytest.raises(ConfigError, match="^others_distance needs q_head = 'per_target' and see_others"):
            FleetDQNConfig(others_distance=True, **bad).validated()


def test_the_shipped_fleet_config_is_its_checkpoints_and_the_checkpoint_flies_like_spaced_round_robin():
    """train/fleet_ring32_m4.toml ([env] with n_uavs and share_observations, [fleet_learner]) says exactly
    what models/fleet_ring32_m4.pt was trained with, and the checkpoint runs through the evaluator: on the
    same 400 episodes it is within 3% of spaced round robin (RESULTS: 99.9% +- 0.3 on 10,000)."""
    from cw_marl.evaluate import paired_ratio
    from cw_marl.learners.dqn_train import load_config, read_fleet_learner

    run, world, cfg = load_config("train/fleet_ring32_m4.toml")
    fleet_cfg = FleetDQNConfig.from_dict({"gamma": cfg.gamma, "seed": cfg.seed,
                                          **read_fleet_learner("train/fleet_ring32_m4.toml")})
    ck_world, ck_cfg, _ = load_fleet("models/fleet_ring32_m4.pt")
    assert run == "fleet_ring32_m4" and world.n_uavs == 4 and world.share_observations
    assert ck_cfg == fleet_cfg and ck_world.env_kwargs() == world.env_kwargs()
    assert ck_cfg.q_head == "per_target" and ck_cfg.others_distance
    learned = evaluate(world, load_fleet_policy("models/fleet_ring32_m4.pt"), 0.9, episodes=400, seed=1)
    rule = evaluate(world, make_policy("spaced_round_robin", world, 0.9)[0], 0.9, episodes=400, seed=1)
    ratio, _ = paired_ratio(learned, rule)
    assert ratio > 0.97, ratio


def test_the_rings_config_is_the_setting_the_three_seed_study_ran():
    """train/fleet_ring16_m3.toml holds the --set flags of the select_top study (docs/RESULTS.md "The learned
    fleet with the final selection ..."), read into the fleet learner as the study reads its flags."""
    import shlex

    from cw_marl.learners.dqn_train import load_config, read_fleet_learner
    from cw_marl.model.validation import parse_settings

    header = Path("train/fleet_ring16_m3.toml").read_text().split("name =")[0]
    command = " ".join(line.lstrip("# ").rstrip(" \\") for line in header.splitlines()
                       if "fleet_study.py" in line or line.lstrip("# ").startswith("--set"))
    words = shlex.split(command)
    flags = [words[i + 1] for i, w in enumerate(words) if w == "--set"]
    run, world, cfg = load_config("train/fleet_ring16_m3.toml")
    table = read_fleet_learner("train/fleet_ring16_m3.toml")
    studied = FleetDQNConfig.from_dict({**parse_settings(flags), "gamma": 0.9, "seed": cfg.seed})
    assert FleetDQNConfig.from_dict({**table, "seed": cfg.seed}) == studied
    assert len(flags) == 9 and studied.select_top == 5 and studied.demonstrator == "spaced_round_robin"
    assert (run, world.n_users, world.n_uavs, world.share_observations) == ("fleet_ring16_m3", 16, 3, True)


def test_random_start_reaches_the_training_env_and_is_checked(tmp_path, monkeypatch):
    """``random_start`` is handed to the training env (exploring starts; evaluation keeps the standard
    start) by the fleet learner and the one-UAV learner alike, and a value outside [0, 1] is refused."""
    from cw_marl.learners import dqn_train, fleet_train
    from cw_marl.learners.dqn import DQNConfig

    seen = {}

    class StopError(Exception):
        pass

    def capture(*args, **kwargs):
        seen.update(kwargs)
        raise StopError

    for module, run, world, cfg in (
            (fleet_train, lambda c, w: fleet_train.train_fleet(w, c, "rs", logs_dir=tmp_path), _world(),
             FleetDQNConfig(**{**TINY.to_dict(), "random_start": 0.25})),
            (dqn_train, lambda c, w: dqn_train.train(w, c, "rs", logs_dir=tmp_path, progress=False),
             _world(n_uavs=1, share=False), DQNConfig(random_start=0.25, batch_envs=8, learning_starts=0))):
        seen.clear()
        monkeypatch.setattr(module, "ChaseOrWaitTorchEnv", capture)
        with pytest.raises(StopError):
            run(cfg, world)
        assert seen["random_start"] == 0.25
    with pytest.raises(ConfigError, match="^random_start"):
        FleetDQNConfig(random_start=1.5).validated()


def test_demonstrator_copies_fly_the_rule_exactly_and_the_rest_explore():
    """The copies a demonstrator flies take the rule's actions, slot for slot: a twin env with the same
    seed, stepped by the rule itself (cw_marl.policies.fleet, through the registry), gives the same actions
    and team rewards; the other copies stay the network's (here: uniform exploration)."""
    from cw_marl.learners.fleet_train import demonstration

    world = make_world(topology="ring", n_users=8, travel_slots=2, p=0.2, q=0.8, n_uavs=2, share_observations=True)
    cfg = FleetDQNConfig(**{**TINY.to_dict(), "demonstrator": "spaced_round_robin", "demo_share": 0.5}).validated()
    env = ChaseOrWaitTorchEnv(batch_size=8, seed=5, world=training_world(world, 30))
    twin = ChaseOrWaitTorchEnv(batch_size=8, seed=5, world=training_world(world, 30))
    twin.reset()
    rule, copies = demonstration(env.core.world, cfg)
    assert copies == 4
    own, _ = make_policy("spaced_round_robin", world, 0.9)
    torch.manual_seed(0)
    rows = FleetCollector(env, FleetQNetwork(8, 2, TINY), rule, copies).collect(24, eps=1.0)
    for t in range(24):
        act = rows["action"][:, t]
        want = torch.from_numpy(own.act(twin.core)).to(act.dtype)
        assert torch.equal(act[:copies], want[:copies])
        out = twin.step(_action_td(act))["next"]
        assert torch.equal(rows["reward"][:, t], out["uav", "reward"][..., 0].sum(-1))
    # 4 x 24 x 2 random choices among 2-3 legal targets never all agree with the rule by chance
    assert not torch.equal(rows["action"][copies:], rows["action"][:copies])


def test_demonstrator_settings_are_checked_naming_the_field():
    with pytest.raises(ConfigError, match="^demonstrator"):
        FleetDQNConfig(demonstrator="optimal", demo_share=0.25).validated()
    with pytest.raises(ConfigError, match="^demonstrator and demo_share"):
        FleetDQNConfig(demo_share=0.25).validated()
    with pytest.raises(ConfigError, match="^demonstrator and demo_share"):
        FleetDQNConfig(demonstrator="partition").validated()
    with pytest.raises(ConfigError, match="^demo_share"):
        FleetDQNConfig(demonstrator="partition", demo_share=1.0).validated()
    with pytest.raises(ConfigError, match="^demo_share = 0.001"):
        FleetDQNConfig(demonstrator="partition", demo_share=0.001).validated()
    line = make_world(topology="line", n_users=6, travel_slots=1, p=0.2, q=0.8, n_uavs=2, share_observations=True)
    from cw_marl.learners.fleet_train import demonstration

    with pytest.raises(ConfigError, match="^demonstrator 'spaced_round_robin' cannot fly this world"):
        demonstration(line, FleetDQNConfig(demonstrator="spaced_round_robin", demo_share=0.25).validated())
