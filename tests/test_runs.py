"""Training runs: own folders, no clobbering, atomic checkpoints, promote, flags over files, learning curves."""

import json
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import torch

from cw_marl.checkpoints import promote, publish
from cw_marl.cli import main
from cw_marl.learners import dqn_train, offpolicy, runs
from cw_marl.learners.dqn import DQNConfig, QNetwork
from cw_marl.learners.dqn_policy import read_checkpoint, save_checkpoint
from cw_marl.learners.dqn_train import resolve_options, train
from cw_marl.learners.runs import find_run
from cw_marl.model import make_world
from cw_marl.model.validation import ConfigError

ROOT = Path(__file__).resolve().parents[1]
TINY = {"batch_envs": 16, "steps_per_collect": 8, "learning_starts": 256, "replay_frames": 4096, "slice_len": 16,
        "slices_per_batch": 8, "burn_in": 4, "total_frames": 1024, "eval_every_frames": 512, "eval_episodes": 64,
        "max_slots": 40, "eps_frames": 2000, "opening_slices": 2, "opening_replay": 64}
#: the two-user world of test_cli's closed-form check: its exact optimum is 5.4642 (Section 4 closed form)
TWO_USER = make_world("two_user", travel_slots=3, p=0.1, q=0.9, max_slots=40)


def _tiny_toml(path: Path, name: str = "tiny", env: str = 'topology = "ring"\nn_users = 3\n') -> Path:
    path.write_text(f'name = "{name}"\n[env]\n{env}[learner]\n' + "".join(f"{k} = {v}\n" for k, v in TINY.items()))
    return path


def run_cli(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


# ------------------------------------------------------------------------------- atomic checkpoints
def test_concurrent_checkpoint_writers_never_publish_a_torn_or_mixed_file(tmp_path):
    """Two writers save to the same path while a reader reads it: every read is one writer's whole file
    (with the old fixed ``<path>.tmp`` name the writers shared one temporary file)."""
    world = make_world("ring", 3, max_slots=40)
    cfg = DQNConfig(**TINY)
    nets = [QNetwork(3, cfg), QNetwork(3, cfg)]
    with torch.no_grad():
        for i, net in enumerate(nets):
            for prm in net.parameters():
                prm.fill_(float(i + 1))
    path = tmp_path / "shared.pt"
    save_checkpoint(path, world, cfg, nets[0], writer=0)
    errors = []

    def write(i: int) -> None:
        try:
            for _ in range(25):
                save_checkpoint(path, world, cfg, nets[i], writer=i)
        except Exception as exc:  # noqa: BLE001 - recorded and asserted below
            errors.append(exc)

    threads = [threading.Thread(target=write, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    reads = 0
    while any(t.is_alive() for t in threads):
        blob = read_checkpoint(path)
        w = blob["writer"]
        assert all(torch.all(v == float(w + 1)) for v in blob["model"].values() if v.is_floating_point())
        reads += 1
    for t in threads:
        t.join()
    assert not errors and reads > 0
    assert [p.name for p in tmp_path.iterdir()] == ["shared.pt"]  # no temporary file left behind


def test_publish_never_replaces_without_force(tmp_path):
    world = make_world("ring", 3, max_slots=40)
    cfg = DQNConfig(**TINY)
    a = save_checkpoint(tmp_path / "a.pt", world, cfg, QNetwork(3, cfg), tag="a")
    b = save_checkpoint(tmp_path / "b.pt", world, cfg, QNetwork(3, cfg), tag="b")
    out = tmp_path / "models" / "m.pt"
    assert publish(a, out) == out and read_checkpoint(out)["tag"] == "a"
    with pytest.raises(ConfigError, match="exists; pass --force"):
        publish(b, out)
    assert read_checkpoint(out)["tag"] == "a"
    publish(b, out, force=True)
    assert read_checkpoint(out)["tag"] == "b"
    with pytest.raises(ConfigError, match="not a readable cw-marl checkpoint"):
        publish(_text(tmp_path), tmp_path / "x.pt")
    assert not (tmp_path / "x.pt").exists()


def _text(tmp_path: Path) -> Path:
    p = tmp_path / "notes.txt"
    p.write_text("not a checkpoint")
    return p


# ------------------------------------------------------------------------------------- run folders
def test_runs_get_their_own_folders_and_resume_finds_the_latest(tmp_path):
    first = runs.new_run_dir(tmp_path, "r")
    second = runs.new_run_dir(tmp_path, "r")  # same second: -2
    assert first != second and first.parent == second.parent == tmp_path / "runs"
    for d in (first, second):
        (d / "run.json").write_text(json.dumps({"name": "r"}))
    assert find_run("r", tmp_path) == max((first, second), key=lambda d: runs._stamp_key(d.name[2:]))
    assert find_run(first, tmp_path) == first and find_run(first.name, tmp_path) == first
    with pytest.raises(ConfigError, match="no such run"):
        find_run("other", tmp_path)
    with pytest.raises(ConfigError, match="run name"):
        runs.new_run_dir(tmp_path, "a/b")


@pytest.mark.slow
def test_two_training_jobs_of_the_same_world_at_once_write_two_intact_checkpoints(tmp_path):
    """Two processes train the same config (seeds 1 and 2) at the same moment in the same folder."""
    cfg = _tiny_toml(tmp_path / "tiny.toml")
    cmd = [sys.executable, "-m", "cw_marl.cli", "train", "--config", str(cfg), "--no-optimum", "--json"]
    procs = [subprocess.Popen(cmd + ["--seed", str(s)], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for s in (1, 2)]
    outs = [p.communicate(timeout=400) for p in procs]
    for p, (_, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err[-2000:]
    results = [json.loads(out) for out, _ in outs]
    dirs = [tmp_path / r["run_dir"] for r in results]
    assert dirs[0] != dirs[1] and all(d.name.startswith("tiny-") for d in dirs)
    for seed, d in zip((1, 2), dirs, strict=True):
        for name in ("best.pt", "last.pt"):
            blob = read_checkpoint(d / name)  # intact
            assert blob["learner"]["seed"] == seed  # and its own, not the other job's
        assert json.loads((d / "run.json").read_text())["status"] == "finished"
    w1 = read_checkpoint(dirs[0] / "last.pt")["model"]
    w2 = read_checkpoint(dirs[1] / "last.pt")["model"]
    assert any(not torch.equal(w1[k], w2[k]) for k in w1)  # distinct
    assert not (tmp_path / "models").exists()
    assert not list(tmp_path.rglob("*.tmp"))


@pytest.mark.slow
def test_the_readme_train_command_cannot_clobber_the_shipped_checkpoint(tmp_path, capsys, monkeypatch):
    """`cw-marl train --config train/ring4_hetero.toml` (the README's command) beside a models/ folder that
    holds the shipped models/ring4_hetero.pt: the file is untouched; --out and promote refuse it without
    --force."""
    shipped = ROOT / "models" / "ring4_hetero.pt"
    (tmp_path / "models").mkdir()
    target = tmp_path / "models" / "ring4_hetero.pt"
    target.write_bytes(shipped.read_bytes())
    before = target.read_bytes()
    monkeypatch.chdir(tmp_path)
    config = str(ROOT / "train" / "ring4_hetero.toml")
    rc, out, err = run_cli(capsys, "train", "--config", config, "--minutes", "0.01", "--no-optimum", "--json")
    assert rc == 0, err
    res = json.loads(out)
    assert res["published"] is None and res["run_dir"].startswith("logs/runs/ring4_hetero-")
    assert target.read_bytes() == before
    best = tmp_path / res["run_dir"] / "best.pt"
    assert read_checkpoint(best)["world"] == read_checkpoint(target)["world"]
    # an explicit --out over the shipped file is refused before any training
    rc, _, err = run_cli(capsys, "train", "--config", config, "--out", "models/ring4_hetero.pt", "--minutes", "0.01")
    assert rc == 2 and "exists; pass --force" in err and len(err.strip().splitlines()) == 1
    assert target.read_bytes() == before and len(list((tmp_path / "logs" / "runs").iterdir())) == 1
    # promote: default target models/<name>.pt exists -> refused; elsewhere -> published; --force -> replaced
    rc, _, err = run_cli(capsys, "promote", "ring4_hetero")
    assert rc == 2 and "exists; pass --force" in err and len(err.strip().splitlines()) == 1
    assert target.read_bytes() == before
    rc, out, _ = run_cli(capsys, "promote", res["run_dir"], "--out", "models/ring4_new.pt", "--json")
    assert rc == 0 and (tmp_path / "models" / "ring4_new.pt").read_bytes() == best.read_bytes()
    rc, _, _ = run_cli(capsys, "promote", "ring4_hetero", "--force")
    assert rc == 0 and target.read_bytes() == best.read_bytes()


def test_promote_refuses_a_run_without_a_checkpoint(tmp_path, capsys):
    d = runs.new_run_dir(tmp_path / "logs", "empty")
    (d / "run.json").write_text(json.dumps({"name": "empty"}))
    with pytest.raises(ConfigError, match="no best.pt"):
        promote(d, logs_dir=tmp_path / "logs")
    rc, _, err = run_cli(capsys, "promote", str(tmp_path / "nowhere"))
    assert rc == 2 and "no such run" in err and len(err.strip().splitlines()) == 1


# -------------------------------------------------------------------------------- sweep job paths
def test_sweep_dqn_jobs_train_into_runs_keyed_by_the_whole_job(monkeypatch, tmp_path):
    from cw_marl import registry
    from cw_marl.registry import PolicySettings
    from cw_marl.sweep import jobs
    from cw_marl.sweep.grid import job_key

    names = []
    from cw_marl import checkpoints

    monkeypatch.setattr(checkpoints, "find", lambda *a, **k: None)
    monkeypatch.setattr(registry, "train_dqn", lambda world, gamma, s, run=None: names.append(run) or Path(run))
    base = {"topology": "ring", "n_users": 3, "travel_slots": 2, "p": 0.2, "q": 0.8, "gamma": 0.9, "method": "dqn",
            "pattern": "homogeneous", "evaluate": {"train": True, "train_minutes": 1.0}}
    world = make_world("ring", 3)
    settings = PolicySettings(models_dir=tmp_path, train=True)
    for seed in (0, 1):
        jobs.job_checkpoint(world, {**base, "seed": seed}, settings)
    assert names == [f"sweep_{job_key({**base, 'seed': 0})}", f"sweep_{job_key({**base, 'seed': 1})}"]
    assert names[0] != names[1]


# ------------------------------------------------------------------------ defaults, files and flags
def test_explicit_flags_beat_the_toml_file_and_the_file_beats_the_defaults(tmp_path, capsys, monkeypatch):
    cfg = tmp_path / "x.toml"
    cfg.write_text('name = "x"\n[env]\ntopology = "ring"\nn_users = 4\np = [0.1, 0.2, 0.15, 0.3]\n'
                   "q = [0.9, 0.8, 0.85, 0.75]\n[learner]\ngamma = 0.8\nseed = 5\nlr = 0.002\n")
    seen = {}

    def fake_fit(world, learner, run, **kw):  # what cw-marl train runs (dqn_train.fit)
        seen.update(world=world, cfg=learner, run=run)
        raise ConfigError("stop here")

    monkeypatch.setattr(dqn_train, "fit", fake_fit)
    assert main(["train", "--config", str(cfg)]) == 2
    assert seen["cfg"].seed == 5 and seen["cfg"].gamma == 0.8 and seen["world"].n_users == 4
    assert list(seen["world"].activity.p) == [0.1, 0.2, 0.15, 0.3]
    assert main(["train", "--config", str(cfg), "--seed", "7", "--gamma", "0.95", "--p", "0.3", "--travel-slots",
                 "3"]) == 2
    assert seen["cfg"].seed == 7 and seen["cfg"].gamma == 0.95  # flags over [learner]
    assert list(seen["world"].activity.p) == [0.3] * 4 and seen["world"].topology.travel.max() == 3  # over [env]
    assert list(seen["world"].activity.q) == [0.9, 0.8, 0.85, 0.75] and seen["cfg"].lr == 0.002  # file kept
    assert seen["run"] == "x"
    # no file: the dataclass defaults (ring, travel 2, p 0.2, q 0.8, gamma 0.9, seed 0)
    assert main(["train", "--n-users", "5"]) == 2
    d = dqn_train.TrainDefaults()
    assert seen["cfg"].gamma == DQNConfig().gamma and seen["cfg"].seed == DQNConfig().seed
    assert seen["world"].topology.name == d.topology and seen["world"].n_users == 5
    assert list(seen["world"].activity.p) == [d.p] * 5 and seen["run"] == "ring5_cli_seed0"
    capsys.readouterr()
    name, world, learner = resolve_options(cfg, {"seed": None, "n_users": None})
    assert (name, world.n_users, learner.seed) == ("x", 4, 5)


# ------------------------------------------------------------------------------ pictures of training
@pytest.mark.slow
def test_a_run_logs_through_torchrl_and_draws_its_curve_with_the_exact_optimum(tmp_path, capsys):
    cfg = DQNConfig(**TINY)
    res = train(TWO_USER, cfg, "curve", logs_dir=tmp_path, progress=False, reference=True)
    # the reference line is this world's optimum: value iteration, independently of the solver it came from
    from cw_marl.solvers.belief_mdp import memory_cap_for
    from cw_marl.solvers.value_iteration import solve

    vi = solve(TWO_USER, 0.9, memory_cap_for(TWO_USER, 1e-13), tolerance=1e-10).value_stationary()
    assert res.reference["kind"] == "optimum" and res.reference["value"] == pytest.approx(vi, abs=1e-6)
    info = json.loads((res.run_dir / "run.json").read_text())
    assert info["reference"]["value"] == res.reference["value"] and info["status"] == "finished"
    evals = (res.run_dir / "evaluations.csv").read_text().strip().splitlines()
    assert evals[0].startswith("frames,") and [r.split(",")[0] for r in evals[1:]] == ["512", "1024"]
    # torchrl's CSVLogger: step,value lines, one per evaluation
    lines = (res.run_dir / "csv" / "scalars" / "eval_return.csv").read_text().strip().splitlines()
    assert [ln.split(",")[0] for ln in lines] == ["512", "1024"]
    assert [float(ln.split(",")[1]) for ln in lines] == pytest.approx([float(r.split(",")[4]) for r in evals[1:]])
    assert (res.run_dir / "metrics.csv").read_text().startswith("frames,slots,updates")
    png = res.run_dir / "learning_curve.png"
    assert res.learning_curve == png and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # cw-marl plot overlays several runs
    other = train(TWO_USER, DQNConfig(**{**TINY, "seed": 1}), "curve", logs_dir=tmp_path, progress=False)
    out = tmp_path / "both.png"
    rc, stdout, err = run_cli(capsys, "plot", str(res.run_dir), str(other.run_dir), "--out", str(out), "--json")
    assert rc == 0, err
    assert json.loads(stdout)["png"] == str(out) and out.read_bytes()[:4] == b"\x89PNG"
    rc, _, err = run_cli(capsys, "plot", str(res.run_dir), "--out", str(tmp_path / "x.jpg"))
    assert rc == 2 and ".png" in err and len(err.strip().splitlines()) == 1


def test_tensorboard_logger_when_installed(tmp_path):
    pytest.importorskip("tensorboard", reason="tensorboard is not installed: training logs CSV only")
    logger = runs.RunLogger(tmp_path)
    assert logger.kinds == ["CSVLogger", "TensorboardLogger"]
    logger.log({"eval_return": 1.5, "loss": float("nan")}, step=10)
    logger.close()
    assert list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    assert (tmp_path / "csv" / "scalars" / "eval_return.csv").read_text().strip() == "10,1.5"


@pytest.mark.slow
def test_past_the_exact_solver_the_curve_reference_is_an_upper_bound():
    """N = 8: no exact optimum; the reference is cw_marl.bounds' smallest bound, which no policy beats."""
    from cw_marl.evaluate import evaluate
    from cw_marl.policies.baselines import RoundRobin

    world = make_world("ring", 8, 2, 0.2, 0.8)
    ref = offpolicy.reference_line(world, 0.9)
    assert ref["kind"] == "bound"
    rr = evaluate(world, RoundRobin(k_th=0, tie_break="low"), 0.9, episodes=2000, seed=0)
    assert ref["value"] >= rr.mean_return - rr.ci95


def test_a_cpu_clock_budget_stops_training_and_a_bad_clock_is_named(tmp_path):
    """``clock="cpu"``: ``minutes`` count this process's CPU time (the many-users study's budget on busy cores)."""
    world = make_world("ring", 3, 2, 0.2, 0.8, max_slots=40)
    cfg = DQNConfig(**{**TINY, "total_frames": 10_000_000, "eval_every_frames": 10_000_000})
    with pytest.raises(ConfigError, match="clock"):
        train(world, cfg, "c", logs_dir=tmp_path, minutes=0.01, progress=False, clock="gpu")
    res = train(world, cfg, "c", logs_dir=tmp_path, minutes=0.02, progress=False, clock="cpu")
    assert res.stopped_by == "minutes" and 0 < res.frames < cfg.total_frames
