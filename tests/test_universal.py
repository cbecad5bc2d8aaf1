"""The universal network (issue 32): trained over a range of worlds, run on any world at any discount."""

import json
import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import cw_marl
from cw_marl import checkpoints, registry
from cw_marl.cli import main
from cw_marl.evaluate import evaluate
from cw_marl.learners import dqn_policy
from cw_marl.learners.dqn import DQNConfig, QNetwork
from cw_marl.learners.dqn_policy import RecurrentMemory, greedy_step, save_checkpoint
from cw_marl.learners.universal import (
    UniversalConfig,
    WorldRange,
    outside_range,
    train_universal,
    validation_set,
)
from cw_marl.model import make_world
from cw_marl.model.validation import ConfigError

#: a universal run small enough for a test: 4 worlds of 3-12 users at once, 8 copies each
TINY = UniversalConfig(batch_envs=32, pool_worlds=4, steps_per_collect=8, slice_len=16, burn_in=0,
                       slices_per_batch=8, opening_slices=4, opening_replay=64, replay_frames=8192,
                       learning_starts=768, world_frames=1024, total_frames=3072, eval_every_frames=3072,
                       eval_episodes=16, validation_worlds=2, validation_max_users=6, n_max=12, max_slots=40,
                       eps_frames=2000)


@pytest.fixture(scope="module")
def universal_ckpt(tmp_path_factory):
    res = train_universal(TINY, run="u", logs_dir=tmp_path_factory.mktemp("ulogs"), progress=False)
    return res.model_path


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_world_range_draws_stay_inside_the_range(seed):
    r = WorldRange(n_min=3, n_max=40, travel_max=3, gammas=(0.9, 0.99))
    world, gamma, about = r.draw(np.random.default_rng(seed))
    assert 3 <= world.n_users <= 40 and about["n_users"] == world.n_users
    assert 1 <= world.topology.travel.max() <= 3
    assert gamma in (0.9, 0.99) and about["topology"] in r.topologies
    assert (world.activity.q > world.activity.p).all()
    assert outside_range({"n_min": 3, "n_max": 40, "travel_max": 3, "gammas": [0.9, 0.99]}, world, gamma) == []


def test_bad_universal_settings_are_refused_naming_the_field():
    for change, field in (({"batch_envs": 30}, "batch_envs"), ({"learning_starts": 10}, "learning_starts"),
                          ({"topologies": ("torus",)}, "topologies"), ({"network": "gru"}, "belief"),
                          ({"n_max": 2}, "n_max"), ({"gammas": (1.0,)}, "gammas")):
        with pytest.raises(ConfigError, match=field):
            UniversalConfig(**{**TINY.to_dict(), **change}).validated()


def test_a_view_on_another_world_shares_the_layers_and_reads_that_world():
    cfg = DQNConfig(network="belief", value_unit=True)
    a = make_world("ring", 5, 2)
    base = QNetwork(5, cfg, travel=a.topology.travel, activity=(a.activity.p, a.activity.q))
    b = make_world("complete", 9, 3, reward=2.0)
    view = base.on_world(b, 0.99)
    assert {id(p) for p in view.parameters()} == {id(p) for p in base.parameters()}
    assert view.per_user.gamma == 0.99 and view.per_user.value_scale == pytest.approx(2.0 / 0.01)
    assert view.per_user.travel.shape == (9, 9)
    with pytest.raises(ConfigError, match="sized by its world"):
        QNetwork(5, DQNConfig(network="gru")).on_world(b, 0.9)


def test_dueling_head_value_on_the_return_scale_advantages_on_the_reward_scale():
    # Q_i = R / (1 - gamma) v + R (a_i - mean of the legal a): the legal targets' mean Q is the value on the
    # scale of a return, and the gaps between targets do not grow with the horizon
    w = make_world("ring", 6, 2, p=0.2, q=0.8, reward=2.0)
    torch.manual_seed(0)
    net = QNetwork(6, DQNConfig(network="belief", value_unit=True, dueling=True, gamma=0.99), travel=w.topology.travel,
                   activity=(w.activity.p, w.activity.q), reward=2.0)
    pu = net.per_user
    assert pu.value_scale == pytest.approx(2.0 / 0.01) and pu.advantage_scale == pytest.approx(2.0)
    feats = torch.zeros(3, pu.layout.size + 1 + 6)
    feats[:, 0] = 1.0
    mask = torch.tensor([[True, True, False, False, False, True]] * 3)
    state, init = torch.zeros(3, *pu.state_shape), torch.ones(3, 1, dtype=torch.bool)
    with torch.no_grad():
        pu.value[-1].weight.zero_()
        pu.value[-1].bias.fill_(0.5)
        q, _ = pu(feats, mask, state, init)
        assert q[mask].reshape(3, 3).mean(-1) == pytest.approx(torch.full((3,), 0.5 * 200.0), rel=1e-5)
        gaps = q[:, 0] - q[:, 1]
        pu.head[-1].weight.mul_(2.0)
        pu.head[-1].bias.mul_(2.0)
        assert (pu(feats, mask, state, init)[0][:, 0] - pu(feats, mask, state, init)[0][:, 1]) == pytest.approx(
            2.0 * gaps, rel=1e-4, abs=1e-5)
    with pytest.raises(ConfigError, match="dueling"):
        QNetwork(6, DQNConfig(network="gru", dueling=True))
    other = QNetwork(6, DQNConfig(network="belief", value_unit=True), travel=w.topology.travel,
                     activity=(w.activity.p, w.activity.q))
    with pytest.raises(ConfigError, match="dueling"):
        other.per_user.share_layers(pu)


def test_route_values_are_head_for_best_scores_by_first_hop():
    # line 0-1-2-3-4-5, 2 slots an edge, UAV over user 2: target 1 leads to users 0 and 1, target 3 to 3, 4, 5;
    # each user's value of flying there and staying for ever (HeadForBest's, in units of R / (1 - gamma))
    w = make_world("line", 6, 2, p=0.1, q=0.8)
    g = 0.95
    net = QNetwork(6, DQNConfig(network="belief", value_unit=True, route_value=True, gamma=g),
                   travel=w.topology.travel, activity=(w.activity.p, w.activity.q))
    b = np.array([0.1, 0.2, 0.9, 0.3, 0.5, 0.6])
    b_h, lam = 0.1 / 0.3, 0.7
    d = 2.0 * np.abs(np.arange(6) - 2)
    v = g ** d * (b_h + (1 - g) * (lam ** d * (b - b_h)) / (1 - g * lam))
    want = np.array([0.0, v[:2].max(), v[2], v[3:].max(), 0.0, 0.0])
    got = net.per_user._route_values(torch.tensor([2]), torch.tensor(b[None], dtype=torch.float32), g)
    np.testing.assert_allclose(got[0].numpy(), want, rtol=1e-5)
    with pytest.raises(ConfigError, match="route_value"):
        DQNConfig(network="gru", route_value=True).validated()


def test_balanced_loss_divides_each_discount_by_its_own_running_mean(tmp_path):
    from cw_marl.learners.universal import UniversalAlgorithm, representative_world

    cfg = TINY.validated()
    algo = UniversalAlgorithm(representative_world(cfg), cfg)
    algo.start(env_seed=0, frames=0)
    target = QNetwork(algo.world.n_users, cfg.dqn_config(), travel=algo.world.topology.travel,
                      activity=(algo.world.activity.p, algo.world.activity.q))
    while min((r.steps for r in algo.replays.values()), default=0) < cfg.slice_len + cfg.steps_per_collect:
        algo.collect(0)
    level = {}  # kept here from the unbalanced losses: the first batch of a discount sets it, then a running mean
    for _ in range(12):
        before = dict(algo.loss_level)
        loss, info = algo.loss(target)
        (key,) = [k for k in algo.loss_level if algo.loss_level[k] != before.get(k)]
        now = info["loss_unbalanced"]
        level[key] = now if key not in level else 0.99 * level[key] + 0.01 * now
        assert float(loss.detach()) == pytest.approx(now / level[key], rel=1e-5)
    assert {g for g, _ in level} <= set(cfg.gammas) and {e for _, e in level} == {False}


def test_value_unit_q_values_scale_with_the_reward_and_keep_the_greedy_action(universal_ckpt):
    # a reward R multiplies every return by R, so the value of every action too; the greedy policy is the same
    w1 = make_world("line", 12, 2, p=0.1, q=0.9)
    w2 = make_world("line", 12, 2, p=0.1, q=0.9, reward=3.0)
    ev = [evaluate(w, cw_marl.load_policy(universal_ckpt, world=w, gamma=0.95).batched, 0.95, episodes=64, seed=3)
          for w in (w1, w2)]
    assert ev[1].mean_return == pytest.approx(3.0 * ev[0].mean_return, rel=1e-6)


def test_zero_shot_on_any_world_acts_for_the_given_discount(universal_ckpt):
    world = make_world("geometric", 11, graph_seed=4)
    pol = cw_marl.load_policy(universal_ckpt, world=world, gamma=0.99)
    assert pol.gamma == 0.99 and pol.world.n_users == 11
    assert pol.net.per_user.gamma == 0.99
    ev = evaluate(world, pol.batched, 0.99, episodes=32, seed=0)
    assert 0 < ev.mean_return <= 1 / (1 - 0.99)
    # the default discount is the checkpoint's own learner gamma
    assert cw_marl.load_policy(universal_ckpt, world=world).gamma == TINY.gamma


def test_outside_the_trained_range_it_runs_with_one_warning_per_field(universal_ckpt):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cw_marl.load_policy(universal_ckpt, world=make_world("ring", 20, 6), gamma=0.5)
    notes = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
    assert len(notes) == 3 and all("\n" not in n for n in notes)
    for field in ("n_users: 20 outside the trained range [3, 12]", "travel_slots: 6", "gamma: 0.5"):
        assert any(field in n for n in notes), (field, notes)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cw_marl.load_policy(universal_ckpt, world=make_world("ring", 8, 2), gamma=0.95)  # inside: silent
    with pytest.raises(ConfigError, match="gamma"):
        cw_marl.load_policy(universal_ckpt, world=make_world("ring", 8, 2), gamma=1.5)


def test_chunked_per_user_step_equals_one_pass(universal_ckpt, monkeypatch):
    world = make_world("ring", 12, 2)
    pol = cw_marl.load_policy(universal_ckpt, world=world, gamma=0.9).batched
    B = 37
    rng = np.random.default_rng(0)
    pos = rng.integers(0, 12, B)
    obs = np.zeros((B, pol.net.per_user.layout.size), np.float32)
    obs[np.arange(B), pos] = 1.0
    mask = np.zeros((B, 12), bool)
    mask[np.arange(B), pos] = True
    mask[np.arange(B), (pos + 1) % 12] = True
    mask[np.arange(B), (pos - 1) % 12] = True
    deciding = rng.random(B) < 0.7
    memory = RecurrentMemory.fresh(B, pol.hidden_size, 12, pol.state_shape)
    monkeypatch.setattr(dqn_policy, "PER_USER_CHUNK_ROWS", 12 * 5)  # chunks of 5 copies
    action, q, _ = greedy_step(pol.step, obs, mask, pos, deciding, memory)
    feats = dqn_policy.features(torch.from_numpy(obs), memory.elapsed, pol.n_max, "local", memory.previous)
    with torch.no_grad():
        a_ref, q_ref, _ = pol.net.greedy_step(feats, torch.from_numpy(mask), memory.state, memory.first)
    assert (action[deciding] == a_ref.numpy()[deciding]).all()
    assert np.allclose(q, q_ref.numpy(), atol=1e-6)


def test_registry_universal_is_the_shipped_model_or_unavailable(universal_ckpt, tmp_path, monkeypatch):
    world = make_world("line", 10, 1)
    monkeypatch.setattr(checkpoints, "shipped_models", lambda: tmp_path)
    with pytest.raises(registry.PolicyUnavailableError, match="universal.pt"):
        registry.make_policy("universal", world, 0.9, registry.PolicySettings())
    (tmp_path / registry.UNIVERSAL_MODEL).write_bytes(universal_ckpt.read_bytes())
    policy, detail = registry.make_policy("universal", world, 0.95, registry.PolicySettings())
    assert "zero-shot" in detail and policy.net.per_user.gamma == 0.95
    with pytest.raises(registry.PolicyUnavailableError, match="one UAV"):
        registry.make_policy("universal", make_world("ring", 6, n_uavs=2), 0.9, registry.PolicySettings())
    # by name in the commands: a compare row and an inspect recording
    rc = main(["compare", "--topology", "line", "--n-users", "6", "--policies", "universal,myopic", "--episodes", "64",
               "--out", str(tmp_path / "cmp"), "--json"])
    assert rc == 0
    rc = main(["inspect", "--policy", "universal", "--topology", "ring", "--n-users", "5", "--slots", "10",
               "--out", str(tmp_path / "u.rrd"), "--json"])
    assert rc == 0 and (tmp_path / "u.rrd").is_file()


def test_evaluate_and_inspect_fly_the_checkpoint_on_the_given_world(universal_ckpt, tmp_path, capsys):
    rc = main(["evaluate", "--model", str(universal_ckpt), "--topology", "grid", "--grid", "3x4",
               "--gamma", "0.95", "--episodes", "64", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["gamma"] == 0.95
    rc = main(["inspect", "--model", str(universal_ckpt), "--topology", "line", "--n-users", "9", "--gamma", "0.9",
               "--slots", "20", "--out", str(tmp_path / "u.rrd"), "--json"])
    assert rc == 0 and (tmp_path / "u.rrd").is_file()
    rc = main(["evaluate", "--model", str(universal_ckpt), "--topology", "ring", "--n-users", "20", "--episodes", "16",
               "--json"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 0 and len(err) == 1 and err[0].startswith("cw-marl evaluate: warning: ") and "n_users: 20" in err[0]
    rc = main(["evaluate", "--model", str(universal_ckpt), "--topology", "ring", "--n-users", "1", "--json"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "n_users" in err[0]


def test_train_init_fine_tunes_from_the_weights_and_refuses_what_cannot(universal_ckpt, tmp_path, capsys):
    from cw_marl.learners.dqn_train import resolve_options, train

    logs = tmp_path / "logs"

    name, world, cfg = resolve_options(None, {"topology": "ring", "n_users": 7, "gamma": 0.95}, init=universal_ckpt)
    assert cfg.network == "belief" and cfg.value_unit and cfg.eps_start == 0.1
    small = DQNConfig(**{**cfg.to_dict(), "batch_envs": 16, "learning_starts": 256, "replay_frames": 4096,
                         "slice_len": 16, "burn_in": 0, "slices_per_batch": 8, "total_frames": 1024,
                         "eval_every_frames": 512, "eval_episodes": 32, "opening_replay": 64})
    res = train(world, small, "ft", logs_dir=logs, progress=False, init=universal_ckpt)
    rows = (res.run_dir / "evaluations.csv").read_text().splitlines()
    assert rows[1].startswith("0,")  # the starting weights are evaluated before the first update
    start = float(rows[1].split(",")[4])
    assert res.best_eval >= start
    with pytest.raises(ConfigError, match="network"):
        resolve_options(None, {"topology": "ring", "n_users": 7, "network": "gru"}, init=universal_ckpt)
    gru_world = make_world("ring", 4, 2)
    gru = save_checkpoint(tmp_path / "gru.pt", gru_world, DQNConfig(network="gru"), QNetwork(4, DQNConfig()))
    rc = main(["train", "--init", str(gru), "--topology", "ring", "--n-users", "6", "--minutes", "0.1",
               "--no-optimum", "--json"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--init" in err[0] and "do not fit" in err[0]
    rc = main(["train", "--init", str(universal_ckpt), "--resume", "--topology", "ring", "--n-users", "6",
               "--json"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "--resume" in err[0]


def test_a_universal_run_resumes_where_it_stopped(tmp_path):
    cfg = UniversalConfig(**{**TINY.to_dict(), "total_frames": 1536, "eval_every_frames": 1536})
    first = train_universal(cfg, run="r", logs_dir=tmp_path, progress=False)
    more = UniversalConfig(**{**cfg.to_dict(), "total_frames": 3072})
    with pytest.raises(ConfigError, match="another env or learner config"):
        train_universal(more, run="r", logs_dir=tmp_path, progress=False, resume=True)
    again = train_universal(cfg, run="r", logs_dir=tmp_path, progress=False, resume=True)
    assert again.run_dir == first.run_dir and again.frames == first.frames  # nothing left to train
    blob = checkpoints.read(first.model_path)
    assert blob["universal"]["n_max"] == 12 and blob["world"] == validation_set(cfg)[0][0].env_kwargs()


def test_a_run_resumed_under_another_score_starts_its_best_afresh(tmp_path):
    # a checkpoint scored as a mean return (an older run) and resumed by the universal learner, whose score is
    # a fraction of the best baseline: the two scales are not compared, the first new evaluation is the best
    cfg = UniversalConfig(**{**TINY.to_dict(), "eval_every_frames": 1536})
    first = train_universal(cfg, run="s", logs_dir=tmp_path, progress=False)
    assert checkpoints.read(first.model_path)["score"] == "fraction_of_best_baseline"
    last = first.run_dir / "last.pt"
    blob = torch.load(last, weights_only=False)
    blob.update(score="return", best_eval=1e9, frames=1536)
    torch.save(blob, last)
    again = train_universal(cfg, run="s", logs_dir=tmp_path, progress=False, resume=True)
    best = checkpoints.read(again.model_path)
    assert best["best_eval"] < 1e9 and best["frames"] == 3072 and best["score"] == "fraction_of_best_baseline"


def test_validation_worlds_cover_the_topologies_and_discounts():
    cfg = UniversalConfig(validation_worlds=6)
    got = validation_set(cfg)
    assert {a["topology"] for _, _, a in got} == set(cfg.topologies)
    assert {g for _, g, _ in got} == set(cfg.gammas)
    assert all(w.n_users <= cfg.validation_max_users for w, _, _ in got)


def test_a_served_universal_session_names_its_world_and_acts_like_load_policy(universal_ckpt, tmp_path):
    import shutil

    from cw_marl.client import PolicyClient, PolicyServiceError
    from cw_marl.serve.app import ServeSettings, create_app
    from tests.test_serve import running

    models = tmp_path / "models"
    models.mkdir()
    shutil.copy(universal_ckpt, models / "universal.pt")
    shutil.copy(checkpoints.resolve("ring4_hetero"), models / "ring4_hetero.pt")
    spec = {"topology": "line", "n_users": 9, "travel_slots": 2, "p": 0.15, "q": 0.85, "gamma": 0.95}
    local = cw_marl.load_policy(universal_ckpt, world=make_world("line", 9, 2, p=0.15, q=0.85), gamma=0.95)
    env = cw_marl.ChaseOrWaitEnv(**local.env_config)
    with running(create_app(ServeSettings(models_dir=models))) as url, PolicyClient(url) as client:
        assert {m["name"]: m["universal"] for m in client.models()} == {"ring4_hetero": False, "universal": True}
        remote = client.session("universal", world=spec)
        obs, _ = env.reset(seed=1)
        local.reset()
        for _ in range(30):
            a = local.act(obs)
            assert remote.act(obs) == a
            obs, *_ = env.step(a)
        for body, field in (({"model": "universal"}, "world"),
                            ({"model": "universal", "world": {**spec, "n_users": 1}}, "n_users"),
                            ({"model": "universal", "world": {**spec, "n_users": 600}}, "n_users must be <= 512"),
                            ({"model": "universal", "world": {**spec, "colour": 1}}, "colour"),
                            ({"model": "universal", "world": {**spec, "gamma": 1.2}}, "gamma"),
                            ({"model": "ring4_hetero", "world": spec}, "world")):
            with pytest.raises(PolicyServiceError) as err:
                client.request("POST", "/v1/sessions", body)
            assert err.value.status == 422 and field in str(err.value), (body, str(err.value))
        out = client.request("POST", "/v1/sessions", {"model": "universal", "world": {**spec, "n_users": 20}})
        assert len(out["warnings"]) == 1 and out["warnings"][0].startswith("n_users: 20 outside")


@pytest.mark.slow
def test_ray_collectors_two_actors_and_a_killed_one_is_replaced(tmp_path):
    ray = pytest.importorskip("ray")
    from cw_marl.learners import offpolicy
    from cw_marl.learners.universal import UniversalAlgorithm, representative_world

    made = []

    class KillsAnActor(UniversalAlgorithm):
        calls = 0

        def collect(self, frames):
            KillsAnActor.calls += 1
            if KillsAnActor.calls == 3:
                ray.kill(self.actors[0])
            return super().collect(frames)

    def algorithm(world, cfg):
        made.append(KillsAnActor(world, cfg, collectors=2))
        return made[-1]

    try:
        res = offpolicy.run(algorithm, representative_world(TINY), TINY, "ray", logs_dir=tmp_path, progress=False)
    finally:
        for a in made:
            a.close()
        ray.shutdown()
    assert made[0].replaced_actors == 1 and res.frames >= TINY.total_frames and res.updates > 0
    assert {k.split(".")[0] for k in made[0].replays} == {"actor0", "actor1"}  # the new actor's worlds train too
    assert np.isfinite(res.best_eval)


def test_the_zero_shot_worlds_cover_the_design_and_small_ones_are_solvable():
    import importlib.util
    from pathlib import Path

    script = Path(__file__).parents[1] / "train" / "universal.py"
    spec = importlib.util.spec_from_file_location("universal_study", script)
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    worlds = study.zero_shot_worlds()
    assert len(worlds) == 24
    assert min(w["n_users"] for w in worlds) == 3 and max(w["n_users"] for w in worlds) == 128
    assert {w["topology"] for w in worlds} == set(UniversalConfig().topologies)
    assert {w["gamma"] for w in worlds} == {0.9, 0.95, 0.99} and {w["recipe"] for w in worlds} == {"mixture", "uniform"}
    small = [w for w in worlds if w["n_users"] <= 5]
    assert len(small) == 8
    for w in small:  # each has an exact optimum within the solver's budget
        registry.optimal_cap(w["world"])
    # never a validation world
    val = {json.dumps(w.env_kwargs(), sort_keys=True) for w, _, _ in validation_set(UniversalConfig())}
    assert not val & {json.dumps(w["world"].env_kwargs(), sort_keys=True) for w in worlds}


def test_a_run_from_init_counts_its_parents_training_time(universal_ckpt, tmp_path, monkeypatch):
    import argparse
    import importlib.util
    from pathlib import Path

    script = Path(__file__).parents[1] / "train" / "universal.py"
    spec = importlib.util.spec_from_file_location("universal_publish", script)
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    cfg = UniversalConfig(**{**TINY.to_dict(), "n_step": 2, "total_frames": 1536, "eval_every_frames": 1536})
    child = train_universal(cfg, run="c", logs_dir=tmp_path, progress=False, init=universal_ckpt)
    parent_dir = Path(universal_ckpt).parent
    info = json.loads((child.run_dir / "run.json").read_text())
    assert info["init"] == str(universal_ckpt) and info["training_seconds"] == pytest.approx(child.seconds, abs=0.1)
    again = train_universal(cfg, run="c", logs_dir=tmp_path, progress=False, resume=True)  # nothing left to train
    resumed = json.loads((again.run_dir / "run.json").read_text())
    assert resumed["training_seconds"] == pytest.approx(info["training_seconds"] + again.seconds, abs=0.2)
    chain = study.lineage(child.run_dir)
    assert [d for d, _ in chain] == [parent_dir, child.run_dir]
    command = study.run_command(chain[-1][1])
    assert f"--init {universal_ckpt}" in command and "--set n_step=2" in command
    monkeypatch.setattr(study, "TRAINING_BUDGET_SECONDS", 0)
    with pytest.raises(SystemExit, match="over the budget"):
        study.cmd_publish(argparse.Namespace(run=str(child.run_dir), out=tmp_path))


def test_heldout_scores_each_world_against_its_best_baseline(universal_ckpt, capsys):
    import importlib.util
    from dataclasses import replace
    from pathlib import Path

    from cw_marl.learners.universal import reference_return

    script = Path(__file__).parents[1] / "train" / "universal.py"
    spec = importlib.util.spec_from_file_location("universal_heldout", script)
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    with pytest.raises(SystemExit) as exc:  # the training's own validation seed is not held out
        study.main(["heldout", "--model", str(universal_ckpt), "--seed", "31337"])
    assert exc.value.code == 2 and "validation seed" in capsys.readouterr().err
    study.main(["heldout", "--model", str(universal_ckpt), "--worlds", "2", "--episodes", "8", "--seed", "5", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert out["worlds"] == 2 and len(out["rows"]) == 2
    assert out["below_97"] == sum(r["fraction"] < 0.97 for r in out["rows"])
    cfg = UniversalConfig.from_dict(study.RECIPE)
    for world, gamma, about in validation_set(replace(cfg, validation_worlds=2), seed=5):
        row = next(r for r in out["rows"] if r["topology"] == about["topology"] and r["gamma"] == gamma)
        assert row["best_baseline"] == pytest.approx(reference_return(world, gamma, 8, 5))
        assert row["baselines"][row["best_name"]] == row["best_baseline"] == max(row["baselines"].values())
        assert sorted(row["baselines"]) == ["always_move", "always_stay", "head_for_best", "myopic", "whittle"]
        policy = checkpoints.load(universal_ckpt, world, gamma).batched
        assert row["universal"] == pytest.approx(evaluate(world, policy, gamma, episodes=8, seed=5).mean_return)
        # the start value through the PettingZoo path: the loaded policy's Q-values at the env's first step
        from cw_marl.envs.pettingzoo_env import parallel_env

        loaded = cw_marl.load_policy(universal_ckpt, world=world, gamma=gamma)
        env = parallel_env(**{**world.env_kwargs(), **loaded.env_config})
        obs, _ = env.reset(seed=0)
        loaded.reset()
        loaded.act(obs)
        assert row["start_value"] == pytest.approx(float(np.max(loaded.last_q_values)), rel=1e-5)
    # a rule in place of the model, on the validation seed itself: its fraction of the best of the five
    study.main(["heldout", "--policy", "myopic", "--worlds", "2", "--episodes", "8", "--seed", "31337", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert out["model"] == "myopic" and len(out["rows"]) == 2
    for row in out["rows"]:
        assert row["universal"] == row["baselines"]["myopic"] and row["start_value"] is None
        assert row["fraction"] == pytest.approx(row["baselines"]["myopic"] / max(row["baselines"].values()))
    with pytest.raises(SystemExit) as exc:
        study.main(["heldout", "--policy", "nope"])
    assert exc.value.code == 2 and "--policy" in capsys.readouterr().err


def test_the_final_selection_scores_candidates_on_worlds_of_its_own_capped_at_the_best(tmp_path):
    # select_top with selection_worlds: the candidates are re-scored on worlds of SELECTION_SEED (not the
    # validation's), each world's fraction of its best baseline capped at 1; best.pt is the best of them there
    from cw_marl.learners.offpolicy import SELECT_SEED
    from cw_marl.learners.world_range import SELECTION_SEED
    from cw_marl.policies.baselines import AlwaysMove, AlwaysStay, HeadForBest
    from cw_marl.policies.index import Myopic, Whittle

    cfg = UniversalConfig(**{**TINY.to_dict(), "eval_every_frames": 1536, "select_top": 2, "select_episodes": 16,
                             "selection_worlds": 3})
    res = train_universal(cfg, run="sel", logs_dir=tmp_path, progress=False)
    rows = (res.run_dir / "selection.csv").read_text().splitlines()[1:]
    scores = [float(r.split(",")[3]) for r in rows]
    chosen = [int(r.split(",")[-1]) for r in rows]
    assert len(rows) >= 2 and sum(chosen) == 1 and scores[chosen.index(1)] == max(scores)
    worlds = validation_set(UniversalConfig(**{**cfg.to_dict(), "validation_worlds": 3}), seed=SELECTION_SEED)
    assert [w.env_kwargs() for w, _, _ in worlds[:2]] != [w.env_kwargs() for w, _, _ in validation_set(cfg)]
    fractions = []
    for world, gamma, _ in worlds:  # the chosen network, scored here from its file and the baselines themselves
        policy = checkpoints.load(res.model_path, world, gamma).batched
        got = evaluate(world, policy, gamma, episodes=16, seed=SELECT_SEED).mean_return
        best = max(evaluate(world, b, gamma, episodes=16, seed=SELECT_SEED).mean_return
                   for b in (Myopic(gamma), Whittle(gamma), HeadForBest(gamma), AlwaysStay(), AlwaysMove()))
        fractions.append(min(got / best, 1.0))
    assert checkpoints.read(res.model_path)["select_return"] == pytest.approx(np.mean(fractions), rel=1e-4)
    assert max(scores) <= 1.0
    with pytest.raises(ConfigError, match="selection_worlds"):
        UniversalConfig(**{**TINY.to_dict(), "selection_worlds": -1}).validated()


@pytest.mark.parametrize("topology, n", [("line", 6), ("complete", 5)])
def test_index_score_inputs_are_the_index_baselines_scores(topology, n):
    # index_scores: two inputs per target, the myopic and the Whittle baselines' own scores of it
    # (cw_marl.policies.index, independent code on the core's state), at every decision of real episodes
    from cw_marl.learners.dqn_policy import DQNBatchedPolicy
    from cw_marl.learners.networks import PerUserQ
    from cw_marl.policies.index import Myopic, Whittle

    g = 0.95
    w = make_world(topology, n, 2, p=[0.1, 0.3, 0.05, 0.2, 0.4, 0.02][:n], q=[0.8, 0.6, 0.95, 0.5, 0.9, 0.99][:n])
    net = QNetwork(n, DQNConfig(network="belief", value_unit=True, route_value=True, index_scores=True, gamma=g),
                   travel=w.topology.travel, activity=(w.activity.p, w.activity.q))
    seen_inputs = []
    inner = PerUserQ._memory_inputs

    def recording(self, feats, mask, memory):
        x, mem = inner(self, feats, mask, memory)
        seen_inputs.append(x[-2:].detach().numpy())
        return x, mem

    class Probe(DQNBatchedPolicy):
        checked = 0

        def act(self, core):
            want = np.stack([Myopic(g).scores(core)[:, 0], Whittle(g).scores(core)[:, 0]])   # [2, B, N]
            out = super().act(core)
            deciding = core.remaining[:, 0] == 0
            legal = np.isfinite(want[0]) & deciding[:, None]
            got = seen_inputs[-1]
            np.testing.assert_allclose(got[0][legal], want[0][legal], rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(got[1][legal], want[1][legal], rtol=1e-5, atol=1e-6)
            Probe.checked += int(legal.sum())
            return out

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(PerUserQ, "_memory_inputs", recording)
        evaluate(w, Probe(w, net), g, episodes=8, seed=3, horizon=60)
    assert Probe.checked > 100
    with pytest.raises(ConfigError, match="index_scores"):
        DQNConfig(network="gru", index_scores=True).validated()


def test_init_into_a_run_with_new_inputs_starts_from_the_same_policy(universal_ckpt, tmp_path):
    # a network without the index inputs and the current user's embedding in its value, widened by zero
    # columns: the same Q-values on any world, so a run that adds them (--init) starts where the checkpoint is
    from cw_marl.learners.networks import with_new_inputs

    blob = checkpoints.read(universal_ckpt)
    w = make_world("ring", 9, 2, p=0.2, q=0.7)
    old = checkpoints.load(universal_ckpt, w, 0.95).batched
    cfg = UniversalConfig(**{**TINY.to_dict(), "index_scores": True, "value_here": True})
    new_net = QNetwork(w.n_users, cfg.dqn_config(0.95), travel=w.topology.travel,
                       activity=(w.activity.p, w.activity.q))
    added = {"index_scores", "value_here"}
    new_net.load_state_dict(with_new_inputs(blob["model"], new_net.state_dict(), added), strict=True)
    new = dqn_policy.DQNBatchedPolicy(w, new_net)
    a = evaluate(w, old, 0.95, episodes=32, seed=5)
    b = evaluate(w, new, 0.95, episodes=32, seed=5)
    assert a.mean_return == pytest.approx(b.mean_return, rel=1e-9)
    np.testing.assert_allclose(new.last_q_values, old.last_q_values, rtol=1e-5, atol=1e-6)
    res = train_universal(UniversalConfig(**{**cfg.to_dict(), "total_frames": 1536, "eval_every_frames": 1536}),
                          run="widen", logs_dir=tmp_path, progress=False, init=universal_ckpt)
    learner = checkpoints.read(res.model_path)["learner"]
    assert learner["index_scores"] is True and learner["value_here"] is True
    assert new_net.per_user.value[0].weight.shape[1] == 3 * new_net.per_user.embed[0].out_features
    with pytest.raises(ConfigError, match="value_here"):
        DQNConfig(network="belief", value_here=True).validated()
    # another difference (here route_value, an input in the middle) is not padded over: the strict load refuses
    other = QNetwork(w.n_users, replace(cfg.dqn_config(0.95), route_value=False), travel=w.topology.travel,
                     activity=(w.activity.p, w.activity.q))
    with pytest.raises(RuntimeError, match="size mismatch"):
        other.load_state_dict(with_new_inputs(blob["model"], other.state_dict(), added), strict=True)


@pytest.mark.parametrize(("topology", "n"), [("line", 6), ("complete", 5), ("ring", 5)])
def test_an_untrained_route_prior_network_is_the_head_for_best_rule(topology, n):
    # route_prior: Q = R / (1 - gamma) x each target's route value + the layers' part, which starts at 0. Before
    # any update the network therefore acts as HeadForBest (cw_marl.policies.baselines: independent code on
    # the core's state, float64), on the same episodes, and its Q of a target is that rule's value of it
    from cw_marl.learners.dqn_policy import DQNBatchedPolicy
    from cw_marl.policies.baselines import HeadForBest

    g = 0.95
    w = make_world(topology, n, 2, p=[0.1, 0.3, 0.05, 0.2, 0.4, 0.02][:n], q=[0.8, 0.6, 0.95, 0.5, 0.9, 0.99][:n])
    cfg = DQNConfig(network="belief", value_unit=True, dueling=True, value_here=True, route_value=True,
                    route_prior=True, gamma=g)
    net = QNetwork(n, cfg.validated(), travel=w.topology.travel, activity=(w.activity.p, w.activity.q))
    rule = HeadForBest(g)
    got = evaluate(w, DQNBatchedPolicy(w, net), g, episodes=64, seed=11, horizon=120)
    want = evaluate(w, rule, g, episodes=64, seed=11, horizon=120)
    assert got.mean_return == pytest.approx(want.mean_return, abs=1e-9)
    from cw_marl.policies.baselines import AlwaysStay

    assert got.mean_return != pytest.approx(evaluate(w, AlwaysStay(), g, episodes=64, seed=11,
                                                     horizon=120).mean_return, abs=1e-6)
    # the Q-values at the standard start: the rule's value of flying to the best user through each target
    from cw_marl.core import BatchedCore
    from cw_marl.policies.base import belief
    from cw_marl.policies.baselines import next_hops

    core = BatchedCore(w, 1, np.random.default_rng(0))
    policy = DQNBatchedPolicy(w, net)
    policy.reset(core)
    policy.act(core)
    dist, hop = next_hops(w.topology.travel)
    z = int(core.position[0, 0])
    b, a = belief(core)[0, 0], w.activity
    rho = a.q - a.p
    value = g ** dist[z] * (a.b_H / (1 - g) + (a.b_H + rho ** dist[z] * (b - a.b_H) - a.b_H) / (1 - g * rho))
    legal = core.action_mask()[0, 0]
    for i in np.flatnonzero(legal):
        through = [j for j in range(n) if hop[z, j] == i]
        assert policy.last_q_values[0, i] == pytest.approx(max(value[through]), rel=1e-5)
    with pytest.raises(ConfigError, match="route_prior"):
        DQNConfig(network="belief", value_unit=True, route_prior=True, gamma=g).validated()


def test_init_refuses_to_add_or_take_away_the_route_prior(universal_ckpt, tmp_path):
    # the same weights with and without the prior compute other values: --init across it is refused
    cfg = UniversalConfig(**{**TINY.to_dict(), "route_prior": not TINY.route_prior})
    with pytest.raises(ConfigError, match="route_prior"):
        train_universal(cfg, run="p", logs_dir=tmp_path, progress=False, init=universal_ckpt)


@pytest.mark.parametrize("graph", ["ring", "line", "complete"])
def test_exact_target_q_values_are_value_iterations_by_target_user(graph):
    """At the decisions of a random walk, the solver's Q of each target (``exact_target_states``' rows) is
    -inf exactly where the core's action mask is 0, its max over targets is value iteration's V of the
    capped state, and its argmax is the optimal table's target (TablePolicy, the policy of the sweeps)."""
    from cw_marl.core import BatchedCore
    from cw_marl.model import topology
    from cw_marl.policies.optimal import TablePolicy
    from cw_marl.solvers.value_iteration import solve

    made = {"ring": topology.ring(4, 2), "line": topology.line(3, 1),
            "complete": topology.complete(4, [1, 2, 3, 1, 2, 1])}[graph]
    n = made.n_users
    world = make_world(made, p=[0.1, 0.3, 0.05, 0.5][:n], q=[0.8, 0.6, 0.9, 0.7][:n])
    sol = solve(world, 0.95, 10, tolerance=1e-10)
    table = TablePolicy(sol)
    core = BatchedCore(world, 64)
    core.rng = np.random.default_rng(3)
    core.reset()
    rng = np.random.default_rng(4)
    for _ in range(25):
        pos, cov = core.position[:, 0], core.covered[:, 0]
        q = sol.target_q_values(pos, cov, core.last_seen[:, 0], core.k_since_seen[:, 0])
        mask = core.action_mask()[:, 0].astype(bool)
        assert (np.isfinite(q) == mask).all()
        flat = sol.state_of(pos, cov, core.last_seen[:, 0], core.k_since_seen[:, 0])
        np.testing.assert_allclose(q.max(axis=1), sol.V[pos, flat, cov], atol=1e-8)
        best = table.act(core)[:, 0]
        np.testing.assert_allclose(q[np.arange(64), best], q.max(axis=1), atol=1e-8)
        legal = [np.flatnonzero(m) for m in mask]
        core.step_decision(np.array([rng.choice(m) for m in legal])[:, None])


def test_exact_targets_solve_the_small_worlds_and_regress_on_their_q():
    """With ``exact_target_states`` a drawn world small enough is solved, its rows hold each target's Q*
    and its batches are trained by the regression on it: zero where the network's Q is Q*, and the mean
    squared gap over legal targets, in units of R / (1 - gamma), otherwise."""
    from cw_marl.learners.dqn import EXACT_SLICE_KEYS, exact_q_loss, sequence_q_values, training_batch
    from cw_marl.learners.universal import UniversalAlgorithm, exact_solution, representative_world
    from cw_marl.model import topology

    cfg = replace(TINY, n_max=4, exact_target_states=200_000).validated()
    with pytest.raises(ConfigError, match="exact_target_states"):
        replace(TINY, exact_target_states=-1).validated()
    algo = UniversalAlgorithm(representative_world(cfg), cfg)
    algo.start(env_seed=0, frames=0)
    while min((r.steps for r in algo.replays.values()), default=0) < cfg.slice_len + cfg.steps_per_collect:
        algo.collect(0)
    exact = [r for r in algo.replays.values() if r.exact]
    assert exact and all(r.world.n_users <= 4 for r in exact)
    for r in algo.replays.values():  # solved exactly where it fits, and only there
        assert r.exact == (exact_solution(r.world, r.gamma, cfg.exact_target_states) is not None)
    # a world of 9 users small enough in states is beyond the solver's N: learnt by TD, not a crash
    many = make_world(topology.ring(9, 1), p=[0.3] * 9, q=[0.45] * 9)
    assert exact_solution(many, 0.9, 2_000_000) is None
    rw = exact[0]
    batch = training_batch(rw.replay, rw.openings, rw.cfg, EXACT_SLICE_KEYS)
    legal = batch["action_mask"]
    assert torch.isfinite(batch["exact_q"][legal]).all() and (batch["exact_q"][legal] > 0).all()
    with torch.no_grad():
        q = sequence_q_values(rw.online, batch)
    scale = rw.online.per_user.value_scale
    assert scale == pytest.approx(rw.world.reward / (1 - rw.gamma))
    same = batch.clone()
    same["exact_q"] = torch.where(legal, q, -torch.inf)
    assert float(exact_q_loss(rw.online, same, rw.cfg)[0].detach()) == pytest.approx(0.0, abs=1e-10)
    off = batch.clone()
    off["exact_q"] = torch.where(legal, q + 0.5 * scale, -torch.inf)
    assert float(exact_q_loss(rw.online, off, rw.cfg)[0].detach()) == pytest.approx(0.25, rel=1e-5)
    expected = ((q - batch["exact_q"]) / scale)[legal].pow(2).mean()  # burn_in = 0: every step is trained
    assert float(exact_q_loss(rw.online, batch, rw.cfg)[0].detach()) == pytest.approx(float(expected), rel=1e-5)
    target = QNetwork(algo.world.n_users, cfg.dqn_config(), travel=algo.world.topology.travel,
                      activity=(algo.world.activity.p, algo.world.activity.q))
    seen = set()
    for _ in range(30):
        algo.loss(target)
        seen |= {e for _, e in algo.loss_level}
    assert seen == {True, False}  # both kinds of batch trained, each with its own level


def test_an_exact_solve_leaves_the_training_process_threads_as_they_were():
    """numba's first parallel use starts the OpenMP runtime torch shares with every core; a training process
    on one torch thread must stay on one after a world is solved (in a fresh process: the first use)."""
    import os
    import subprocess
    import sys

    script = ("import torch; torch.set_num_threads(1)\n"
              "from cw_marl.learners.universal import exact_solution\n"
              "from cw_marl.model import make_world, topology\n"
              "w = make_world(topology.ring(3, 1), p=[0.1, 0.3, 0.2], q=[0.8, 0.6, 0.9])\n"
              "assert exact_solution(w, 0.9, 100_000) is not None\n"
              "import numba; print(numba.threading_layer(), torch.get_num_threads())\n")
    env = {**os.environ, "NUMBA_THREADING_LAYER": "omp"}  # the layer that shares torch's OpenMP runtime
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["omp", "1"]
