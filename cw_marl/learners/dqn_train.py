"""Training loop of the recurrent DQN: collect, replay, update, evaluate, checkpoint (CleanRL style).

Every run writes to a folder of its own, ``logs/runs/<name>-<UTC time>/`` (created exclusively: two runs
started in the same second get ``-2``, ``-3`` ...), and nowhere else:

- ``metrics.csv``: one row per collect (frames, slots, updates, speed, epsilon, loss, the latest evaluation);
- ``evaluations.csv``: one row per evaluation (the learning curve's points);
- ``csv/scalars/*.csv`` and, when ``tensorboard`` is installed, ``tensorboard/``: the same numbers through
  torchrl's loggers (``torchrl.record.loggers``), step = decisions;
- ``best.pt``: the best policy by evaluation return (the late-training drift of a GRU policy is real; the
  shipped file is the best evaluated one); ``last.pt``: the resumable state;
- ``run.json``: name, env and learner config, the stop reason, and the reference line of the curve (the
  exact optimum where the world is solvable); ``learning_curve.png``: evaluation return against decisions.

A checkpoint reaches ``models/`` only on request: ``out=`` (``cw-marl train --out PATH``) or
:func:`promote` (``cw-marl promote RUN``), and never over an existing file without ``force``.
``resume`` continues a run in its own folder from ``last.pt``: weights, target, optimizer, counters and
exploration schedule; the replay buffer refills (it is not saved).
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
import re
import shutil
import tempfile
import time
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from cw_marl.envs.torchrl_env import ChaseOrWaitTorchEnv
from cw_marl.evaluate import evaluate
from cw_marl.learners.dqn import (
    Collector,
    DQNConfig,
    QNetwork,
    copy_network,
    epsilon_at,
    learning_rate_at,
    make_opening_replay,
    make_replay,
    n_max_of,
    seed_everything,
    soft_update,
    td_loss,
    training_batch,
)
from cw_marl.learners.dqn_policy import DQNBatchedPolicy, learner_as_trained, read_checkpoint, save_checkpoint
from cw_marl.model.config import WorldConfig, make_world
from cw_marl.model.validation import ConfigError, check_choice

#: ``edges`` / ``graph_seed`` / ``grid`` name a general graph (docs/model.md, "Topologies")
ENV_KEYS = ("topology", "n_users", "travel_slots", "p", "q", "reward", "obs_mode", "edges", "graph_seed", "grid",
            "n_uavs", "share_observations")
#: run folders live under ``<logs>/runs/``; a folder's name is ``<name>-<UTC yyyymmdd-hhmmss>[-k]``
RUNS = "runs"
_STAMP = r"\d{8}-\d{6}(?:-\d+)?"


class TrainingError(RuntimeError):
    """Training could not go on (e.g. a NaN loss); the run folder keeps the last good checkpoints."""


@dataclass(frozen=True)
class TrainDefaults:
    """The defaults of ``cw-marl train``, in one place. Layers, lowest first: these (and
    :class:`~cw_marl.learners.dqn.DQNConfig`'s), a ``--config`` TOML file, explicit flags. So
    ``--config train/X.toml --seed 3`` trains X with seed 3."""

    topology: str = "ring"
    n_users: int | None = None
    travel_slots: int | list[int] | None = None  # the topology's default: 2 (geometric: 4, its longest edge)
    p: float | list[float] = 0.2
    q: float | list[float] = 0.8
    reward: float = 1.0
    n_uavs: int = 1
    share_observations: bool = False     # a fleet with one team memory (--share-observations)
    obs_mode: str = "local"
    edges: list | str | None = None      # topology "graph": an edge list, or a file of one
    graph_seed: int | None = None        # topology "geometric"
    grid: str | list[int] | None = None  # topology "grid": "ROWSxCOLS"

    def env(self) -> dict:
        return asdict(self)


#: flags of ``cw-marl train`` that set a learner field (the others set world fields)
LEARNER_FLAGS = ("gamma", "seed", "network", "user_model")
_NAME = r"[A-Za-z0-9_.-]+"


def read_config(path: str | Path) -> tuple[str | None, dict, dict]:
    """The tables of a TOML experiment: ``name`` (or None), ``[env]`` and ``[learner]``, keys checked."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    unknown = sorted(set(raw) - {"name", "env", "learner", "fleet_learner"})
    if unknown:
        raise ConfigError(f"{path}: unknown top-level key(s) {unknown}; allowed: name, env, learner, fleet_learner")
    env = dict(raw.get("env", {}))
    bad_env = sorted(set(env) - set(ENV_KEYS))
    if bad_env:
        raise ConfigError(f"{path}: unknown [env] key(s) {bad_env}; allowed: {list(ENV_KEYS)}")
    name = raw.get("name")
    if name is not None and not (isinstance(name, str) and re.fullmatch(_NAME, name)):
        raise ConfigError(f"{path}: name must be letters, digits, '_', '-' or '.', got {name!r}")
    if isinstance(env.get("edges"), str) and not Path(env["edges"]).is_absolute():
        # an edge file named in the config is found beside it, from whatever folder the run starts
        env["edges"] = str(path.parent / env["edges"])
    return name, env, dict(raw.get("learner", {}))


def read_fleet_learner(path: str | Path) -> dict:
    """The ``[fleet_learner]`` table of a TOML experiment (``FleetDQNConfig`` keys, checked by its
    ``from_dict``; empty if there is none): the fleet learner's settings, as ``[learner]`` is the one-UAV
    learner's."""
    read_config(path)  # the file's own checks first
    table = tomllib.loads(Path(path).read_text()).get("fleet_learner", {})
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: fleet_learner must be a table ([fleet_learner]), got {table!r}")
    return dict(table)


def load_config(path: str | Path) -> tuple[str, WorldConfig, DQNConfig]:
    """A TOML experiment: ``name``, ``[env]`` (world keywords) and ``[learner]`` (every hyper-parameter)."""
    return resolve_options(path, {})


def resolve_options(config: str | Path | None, flags: dict) -> tuple[str, WorldConfig, DQNConfig]:
    """The run name, world and learner config of ``cw-marl train``: :class:`TrainDefaults`, then the TOML
    file ``config``, then ``flags`` (world keywords plus ``gamma`` / ``seed``; ``None`` = not given)."""
    defaults = TrainDefaults()
    env = defaults.env()
    learner: dict = {}
    name = None
    if config is not None:
        name, env_t, learner = read_config(config)
        env.update(env_t)
    given = {k: v for k, v in flags.items() if v is not None}
    for k, v in given.items():  # world keywords of make_world, or learner fields
        (learner if k in LEARNER_FLAGS else env)[k] = v
    cfg = DQNConfig.from_dict(learner)
    if env.get("share_observations") and (env.get("n_uavs") or 1) < 2:
        raise ConfigError(f"share_observations: one team memory needs a fleet, n_uavs >= 2 (got n_uavs = "
                          f"{env.get('n_uavs') or 1})")
    world = make_world(**env, max_slots=cfg.max_slots)
    if name is None:
        name = Path(config).stem if config is not None else f"{world.topology.name}{world.n_users}_cli_seed{cfg.seed}"
    return name, world, cfg


# ------------------------------------------------------------------------------------------ run folders
def new_run_dir(logs_dir: str | Path, name: str) -> Path:
    """Create ``<logs>/runs/<name>-<UTC time>/`` exclusively (``-2``, ``-3`` ... where it exists)."""
    if not re.fullmatch(_NAME, name):
        raise ConfigError(f"run name must be letters, digits, '_', '-' or '.', got {name!r}")
    root = Path(logs_dir) / RUNS
    root.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    for k in range(1, 10_000):
        path = root / (f"{name}-{stamp}" if k == 1 else f"{name}-{stamp}-{k}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    raise RuntimeError(f"could not create a run folder for {name!r} under {root}")


def find_run(spec: str | Path, logs_dir: str | Path = "logs") -> Path:
    """A run folder from a path, a folder name under ``<logs>/runs/``, or a run name (its latest run)."""
    path = Path(spec)
    root = Path(logs_dir) / RUNS
    for cand in (path, root / str(spec)):
        if cand.is_dir() and (cand / "run.json").is_file():
            return cand
    name = str(spec)
    if root.is_dir() and re.fullmatch(_NAME, name):
        runs = [d for d in root.iterdir() if d.is_dir() and re.fullmatch(re.escape(name) + "-" + _STAMP, d.name)
                and (d / "run.json").is_file()]
        if runs:
            return max(runs, key=lambda d: _stamp_key(d.name[len(name) + 1:]))
    raise ConfigError(f"{spec}: no such run (a run folder, or a run name with folders {root}/{name}-<time>/)")


def _stamp_key(stamp: str) -> tuple[str, int]:
    date, clock, *k = stamp.split("-")
    return f"{date}-{clock}", int(k[0]) if k else 1


def read_run(run_dir: str | Path) -> dict:
    """``run.json`` of a run folder."""
    path = Path(run_dir) / "run.json"
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{run_dir}: not a training run folder (run.json: {exc})") from None


def _write_json(path: Path, obj: dict) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=1, default=str)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def check_publish_target(out: str | Path, force: bool) -> Path:
    """Refuse (``ConfigError``) to publish over an existing file without ``force``."""
    out = Path(out)
    if out.is_dir():
        raise ConfigError(f"--out {out}: is a folder; give the checkpoint's file path (e.g. models/NAME.pt)")
    if out.exists() and not force:
        raise ConfigError(f"--out {out}: exists; pass --force to replace it")
    return out


def publish(src: str | Path, out: str | Path, force: bool = False) -> Path:
    """Copy the checkpoint ``src`` to ``out`` atomically; without ``force`` never over an existing file.

    The copy goes to a unique temporary file in ``out``'s folder first, then ``os.link`` (fails where ``out``
    exists, even if it appeared a moment ago) or, with ``force``, ``os.replace``.
    """
    try:
        read_checkpoint(src)  # a checkpoint, not any file
    except ConfigError:
        from cw_marl.learners.fleet_train import is_fleet_checkpoint

        if not is_fleet_checkpoint(src):  # a fleet checkpoint publishes the same way
            raise
    return publish_file(src, out, force)


def publish_file(src: str | Path, out: str | Path, force: bool = False) -> Path:
    """:func:`publish` without the checkpoint check (a Q-table of ``cw-marl tabular``): the same atomic copy,
    never over an existing file without ``force``."""
    out = check_publish_target(out, force)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    os.close(fd)
    try:
        shutil.copyfile(src, tmp)
        os.chmod(tmp, 0o644)
        if force:
            os.replace(tmp, out)
        else:
            try:
                os.link(tmp, out)
            except FileExistsError:
                raise ConfigError(f"--out {out}: exists; pass --force to replace it") from None
    finally:
        Path(tmp).unlink(missing_ok=True)
    return out


def promote(run: str | Path, out: str | Path | None = None, force: bool = False, logs_dir: str | Path = "logs",
            models_dir: str | Path = "models") -> Path:
    """Publish a run's ``best.pt`` (default ``models/<run name>.pt``); never over a file without ``force``."""
    run_dir = find_run(run, logs_dir)
    best = run_dir / "best.pt"
    if not best.is_file():
        raise ConfigError(f"{run_dir}: has no best.pt yet (no evaluation finished)")
    target = Path(out) if out is not None else Path(models_dir) / f"{read_run(run_dir)['name']}.pt"
    return publish(best, target, force)


# --------------------------------------------------------------------------------------------- logging
class RunLogger:
    """The run's numbers through torchrl's loggers: ``CSVLogger`` always (``<run>/csv/scalars/NAME.csv``,
    lines ``step,value``), ``TensorboardLogger`` when ``tensorboard`` is installed (``<run>/tensorboard/``).
    The step is the number of decisions (frames)."""

    def __init__(self, run_dir: Path):
        from torchrl.record.loggers import CSVLogger

        self.loggers = [CSVLogger(exp_name="csv", log_dir=str(run_dir))]
        if importlib.util.find_spec("tensorboard") is not None:
            from torchrl.record.loggers import TensorboardLogger

            self.loggers.append(TensorboardLogger(exp_name="tensorboard", log_dir=str(run_dir)))

    @property
    def kinds(self) -> list[str]:
        return [type(lg).__name__ for lg in self.loggers]

    def log(self, metrics: dict, step: int) -> None:
        finite = {k: float(v) for k, v in metrics.items() if v is not None and math.isfinite(float(v))}
        for lg in self.loggers:
            lg.log_metrics(finite, step=step)

    def close(self) -> None:
        for lg in self.loggers:
            lg.shutdown()


EVAL_FIELDS = ["frames", "slots", "updates", "seconds", "eval_return", "eval_ci95", "best_eval"]


def reference_line(world: WorldConfig, gamma: float) -> dict | None:
    """The learning curve's reference: the exact optimum from the standard start where the world is
    solvable (one UAV, N <= 5; :func:`cw_marl.solvers.api.solve_world`, the numbers of ``cw-marl solve``),
    else an upper bound from :mod:`cw_marl.bounds` where that package is there, else None."""
    if world.n_uavs == 1 and world.n_users <= 5:
        from cw_marl.solvers.api import solve_world

        sol = solve_world(world, gamma)
        return {"kind": "optimum", "value": float(sol["value_stationary"]), "method": sol["method"],
                "memory_cap": sol.get("memory_cap"), "cap_error": sol.get("cap_error"),
                "command": "cw-marl solve (same world, gamma)"}
    return _bound_line(world, gamma)


def _bound_line(world: WorldConfig, gamma: float) -> dict | None:
    """Where no exact optimum is computed: the smallest valid upper bound of :mod:`cw_marl.bounds`
    (``upper_bounds(world, gamma)``, the numbers of ``cw-marl bound``) when that package is there, else None."""
    if importlib.util.find_spec("cw_marl.bounds") is None:
        return None
    from cw_marl.bounds import upper_bounds

    b = upper_bounds(world, gamma)
    return {"kind": "bound", "value": float(b["upper_bound"]), "name": b["best"],
            "command": "cw-marl bound (same world, gamma)"}


# -------------------------------------------------------------------------------------------- training
@dataclass
class TrainResult:
    run: str
    run_dir: Path
    model_path: Path            # the run's best.pt
    published: Path | None      # ``out`` where the best policy was published, else None
    frames: int
    slots: int
    updates: int
    best_eval: float
    seconds: float
    stopped_by: str
    learning_curve: Path | None = None
    reference: dict | None = None


def _evaluate(world: WorldConfig, net: QNetwork, cfg: DQNConfig, episodes: int, seed: int = 12345):
    ev = evaluate(world, DQNBatchedPolicy(world, net), cfg.gamma, episodes=episodes, seed=seed,
                  batch_size=min(episodes, 4096))
    return ev.mean_return, ev.ci95


def train(world: WorldConfig, cfg: DQNConfig, run: str, logs_dir: str | Path = "logs", minutes: float | None = None,
          resume: bool | str | Path = False, progress: bool = True, out: str | Path | None = None,
          force: bool = False, reference: bool = False, models_dir: str | Path | None = None,
          clock: str = "wall") -> TrainResult:
    """Train in a new run folder ``<logs_dir>/runs/<run>-<time>/`` (see the module docstring).

    ``resume``: ``True`` continues the latest run called ``run``, a path or folder name continues that run.
    ``out``: publish the best policy there at the end (refused up front if it exists, unless ``force``).
    ``reference``: compute the learning curve's reference line (:func:`reference_line`: the exact optimum
    for N <= 5, about a minute of CPU at N = 4, more at N = 5; ``cw-marl train`` asks for it). ``models_dir`` is not
    used (training never writes to models/ unless ``out`` says so); it is accepted for callers of the old
    signature. ``clock``: what ``minutes`` counts, ``"wall"`` (wall-clock) or ``"cpu"`` (this process's CPU time,
    i.e. one core's minutes with one torch thread: a study running several trainings beside other work on
    shared cores gives each the same training however busy the machine is).
    """
    del models_dir
    check_choice("clock", clock, ("wall", "cpu"))
    now = time.process_time if clock == "cpu" else time.perf_counter
    cfg = cfg.validated()
    if world.n_uavs != 1:
        raise ConfigError(f"n_uavs must be 1 for the recurrent DQN (it trains one UAV), got {world.n_uavs}")
    if minutes is not None and not (isinstance(minutes, (int, float)) and minutes > 0 and math.isfinite(minutes)):
        raise ConfigError(f"minutes must be a number > 0, got {minutes!r}")
    if out is not None:
        check_publish_target(out, force)
    seed_everything(cfg.seed)
    torch.set_num_threads(cfg.torch_threads)
    net = QNetwork(world.n_users, cfg, world.obs_mode, travel=world.topology.travel,
                   activity=(world.activity.p, world.activity.q))
    target = copy_network(net)
    optim = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    frames = slots = updates = 0
    best = -math.inf
    if resume:
        run_dir = find_run(run if resume is True else resume, logs_dir)
        last_path = run_dir / "last.pt"
        if not last_path.exists():
            raise ConfigError(f"--resume: no checkpoint at {last_path} to resume from")
        blob = read_checkpoint(last_path)
        if blob["world"] != world.env_kwargs() or learner_as_trained(blob["learner"]) != cfg.to_dict():
            raise ConfigError(f"--resume: {last_path} was trained with another env or learner config")
        net.load_state_dict(blob["model"])
        target.load_state_dict(blob["target"])
        optim.load_state_dict(blob["optimizer"])
        frames, slots, updates, best = (int(blob["frames"]), int(blob["slots"]), int(blob["updates"]),
                                        float(blob["best_eval"]))
        torch.set_rng_state(blob["rng"])
        info = read_run(run_dir)
        run = info["name"]
    else:
        run_dir = new_run_dir(logs_dir, run)
        info = {"name": run, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "world": world.env_kwargs(), "learner": cfg.to_dict(), "gamma": cfg.gamma}
    last_path = run_dir / "last.pt"
    model_path = run_dir / "best.pt"
    info.update(status="running", run_dir=str(run_dir))
    _write_json(run_dir / "run.json", info)
    env = ChaseOrWaitTorchEnv(batch_size=cfg.batch_envs, seed=cfg.seed + frames, world=world, decision_level=True,
                              random_start=cfg.random_start)
    policy, egreedy = net.exploring(cfg)
    egreedy.eps.fill_(epsilon_at(cfg, frames))
    collector = Collector(env, net, policy, cfg.hidden, n_max_of(world), world.obs_mode,
                          opening_len=cfg.slice_len if cfg.opening_slices else 0)
    replay = make_replay(cfg)
    openings = make_opening_replay(cfg) if cfg.opening_slices else None
    metrics_path = run_dir / "metrics.csv"
    evals_path = run_dir / "evaluations.csv"
    new_file = not metrics_path.exists()
    metrics = metrics_path.open("a", newline="")
    evals = evals_path.open("a", newline="")
    writer = csv.writer(metrics)
    eval_writer = csv.writer(evals)
    if new_file:
        writer.writerow(["frames", "slots", "updates", "seconds", "frames_per_s", "slots_per_s", "epsilon", "loss",
                         "eval_return", "eval_ci95"])
        eval_writer.writerow(EVAL_FIELDS)
    logger = RunLogger(run_dir)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.total_frames, initial=frames, unit="fr", unit_scale=True, desc=run, disable=None)
    t0, c0 = time.perf_counter(), now()
    deadline = None if minutes is None else c0 + 60.0 * minutes
    frames_per_collect = cfg.batch_envs * cfg.steps_per_collect
    next_eval = (frames // cfg.eval_every_frames + 1) * cfg.eval_every_frames
    loss_value = float("nan")
    eval_return, eval_ci = float("nan"), float("nan")
    stopped_by = "total_frames"
    start_frames, start_slots = frames, slots
    stopped: BaseException | None = None

    def checkpoint_last() -> None:
        save_checkpoint(last_path, world, cfg, net, target=target.state_dict(), optimizer=optim.state_dict(),
                        frames=frames, slots=slots, updates=updates, best_eval=best, rng=torch.get_rng_state())

    def evaluation(elapsed: float) -> None:
        nonlocal eval_return, eval_ci, best
        eval_return, eval_ci = _evaluate(world, net, cfg, cfg.eval_episodes)
        if eval_return > best or not model_path.exists():
            best = max(best, eval_return)
            save_checkpoint(model_path, world, cfg, net, frames=frames, slots=slots, updates=updates,
                            best_eval=best, eval_ci95=eval_ci, run=run)
        eval_writer.writerow([frames, slots, updates, round(elapsed, 2), eval_return, eval_ci, best])
        evals.flush()
        logger.log({"eval_return": eval_return, "eval_ci95": eval_ci, "best_eval": best}, step=frames)

    try:
        try:
            while frames < cfg.total_frames:
                if deadline is not None and now() > deadline:
                    stopped_by = "minutes"
                    break
                batch = collector.collect(cfg.steps_per_collect)
                replay.extend(batch)
                opening = collector.take_openings()
                if openings is not None and opening is not None:
                    openings.extend(opening)
                frames += frames_per_collect
                slots += int(batch["slots"].sum())
                egreedy.step(frames_per_collect)
                done = frames / cfg.total_frames
                if deadline is not None:
                    done = max(done, (now() - c0) / (60.0 * minutes))
                lr_now = learning_rate_at(cfg, done)
                # updates need enough replay: after a resume the buffer refills first (one slice per copy)
                if frames >= cfg.learning_starts and frames - start_frames >= cfg.slice_len * cfg.batch_envs:
                    for _ in range(cfg.updates_per_collect):
                        sample = training_batch(replay, openings, cfg)
                        loss, _ = td_loss(net, target, sample, cfg)
                        loss_value = float(loss.detach())
                        if not math.isfinite(loss_value):
                            raise TrainingError(f"loss became {loss_value} at frame {frames}; the last good "
                                                f"checkpoints are kept ({model_path}, {last_path})")
                        optim.zero_grad()
                        loss.backward()
                        torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
                        for group in optim.param_groups:
                            group["lr"] = lr_now
                        optim.step()
                        soft_update(target, net, cfg.tau)
                        updates += 1
                elapsed = time.perf_counter() - t0
                if frames >= next_eval or frames >= cfg.total_frames:
                    next_eval += cfg.eval_every_frames
                    evaluation(elapsed)
                    checkpoint_last()
                elapsed = time.perf_counter() - t0
                fps, sps = (frames - start_frames) / elapsed, (slots - start_slots) / elapsed
                writer.writerow([frames, slots, updates, round(elapsed, 2), round(fps), round(sps),
                                 round(float(egreedy.eps), 4), loss_value, eval_return, eval_ci])
                logger.log({"loss": loss_value, "epsilon": float(egreedy.eps), "lr": lr_now, "frames_per_s": fps,
                            "slots_per_s": sps, "updates": updates}, step=frames)
                if bar is not None:
                    bar.update(frames_per_collect)
                    bar.set_postfix(fps=f"{fps:,.0f}", eps=f"{float(egreedy.eps):.2f}", loss=f"{loss_value:.4f}",
                                    eval=f"{eval_return:.3f}")
        finally:
            if bar is not None:
                bar.close()
        # a final evaluation unless one just happened
        if stopped_by == "minutes" or not math.isfinite(eval_return):
            evaluation(time.perf_counter() - t0)
        checkpoint_last()
        seconds = time.perf_counter() - t0
        info["status"] = "finished"
    except BaseException as exc:
        info["status"] = f"stopped: {type(exc).__name__}"
        stopped = exc
        raise
    finally:
        metrics.close()
        evals.close()
        logger.close()
        info.update(frames=frames, slots=slots, updates=updates, best_eval=best, stopped_by=stopped_by)
        _write_json(run_dir / "run.json", info)
        if isinstance(stopped, TrainingError) and model_path.exists():
            from cw_marl.viz.learning_curves import write_learning_curve

            write_learning_curve(run_dir)  # the curve up to the failure
    published = publish(model_path, out, force) if out is not None else None
    ref = info.get("reference")
    if reference and (ref is None or info.get("world") != world.env_kwargs()):
        ref = reference_line(world, cfg.gamma)
        info["reference"] = ref
        _write_json(run_dir / "run.json", info)
    from cw_marl.viz.learning_curves import write_learning_curve

    curve = write_learning_curve(run_dir)
    return TrainResult(run, run_dir, model_path, published, frames, slots, updates, best, seconds, stopped_by,
                       curve, ref)
