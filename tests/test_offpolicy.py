"""The one training loop (cw_marl/learners/offpolicy.py) for both learners: resume, the final selection,
the budget's bookkeeping, and the checkpoints module it writes for."""

import csv
import json
from pathlib import Path

import pytest
import torch

from cw_marl import checkpoints
from cw_marl.evaluate import evaluate
from cw_marl.learners import offpolicy
from cw_marl.learners.dqn import DQNConfig
from cw_marl.learners.dqn_train import train
from cw_marl.learners.fleet_dqn import FleetDQNConfig
from cw_marl.learners.fleet_train import train_fleet
from cw_marl.model import make_world
from cw_marl.model.validation import ConfigError

SINGLE = (make_world("ring", 4, 2, 0.2, 0.8, max_slots=60),
          DQNConfig(batch_envs=16, replay_frames=4096, slice_len=8, slices_per_batch=8, burn_in=2, opening_slices=2,
                    opening_replay=64, encoder=16, hidden=16, head=16, learning_starts=256, eps_frames=2048,
                    total_frames=4096, eval_every_frames=1024, eval_episodes=64, max_slots=60),
          train)
FLEET = (make_world("ring", 4, 2, 0.2, 0.8, n_uavs=2, share_observations=True),
         FleetDQNConfig(batch_envs=8, replay_frames=4096, slice_len=8, slices_per_batch=8, burn_in=2, encoder=16,
                        hidden=16, head=16, qmix_embed=8, max_slots=30, learning_starts=256, eps_frames=2048,
                        total_frames=4096, eval_every_frames=1024, eval_episodes=64),
         train_fleet)
LEARNERS = pytest.mark.parametrize("learner", [SINGLE, FLEET], ids=["one_uav", "fleet"])


@LEARNERS
def test_resume_continues_a_killed_run_where_it_stopped(learner, tmp_path, monkeypatch):
    """A run killed after its second evaluation resumes from last.pt in its own folder: the counters go on
    from the saved ones (not from zero), the rows of both sessions are in evaluations.csv, and it ends at
    total_frames; a resume with another learner config is refused in one line."""
    world, cfg, fit = learner
    real = offpolicy.evaluate
    calls = {"n": 0}

    def killed_after_two(*a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(offpolicy, "evaluate", killed_after_two)
    with pytest.raises(KeyboardInterrupt):
        fit(world, cfg, "r", logs_dir=tmp_path, progress=False)
    (run_dir,) = (tmp_path / "runs").iterdir()
    saved = torch.load(run_dir / "last.pt", weights_only=True)
    assert saved["frames"] == 2 * cfg.eval_every_frames and saved["updates"] > 0
    monkeypatch.setattr(offpolicy, "evaluate", real)
    with pytest.raises(ConfigError, match="another env or learner config"):
        fit(world, type(cfg)(**{**cfg.to_dict(), "lr": 5e-4}), "r", logs_dir=tmp_path, resume=True, progress=False)
    original = (run_dir / "last.pt").read_bytes()
    torch.save({k: v for k, v in saved.items() if k != "rng"}, run_dir / "last.pt")  # an older writer's file
    with pytest.raises(ConfigError, match=r"lacks \['rng'\]"):
        fit(world, cfg, "r", logs_dir=tmp_path, resume=True, progress=False)
    (run_dir / "last.pt").write_bytes(original)
    res = fit(world, cfg, "r", logs_dir=tmp_path, resume=True, progress=False)
    assert res.run_dir == run_dir and res.frames == cfg.total_frames
    assert res.updates > saved["updates"]
    with (run_dir / "evaluations.csv").open() as f:
        frames = [int(r["frames"]) for r in csv.DictReader(f)]
    assert frames == [1024, 2048, 3072, 4096]
    info = json.loads((run_dir / "run.json").read_text())
    assert info["status"] == "finished" and info["frames"] == cfg.total_frames


@LEARNERS
def test_the_final_selection_works_for_both_learners(learner, tmp_path):
    """``select_top = 2``: best.pt is the best of the two best-evaluated networks and the last one on
    ``select_episodes`` new episodes; evaluating best.pt anew there gives the return selection.csv records."""
    world, cfg, fit = learner
    cfg = type(cfg)(**{**cfg.to_dict(), "select_top": 2, "select_episodes": 200})
    res = fit(world, cfg, "s", logs_dir=tmp_path, progress=False)
    with (res.run_dir / "selection.csv").open() as f:
        rows = list(csv.DictReader(f))
    chosen = [r for r in rows if r["chosen"] == "1"]
    assert 2 <= len(rows) <= 3 and len(chosen) == 1
    assert float(chosen[0]["select_return"]) == max(float(r["select_return"]) for r in rows)
    best = checkpoints.load(res.run_dir / "best.pt")
    again = evaluate(best.world, best.batched, cfg.gamma, episodes=200, seed=offpolicy.SELECT_SEED, batch_size=200)
    assert again.mean_return == pytest.approx(float(chosen[0]["select_return"]), abs=1e-12)


@LEARNERS
def test_weight_average_keeps_the_exponential_average_of_the_online_weights(learner, tmp_path, monkeypatch):
    """``weight_average = w``: after update ``U`` the kept network is ``w^U theta_0 + sum_k (1 - w) w^(U - k)
    theta_k`` of the online weights ``theta_k`` after each step, recomputed here from those weights; best.pt
    holds it at the update its evaluation was made, last.pt both networks, and evaluating best.pt gives the
    evaluation it recorded. A resume of a run recorded before the setting existed is accepted."""
    world, cfg, fit = learner
    w = 0.9
    cfg = type(cfg)(**{**cfg.to_dict(), "weight_average": w})
    assert 1.0 - w != cfg.tau  # the recorder below tells the target's update from the average's by its rate
    thetas: list[dict] = []
    real_copy, real_update = offpolicy.copy_network, offpolicy.soft_update

    def copy_first(net):
        if not thetas:
            thetas.append({k: v.detach().double().clone() for k, v in net.state_dict().items()})
        return real_copy(net)

    def record(target, online, tau):
        if tau == cfg.tau:  # the target's update, right after each optimiser step
            thetas.append({k: v.detach().double().clone() for k, v in online.state_dict().items()})
        real_update(target, online, tau)

    monkeypatch.setattr(offpolicy, "copy_network", copy_first)
    monkeypatch.setattr(offpolicy, "soft_update", record)
    res = fit(world, cfg, "a", logs_dir=tmp_path, progress=False)

    def average(updates: int) -> dict:
        out = {k: v.clone() for k, v in thetas[0].items()}
        for theta in thetas[1:updates + 1]:
            for k in out:
                if out[k].is_floating_point():
                    out[k] = w * out[k] + (1.0 - w) * theta[k]
        return out

    last = torch.load(res.run_dir / "last.pt", weights_only=True)
    assert last["updates"] == len(thetas) - 1 > 0
    for k, v in average(last["updates"]).items():
        torch.testing.assert_close(last["averaged"][k].double(), v, rtol=1e-5, atol=1e-6)
    moved = [k for k, v in last["model"].items() if v.is_floating_point() and not torch.allclose(
        v.double(), last["averaged"][k].double(), atol=1e-4)]
    assert moved  # the online network is not the average
    best_blob = torch.load(res.run_dir / "best.pt", weights_only=True)
    for k, v in average(best_blob["updates"]).items():
        torch.testing.assert_close(best_blob["model"][k].double(), v, rtol=1e-5, atol=1e-6)
    best = checkpoints.load(res.run_dir / "best.pt")
    again = evaluate(best.world, best.batched, cfg.gamma, episodes=cfg.eval_episodes, seed=offpolicy.EVAL_SEED,
                     batch_size=cfg.eval_episodes)
    assert again.mean_return == pytest.approx(best_blob["best_eval"], abs=1e-9)

    # a run recorded before weight_average existed resumes (as an average-free run), not "another config"
    plain = type(cfg)(**{**cfg.to_dict(), "weight_average": 0.0, "total_frames": 2048})
    monkeypatch.setattr(offpolicy, "copy_network", real_copy)
    monkeypatch.setattr(offpolicy, "soft_update", real_update)
    first = fit(world, plain, "old", logs_dir=tmp_path, progress=False)
    info = json.loads((first.run_dir / "run.json").read_text())
    blob = torch.load(first.run_dir / "last.pt", weights_only=True)
    for recorded in (info["learner"], blob["learner"]):
        del recorded["weight_average"]
    (first.run_dir / "run.json").write_text(json.dumps(info))
    torch.save(blob, first.run_dir / "last.pt")
    longer = type(cfg)(**{**plain.to_dict(), "total_frames": 3072})
    with pytest.raises(ConfigError, match="another env or learner config"):  # total_frames differs
        fit(world, longer, "old", logs_dir=tmp_path, resume=True, progress=False)
    again = fit(world, plain, "old", logs_dir=tmp_path, resume=True, progress=False)
    assert again.run_dir == first.run_dir


@LEARNERS
def test_run_json_records_the_budget_for_both_learners(learner, tmp_path):
    """Both learners record wall and CPU seconds and the clock; ``minutes`` stops either of them."""
    world, cfg, fit = learner
    res = fit(world, type(cfg)(**{**cfg.to_dict(), "total_frames": 10_000_000, "eval_every_frames": 10_000_000}),
              "b", logs_dir=tmp_path, minutes=0.05, progress=False, clock="cpu")
    info = json.loads((res.run_dir / "run.json").read_text())
    assert res.stopped_by == "minutes" and 0 < res.frames < 10_000_000
    assert info["clock"] == "cpu" and info["cpu_seconds"] > 0 and info["seconds"] > 0
    assert info["cpu_seconds"] < 0.05 * 60 + 30  # the budget plus one collection and the final evaluation


def test_checkpoints_table_refuses_unknown_formats_and_versions(tmp_path):
    """One table decides what a file is: a foreign dict, a known format of another version, and a file that
    is no checkpoint are each refused in one line naming the file."""
    torch.save({"format": "someone-else", "model": {}}, tmp_path / "foreign.pt")
    torch.save({"format": "cw-marl-dqn", "format_version": 99, "world": {}, "learner": {}, "model": {}},
               tmp_path / "future.pt")
    (tmp_path / "text.pt").write_text("not a checkpoint")
    for name, match in (("foreign.pt", "not a cw-marl checkpoint"), ("future.pt", "format version 99"),
                        ("text.pt", "not a readable cw-marl checkpoint")):
        with pytest.raises(ConfigError, match=match) as err:
            checkpoints.load(tmp_path / name)
        assert name in str(err.value) and "\n" not in str(err.value)


def test_load_policy_loads_a_fleet_too():
    """``cw_marl.load_policy`` loads any checkpoint: the shipped fleet acts for every UAV."""
    import cw_marl

    pol = cw_marl.load_policy(Path(__file__).resolve().parents[1] / "models" / "fleet_ring32_m4.pt")
    assert pol.kind == "fleet_dqn" and pol.n_uavs == 4 and pol.gamma == 0.9
    env = cw_marl.ChaseOrWaitEnv(**pol.env_config)
    obs, _ = env.reset(seed=0)
    actions = pol.act(obs)
    assert sorted(actions) == [f"uav_{m}" for m in range(4)]
    assert all(obs[a]["action_mask"][t] == 1 for a, t in actions.items())
