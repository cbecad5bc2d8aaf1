"""The recurrent DQN: hidden-state handling, checkpoints, the policy API, configs and robustness."""

import dataclasses
import json
import math
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import cw_marl
from cw_marl.cli import main
from cw_marl.envs.torchrl_env import ChaseOrWaitTorchEnv
from cw_marl.evaluate import evaluate
from cw_marl.learners.dqn import (
    Collector,
    DQNConfig,
    QNetwork,
    check_target_recompute,
    copy_network,
    make_opening_replay,
    make_replay,
    n_max_of,
    reshape_slices,
    training_batch,
)
from cw_marl.learners.dqn_policy import network_from_checkpoint, read_checkpoint, save_checkpoint
from cw_marl.learners.dqn_train import load_config, train
from cw_marl.learners.runs import TrainingError
from cw_marl.model import make_world

MODELS = Path(__file__).resolve().parents[1] / "models"

WORLD = make_world("ring", 4, 2, [0.1, 0.2, 0.15, 0.3], [0.9, 0.8, 0.85, 0.75], max_slots=40)
TINY = DQNConfig(batch_envs=16, steps_per_collect=8, learning_starts=256, replay_frames=4096, slice_len=16,
                 slices_per_batch=8, burn_in=4, total_frames=1024, eval_every_frames=512, eval_episodes=64,
                 max_slots=40, eps_frames=2000)


def _filled_replay(cfg=TINY, steps=48):
    net = QNetwork(4, cfg)
    policy, _ = net.exploring(cfg)
    env = ChaseOrWaitTorchEnv(batch_size=cfg.batch_envs, seed=0, world=WORLD, decision_level=True)
    col = Collector(env, net, policy, cfg.hidden, n_max_of(WORLD))
    rb = make_replay(cfg)
    for _ in range(steps // 8):
        rb.extend(col.collect(8))
    return net, rb


def test_episode_openings_are_the_first_decisions_of_each_episode_and_join_the_batch():
    net = QNetwork(4, TINY)
    policy, _ = net.exploring(TINY)
    env = ChaseOrWaitTorchEnv(batch_size=TINY.batch_envs, seed=0, world=WORLD, decision_level=True)
    col = Collector(env, net, policy, TINY.hidden, n_max_of(WORLD), opening_len=TINY.slice_len)
    rows = torch.cat([col.collect(8) for _ in range(8)], dim=1)  # [B, 64] decisions, several episodes each
    openings = col.take_openings()
    assert openings is not None and col.take_openings() is None
    assert openings.batch_size == torch.Size([len(openings), TINY.slice_len])
    assert len(openings) >= TINY.batch_envs  # every copy's first episode, and some later ones
    for o in openings:
        b = int((rows["traj"] == o["traj"][0]).any(dim=1).nonzero()[0])
        mine = rows[b][rows["traj"][b] == o["traj"][0]][: TINY.slice_len]  # that episode, in time order
        for key in ("features", "action", "reward", "slots", "recurrent_state", "episode_start"):
            assert torch.equal(o[key], mine[key]), key
        assert bool(o["episode_start"][0]) and not o["episode_start"][1:].any()
        assert torch.all(o["recurrent_state"][0] == 0)
    rb = make_replay(TINY)
    rb.extend(rows)
    cfg = DQNConfig(**{**TINY.to_dict(), "opening_slices": 3})
    op = make_opening_replay(cfg)
    op.extend(openings)
    batch = training_batch(rb, op, cfg)
    assert batch.batch_size == torch.Size([TINY.slices_per_batch + 3, TINY.slice_len])
    assert batch["episode_start"][-3:, 0].all()  # the openings, trained in full from the zero state
    assert check_target_recompute(net, batch) < 1e-5


def test_previous_position_input_is_the_last_decisions_user_in_training_and_in_deployment():
    """The same input in both views: the collector (decision level) and greedy_step (slot by slot)."""
    from cw_marl.core import BatchedCore
    from cw_marl.learners.dqn_policy import DQNBatchedPolicy

    N = WORLD.n_users
    net = QNetwork(N, TINY)
    assert net.previous_position  # the default
    policy, _ = net.exploring(TINY)
    env = ChaseOrWaitTorchEnv(batch_size=TINY.batch_envs, seed=0, world=WORLD, decision_level=True)
    col = Collector(env, net, policy, TINY.hidden, n_max_of(WORLD))
    rows = torch.cat([col.collect(8) for _ in range(6)], dim=1)  # [B, 48]: episodes end within
    here, previous = rows["features"][..., :N], rows["features"][..., -N:]
    start = rows["episode_start"]
    assert start[:, 1:].any()  # some episodes restarted inside the window
    assert torch.all(previous[start] == 0)  # nothing before the first decision
    later = ~start[:, 1:]
    assert torch.equal(previous[:, 1:][later], here[:, :-1][later])

    dqn = DQNBatchedPolicy(WORLD, net.eval())
    core = BatchedCore(WORLD, batch_size=8, rng=np.random.default_rng(3))
    core.reset()
    dqn.reset(core)
    last = torch.zeros(8, N)
    for _ in range(60):
        deciding = core.remaining[:, 0] == 0
        assert torch.equal(dqn.memory.previous[torch.from_numpy(deciding)], last[torch.from_numpy(deciding)])
        pos = core.position[:, 0].copy()
        core.step(dqn.act(core))
        last[torch.from_numpy(deciding)] = torch.nn.functional.one_hot(torch.from_numpy(pos), N).float()[
            torch.from_numpy(deciding)]


def test_checkpoints_from_before_the_previous_position_and_n_step_load_as_they_trained(tmp_path):
    cfg = DQNConfig(**{**TINY.to_dict(), "previous_position": False})
    path = save_checkpoint(tmp_path / "old.pt", WORLD, cfg, QNetwork(4, cfg))
    blob = read_checkpoint(path)
    del blob["learner"]["previous_position"]
    del blob["learner"]["n_step"]
    del blob["learner"]["random_start"]
    _, loaded, net = network_from_checkpoint(blob)
    assert loaded.previous_position is False and not net.previous_position
    assert loaded.n_step == 1  # runs from before n_step trained on one-step targets
    assert loaded.random_start == 0.0  # and from the standard start only
    with pytest.raises(ValueError, match="previous_position"):
        DQNConfig(previous_position="yes").validated()
    for bad in (-0.5, 2.0, "half"):
        with pytest.raises(ValueError, match="^random_start"):
            DQNConfig(random_start=bad).validated()


def test_sequence_q_values_equal_a_step_by_step_recompute():
    net, rb = _filled_replay()
    torch.manual_seed(0)
    for _ in range(3):
        batch = reshape_slices(rb.sample(), TINY)
        assert check_target_recompute(net, batch) < 1e-5


@pytest.mark.parametrize("network", ["gru", "mlp"])
def test_sequence_q_values_plain_path_equals_the_tensordict_modules(network):
    """The plain-module path of sequence_q_values (slices without a reset inside, which is every replay
    slice) gives exactly GRUModule's recurrent mode; a slice with an ``is_init`` inside falls back to it."""
    from cw_marl.learners.dqn import _sequence_q_values_td, sequence_q_values

    cfg = DQNConfig(**{**TINY.to_dict(), "network": network})
    net, rb = _filled_replay(cfg)
    torch.manual_seed(1)
    batch = reshape_slices(rb.sample(), cfg)
    batch["is_init"][1, 0] = True  # a slice that starts an episode: both start from its stored state
    assert torch.equal(sequence_q_values(net, batch), _sequence_q_values_td(net, batch))
    cut = batch.clone()
    cut["is_init"][0, 3] = True  # a reset inside a slice: the TensorDict path splits it there, restarting
    cut["recurrent_state"][0, 3] = 0.0  # from the stored state (zero at a real episode start)
    assert torch.equal(sequence_q_values(net, cut), _sequence_q_values_td(net, cut))
    assert not torch.equal(sequence_q_values(net, cut)[0], sequence_q_values(net, batch)[0]) or network == "mlp"


def test_slices_stay_inside_one_trajectory_and_follow_time():
    _, rb = _filled_replay()
    batch = reshape_slices(rb.sample(), TINY)
    traj = batch["traj"]
    assert torch.all(traj == traj[:, :1])
    # an episode start can only be the first step of a slice (slices never cross trajectories)
    assert not batch["episode_start"][:, 1:].any()


def test_episode_slice_sampler_draws_the_slices_torchrls_slice_sampler_draws():
    """The cheaper sampler (cached bounds, no second gather) returns SliceSampler's indices from the same
    random numbers: several samples between extends (the cache is reused) and after the circular storage
    wraps (the cache is refreshed by every extend)."""
    from torchrl.data import SliceSampler

    cfg = dataclasses.replace(TINY, replay_frames=16 * 40)  # 40 rows of 16 copies: wraps after 5 collections
    net = QNetwork(4, cfg)
    policy, _ = net.exploring(cfg)
    env = ChaseOrWaitTorchEnv(batch_size=cfg.batch_envs, seed=3, world=WORLD, decision_level=True)
    col = Collector(env, net, policy, cfg.hidden, n_max_of(WORLD))
    rb = make_replay(cfg)
    reference = SliceSampler(slice_len=cfg.slice_len, traj_key="traj", strict_length=True)
    checked = 0
    for collection in range(9):
        rb.extend(col.collect(8))
        if collection < 2:  # no trajectory of slice_len yet
            continue
        for draw in range(3):
            torch.manual_seed(100 * collection + draw)
            want, _ = reference.sample(rb.storage, cfg.slice_len * cfg.slices_per_batch)
            torch.manual_seed(100 * collection + draw)
            got, info = rb.sampler.sample(rb.storage, cfg.slice_len * cfg.slices_per_batch)
            assert info == {}
            assert len(got) == len(want) == 2
            assert all(torch.equal(g, w) for g, w in zip(got, want, strict=True))
            checked += 1
    assert rb.storage._is_full and checked == 21


def test_collector_stores_zero_states_at_episode_starts_and_real_ones_elsewhere():
    net, rb = _filled_replay()
    data = rb.storage[:]  # [time, env]
    starts = data["episode_start"]
    assert starts.sum() > TINY.batch_envs  # the first episodes and at least one truncation restart
    assert torch.all(data["recurrent_state"][starts] == 0)
    assert data["recurrent_state"][~starts].abs().sum() > 0


def test_train_writes_metrics_checkpoints_and_the_policy_api_drives_pettingzoo(tmp_path):
    models_before = sorted(MODELS.iterdir())
    res = train(WORLD, TINY, "tiny", logs_dir=tmp_path / "logs", progress=False)
    assert res.run_dir.parent == tmp_path / "logs" / "runs" and res.run_dir.name.startswith("tiny-")
    assert res.model_path == res.run_dir / "best.pt" and (res.run_dir / "last.pt").exists()
    assert res.published is None and sorted(MODELS.iterdir()) == models_before  # nothing published without out=
    rows = (res.run_dir / "metrics.csv").read_text().strip().splitlines()
    assert rows[0].startswith("frames,slots,updates") and len(rows) >= 3
    blob = torch.load(res.model_path, weights_only=True)
    assert blob["format_version"] == 1 and blob["world"]["n_users"] == 4 and "gamma" in blob["learner"]
    policy = cw_marl.load_policy(res.model_path)
    env = cw_marl.ChaseOrWaitEnv(**policy.env_config)
    obs, _ = env.reset(seed=1)
    policy.reset(seed=1)
    while env.agents:
        actions = policy.act(obs)
        assert obs["uav_0"]["action_mask"][actions["uav_0"]] == 1
        obs, *_ = env.step(actions)


def test_training_without_a_time_budget_is_repeatable(tmp_path):
    """Same config and seed, no --minutes: the same weights (with a budget the learning-rate decay follows
    the wall clock where it is ahead of the frames, so runs under different load differ; docs/dqn.md)."""
    cfg = DQNConfig(**{**TINY.to_dict(), "opening_slices": 2, "opening_replay": 64})
    nets = []
    for i in range(2):
        res = train(WORLD, cfg, f"rep{i}", logs_dir=tmp_path, progress=False)
        nets.append(torch.load(res.run_dir / "last.pt", weights_only=True)["model"])
        assert res.updates > 0
    assert nets[0].keys() == nets[1].keys()
    assert all(torch.equal(nets[0][k], nets[1][k]) for k in nets[0])


def test_pettingzoo_policy_matches_the_batched_form(tmp_path):
    """The slot-level PettingZoo loop and the batched evaluator take the same actions."""
    from cw_marl.core import BatchedCore
    from cw_marl.learners.dqn_policy import DQNBatchedPolicy

    net = QNetwork(4, TINY)
    tmp = tmp_path / "policy.pt"
    save_checkpoint(tmp, WORLD, TINY, net)
    pol = cw_marl.load_policy(tmp)
    env = cw_marl.ChaseOrWaitEnv(**pol.env_config)
    obs, _ = env.reset(seed=5)
    core = BatchedCore(WORLD, 1, np.random.default_rng(0))
    core.rng = env.np_random
    batched = DQNBatchedPolicy(WORLD, pol.net)
    batched.reset(core)
    for _ in range(40):
        a_pz = pol.act(obs)["uav_0"]
        a_b = int(batched.act(env.core)[0, 0])
        assert a_pz == a_b
        obs, *_ = env.step({"uav_0": a_pz})


def test_bad_checkpoints_are_refused(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"garbage")
    with pytest.raises(ValueError, match="not a readable cw-marl checkpoint"):
        cw_marl.load_policy(bad)
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a cw-marl checkpoint"):
        cw_marl.load_policy(tmp_path / "other.pt")
    net = QNetwork(4, TINY)
    path = save_checkpoint(tmp_path / "ok.pt", WORLD, TINY, net)
    blob = torch.load(path, weights_only=True)
    blob["format_version"] = 0
    torch.save(blob, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="format version 0"):
        cw_marl.load_policy(tmp_path / "old.pt")
    blob["format_version"] = 1
    blob["world"]["n_users"] = 5
    blob["world"]["p"] = [0.1] * 5
    blob["world"]["q"] = [0.9] * 5
    torch.save(blob, tmp_path / "other_topology.pt")
    with pytest.raises(ValueError, match="do not fit"):
        cw_marl.load_policy(tmp_path / "other_topology.pt")
    pol = cw_marl.load_policy(path)
    with pytest.raises(ValueError, match="trained on a ring of 4"):
        pol.batched.check_world(make_world("ring", 5, 2))
    assert read_checkpoint(path)["format"] == "cw-marl-dqn"


def test_config_with_an_unknown_key_is_refused(tmp_path):
    cfg = Path("train/ring4_hetero.toml").read_text()
    (tmp_path / "bad.toml").write_text(cfg.replace("tau = 0.01", "tau = 0.01\nlearning_rat = 0.1"))
    with pytest.raises(ValueError, match="unknown learner key.*learning_rat"):
        load_config(tmp_path / "bad.toml")
    (tmp_path / "bad_env.toml").write_text(cfg.replace("reward = 1.0", "reward = 1.0\nspeed = 3"))
    with pytest.raises(ValueError, match=r"unknown \[env\] key"):
        load_config(tmp_path / "bad_env.toml")
    rc = main(["train", "--config", str(tmp_path / "bad.toml")])
    assert rc == 2


@pytest.mark.parametrize("name", ["ring4_hetero", "ring5_hotcold", "ring4_far", "ring16_hetero",
                                  "ring5_hotcold_memory_gru", "ring5_hotcold_memory_mlp"])
def test_shipped_configs_load(name):
    run, world, cfg = load_config(f"train/{name}.toml")
    assert run == name and cfg.gamma == 0.9
    assert world.obs_mode == ("memory" if "memory" in name else "local")
    # the shipped checkpoint was trained with exactly this config (defaults filled for older files)
    blob = read_checkpoint(f"models/{name}.pt")
    ck_world, ck_cfg, _ = network_from_checkpoint(blob)
    assert ck_cfg == cfg and ck_world.env_kwargs() == world.env_kwargs()


def test_unknown_loss_is_refused():
    with pytest.raises(ValueError, match="loss"):
        DQNConfig(loss="l1").validated()


def test_nan_loss_stops_training_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    import cw_marl.learners.dqn_train as dt

    calls = {"n": 0}
    real = dt.td_loss

    def flaky(*a, **k):
        calls["n"] += 1
        loss, info = real(*a, **k)
        return (loss * math.nan if calls["n"] > 3 else loss), info

    monkeypatch.setattr(dt, "td_loss", flaky)
    cfg = DQNConfig(**{**TINY.to_dict(), "total_frames": 4096, "eval_every_frames": 128})
    with pytest.raises(TrainingError, match="loss became nan"):
        train(WORLD, cfg, "nan", logs_dir=tmp_path / "l", progress=False)
    (best,) = (tmp_path / "l" / "runs").glob("nan-*/best.pt")
    cw_marl.load_policy(best)


@pytest.mark.slow
def test_resume_after_a_kill(tmp_path):
    cfg_text = Path("train/ring4_hetero.toml").read_text()
    cfg_text = re.sub(r"eval_every_frames = \d+", "eval_every_frames = 8192", cfg_text)  # 400000 in the file
    for key, value in (("total_frames = 10000000", "total_frames = 50000000"),
                       ("learning_starts = 20000", "learning_starts = 2048"),
                       ("eval_episodes = 2000", "eval_episodes = 64"), ("batch_envs = 256", "batch_envs = 64")):
        cfg_text = cfg_text.replace(key, value)
    cfg = tmp_path / "resume.toml"
    cfg.write_text(cfg_text.replace('name = "ring4_hetero"', 'name = "resume_test"'))
    cmd = [sys.executable, "-m", "cw_marl.cli", "train", "--config", str(cfg), "--out", str(tmp_path / "m.pt"),
           "--no-optimum", "--json"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 240
    while not list(tmp_path.glob("logs/runs/resume_test-*/last.pt")) and time.time() < deadline:
        time.sleep(0.5)
    (last,) = tmp_path.glob("logs/runs/resume_test-*/last.pt")
    time.sleep(2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    frames_before = int(torch.load(last, weights_only=True)["frames"])
    assert 0 < frames_before < 50_000_000
    short = cfg.read_text().replace("total_frames = 50000000", f"total_frames = {frames_before + 4096}")
    cfg.write_text(short)
    # the learner config changed (total_frames), so resuming must refuse it...
    out = subprocess.run(cmd + ["--resume"], cwd=tmp_path, capture_output=True, text=True)
    assert out.returncode == 2 and "another env or learner config" in out.stderr
    # ...and with the same config it continues from the saved counters
    cfg.write_text(cfg_text.replace('name = "ring4_hetero"', 'name = "resume_test"'))
    out = subprocess.run(cmd + ["--resume", "--minutes", "0.05"], cwd=tmp_path, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    done = json.loads(out.stdout)
    assert done["frames"] > frames_before
    assert tmp_path / done["run_dir"] == last.parent  # the same run folder, continued
    assert done["published"] == str(tmp_path / "m.pt") and (tmp_path / "m.pt").exists()


@pytest.mark.parametrize("network", ["gru", "mlp"])
def test_memory_observation_variants_train_and_act(tmp_path, network):
    world = make_world("ring", 4, 2, 0.2, 0.8, obs_mode="memory", max_slots=40)
    cfg = DQNConfig(**{**TINY.to_dict(), "network": network})
    res = train(world, cfg, f"abl_{network}", logs_dir=tmp_path, progress=False)
    pol = cw_marl.load_policy(res.model_path)
    # best.pt is the network whose evaluation the run recorded as the best: evaluating it again on the
    # training-time evaluation's episodes gives that return
    again = evaluate(world, pol.batched, cfg.gamma, episodes=cfg.eval_episodes, seed=12345,
                     batch_size=min(cfg.eval_episodes, 4096))
    assert again.mean_return == pytest.approx(res.best_eval, abs=1e-12)
    env = cw_marl.ChaseOrWaitEnv(**pol.env_config)
    obs, _ = env.reset(seed=0)
    pol.reset()  # a new episode (the batched form above shares the policy's memory)
    for _ in range(20):
        action = pol.act(obs)
        assert obs["uav_0"]["action_mask"][action["uav_0"]] == 1  # the PettingZoo form acts legally
        obs, *_ = env.step(action)


@pytest.mark.slow
def test_evaluate_command_json_and_versus_optimal(tmp_path, capsys):
    net = QNetwork(4, TINY)
    path = save_checkpoint(tmp_path / "m.pt", WORLD, TINY, net)
    rc = main(["evaluate", "--model", str(path), "--episodes", "512", "--vs-optimal", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert set(out) >= {"mean_return", "ci95", "episodes", "ratio_to_optimal", "ratio_ci95", "optimal_value_exact"}
    # no policy beats the optimum beyond the Monte Carlo CI
    assert out["episodes"] == 512 and 0 < out["ratio_to_optimal"] <= 1 + out["ratio_ci95"]
    rc = main(["evaluate", "--model", str(tmp_path / "missing.pt"), "--json"])
    assert rc == 2


@pytest.mark.parametrize("network", ["gru", "mlp", "per_user"])
def test_collector_plain_tensor_path_collects_the_rows_of_the_torchrl_policy(network):
    """The collector runs net.exploring's policy on plain tensors (greedy_step, LegalEGreedy.explore); with
    the same random numbers its rows equal those of the same modules driven through TensorDicts."""
    from tensordict.nn import TensorDictSequential

    cfg = DQNConfig(**{**TINY.to_dict(), "network": network, "eps_frames": 2000})
    torch.manual_seed(2)
    net = QNetwork(4, cfg, travel=WORLD.topology.travel)
    rows = []
    for plain in (True, False):
        policy, egreedy = net.exploring(cfg)
        if not plain:  # the same modules, not recognised as net.exploring's: the TensorDict path
            policy = TensorDictSequential(TensorDictSequential(net.greedy), egreedy)
        env = ChaseOrWaitTorchEnv(batch_size=cfg.batch_envs, seed=5, world=WORLD, decision_level=True)
        col = Collector(env, net, policy, cfg.hidden, n_max_of(WORLD), opening_len=cfg.slice_len)
        assert (col.plain_egreedy is not None) == plain
        torch.manual_seed(9)
        out = []
        for _ in range(8):  # 64 decisions: truncations and episode openings included
            out.append(col.collect(8))
            egreedy.step(8 * cfg.batch_envs)
        rows.append(torch.cat(out, dim=1))
    assert 0.1 < float(egreedy.eps) < 0.9  # both greedy and random targets were taken
    assert rows[0]["episode_start"][:, 1:].any()
    assert (rows[0] == rows[1]).all()


@pytest.mark.parametrize("network", ["gru", "mlp"])
def test_plain_tensor_greedy_step_equals_the_torchrl_modules(network):
    """QNetwork.greedy_step (what evaluators and the service run) is net.greedy without TensorDicts."""
    from tensordict import TensorDict

    from cw_marl.learners.dqn import QNetwork, feature_size

    torch.manual_seed(1)
    net = QNetwork(4, DQNConfig(network=network), "local").eval()
    B = 64
    feats, state = torch.rand(B, feature_size(4, "local", previous_position=True)), torch.randn(B, 1, 64)
    first = torch.rand(B, 1) < 0.3
    mask = torch.rand(B, 4) < 0.6
    mask[:, 0] = True
    with torch.no_grad():
        td = net.greedy(TensorDict({"features": feats, "action_mask": mask, "recurrent_state": state,
                                    "is_init": first}, batch_size=[B]))
        action, q, nxt = net.greedy_step(feats, mask, state, first)
    assert torch.equal(td["action"], action)
    assert torch.equal(td["action_value"], q)
    if network == "gru":
        assert torch.equal(td[("next", "recurrent_state")], nxt)


def test_the_default_gradient_steps_per_collection_follow_the_horizon():
    """``updates_per_collect`` left out: 2, or 6 from gamma 0.98 on (``updates_for_gamma``); given: as given.
    Configs and checkpoints hold the number, so a run's settings say what it did."""
    from cw_marl.learners.dqn import updates_for_gamma
    from cw_marl.model.validation import ConfigError

    assert [DQNConfig(gamma=g).updates_per_collect for g in (0.5, 0.9, 0.95, 0.979)] == [2, 2, 2, 2]
    assert [DQNConfig(gamma=g).updates_per_collect for g in (0.98, 0.99, 0.999)] == [6, 6, 6]
    assert DQNConfig(gamma=0.99, updates_per_collect=3).updates_per_collect == 3
    assert DQNConfig.from_dict({"gamma": 0.99}).to_dict()["updates_per_collect"] == 6
    assert DQNConfig.from_dict(DQNConfig(gamma=0.9).to_dict()) == DQNConfig(gamma=0.9)
    assert DQNConfig(**{**DQNConfig(gamma=0.9).to_dict(), "gamma": 0.99, "updates_per_collect": None}
                     ).updates_per_collect == updates_for_gamma(0.99) == 6
    with pytest.raises(ConfigError, match="^updates_per_collect"):
        DQNConfig(updates_per_collect=0).validated()


@pytest.mark.parametrize(("n_step", "clip"), [(1, False), (3, False), (3, True)])
def test_n_step_targets_discount_each_decision_by_the_slots_before_it(n_step, clip):
    """``n_step`` decision-level targets (eq. 12 per decision): decision t's target is
    ``sum_i gamma^(slots of decisions t..t+i-1) r_{t+i}`` over ``i < n`` plus the slots of all ``n`` decisions
    discounting the double-DQN value at ``t + n`` (the online net's greedy legal action, valued by the target
    net), recomputed here element by element from the batch. ``clip_targets`` clamps each target to
    ``[0, R / (1 - gamma)]``: here the target net's values are pushed far above it."""
    from cw_marl.learners.dqn import sequence_q_values, td_loss
    from cw_marl.model.validation import ConfigError

    cfg = DQNConfig(**{**TINY.to_dict(), "n_step": n_step, "gamma": 0.8, "clip_targets": clip})
    net, rb = _filled_replay(cfg)
    torch.manual_seed(1)
    batch = training_batch(rb, None, cfg)
    assert (batch["slots"] > 1).any()  # flights are in it, so the per-decision discount matters
    target = copy_network(net)  # a different target network: the online one picks, the target values
    with torch.no_grad():
        for w in target.parameters():
            w.add_(0.05 * torch.randn_like(w))
        if clip:
            list(target.parameters())[-1].add_(20.0)  # the last layer's bias: every value 20 higher
    loss, _ = td_loss(net, target, batch, cfg)
    with torch.no_grad():
        q = sequence_q_values(net, batch)
        q_target = sequence_q_values(target, batch)
        assert not torch.allclose(q, q_target)
    S, L = batch["reward"].shape
    errors, clipped = [], 0
    for s in range(S):
        for t in range(L - n_step):
            if t < cfg.burn_in and not bool(batch["episode_start"][s, 0]):
                continue
            y, elapsed = 0.0, 0
            for i in range(n_step):
                y += cfg.gamma ** elapsed * float(batch["reward"][s, t + i])
                elapsed += int(batch["slots"][s, t + i])
            legal = batch["action_mask"][s, t + n_step]
            a = int(q[s, t + n_step].masked_fill(~legal, -math.inf).argmax())
            y += cfg.gamma ** elapsed * float(q_target[s, t + n_step, a])
            if clip:
                clipped += y > 1.0 / (1.0 - cfg.gamma)
                y = min(max(y, 0.0), 1.0 / (1.0 - cfg.gamma))
            errors.append((float(q[s, t, int(batch["action"][s, t])]) - y) ** 2)
    assert loss.item() == pytest.approx(sum(errors) / len(errors), rel=1e-4)
    assert (clipped > 0) == clip
    with pytest.raises(ConfigError, match="^n_step"):
        DQNConfig(n_step=0).validated()
    with pytest.raises(ConfigError, match="^burn_in"):
        DQNConfig(slice_len=16, burn_in=12, n_step=4).validated()


def test_exploration_draws_uniformly_among_the_legal_targets_and_keeps_greedy_at_eps_zero():
    """LegalEGreedy: at eps = 1 every legal target of a mask is drawn about equally often and an illegal one
    never; at eps = 0 the action is the greedy one; eps anneals as torchrl's EGreedyModule does."""
    from tensordict import TensorDict

    cfg = DQNConfig(**{**TINY.to_dict(), "eps_start": 1.0, "eps_end": 0.0, "eps_frames": 10})
    net = QNetwork(4, cfg)
    policy, egreedy = net.exploring(cfg)
    B = 20_000
    mask = torch.tensor([[True, False, True, True]]).expand(B, 4).clone()
    td = TensorDict({"features": torch.randn(B, net.encoder.module[0].in_features), "action_mask": mask,
                     "recurrent_state": torch.zeros(B, 1, cfg.hidden), "is_init": torch.ones(B, 1, dtype=torch.bool)},
                    batch_size=[B])
    torch.manual_seed(0)
    counts = torch.bincount(policy(td.clone())["action"], minlength=4).float() / B
    assert counts[1] == 0 and torch.allclose(counts[[0, 2, 3]], torch.full((3,), 1 / 3), atol=0.015)
    from torchrl.modules import EGreedyModule

    reference = EGreedyModule(egreedy.spec, eps_init=1.0, eps_end=0.0, annealing_num_steps=10,
                              action_mask_key="action_mask")
    egreedy.step(3), reference.step(3)  # torchrl's step loops over the frames; ours steps them at once
    assert abs(float(egreedy.eps) - float(reference.eps)) < 1e-6 and abs(float(egreedy.eps) - 0.7) < 1e-6
    egreedy.step(7)  # annealed to eps_end = 0
    assert float(egreedy.eps) == 0.0
    greedy = net.greedy(td.clone())["action"]
    assert torch.equal(policy(td.clone())["action"], greedy) and not greedy.eq(1).any()
