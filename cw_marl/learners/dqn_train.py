"""Training loop of the recurrent DQN: collect, replay, update, evaluate, checkpoint (CleanRL style).

Run name ``R``: metrics in ``logs/R/metrics.csv``, the resumable state in ``logs/R/last.pt``, the best
policy by evaluation return in ``models/R.pt`` (the late-training drift of a GRU policy is real; the
shipped file is the best evaluated one). ``resume=True`` continues from ``logs/R/last.pt``: weights,
target, optimizer, counters and exploration schedule; the replay buffer refills (it is not saved).
"""

from __future__ import annotations

import csv
import math
import time
import tomllib
from dataclasses import dataclass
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
from cw_marl.learners.dqn_policy import DQNBatchedPolicy, read_checkpoint, save_checkpoint
from cw_marl.model.config import WorldConfig, make_world

ENV_KEYS = ("topology", "n_users", "travel_slots", "p", "q", "reward", "obs_mode")


class TrainingError(RuntimeError):
    """Training could not go on (e.g. a NaN loss); the last good checkpoint is kept."""


def load_config(path: str | Path) -> tuple[str, WorldConfig, DQNConfig]:
    """A TOML experiment: ``name``, ``[env]`` (world keywords) and ``[learner]`` (every hyper-parameter)."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no such config file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from None
    unknown = sorted(set(raw) - {"name", "env", "learner"})
    if unknown:
        raise ValueError(f"{path}: unknown top-level key(s) {unknown}; allowed: name, env, learner")
    env = dict(raw.get("env", {}))
    bad_env = sorted(set(env) - set(ENV_KEYS))
    if bad_env:
        raise ValueError(f"{path}: unknown [env] key(s) {bad_env}; allowed: {list(ENV_KEYS)}")
    learner = DQNConfig.from_dict(dict(raw.get("learner", {})))
    world = make_world(**{"obs_mode": "local", **env}, max_slots=learner.max_slots)
    return str(raw.get("name", path.stem)), world, learner


@dataclass
class TrainResult:
    run: str
    model_path: Path
    frames: int
    slots: int
    updates: int
    best_eval: float
    seconds: float
    stopped_by: str


def _evaluate(world: WorldConfig, net: QNetwork, cfg: DQNConfig, episodes: int, seed: int = 12345):
    ev = evaluate(world, DQNBatchedPolicy(world, net), cfg.gamma, episodes=episodes, seed=seed,
                  batch_size=min(episodes, 4096))
    return ev.mean_return, ev.ci95


def train(world: WorldConfig, cfg: DQNConfig, run: str, models_dir: str | Path = "models",
          logs_dir: str | Path = "logs", minutes: float | None = None, resume: bool = False,
          progress: bool = True, out: str | Path | None = None) -> TrainResult:
    cfg = cfg.validated()
    if world.n_uavs != 1:
        raise ValueError("the recurrent DQN trains one UAV (n_uavs = 1)")
    log_dir = Path(logs_dir) / run
    log_dir.mkdir(parents=True, exist_ok=True)
    model_path = Path(out) if out else Path(models_dir) / f"{run}.pt"
    last_path = log_dir / "last.pt"
    seed_everything(cfg.seed)
    torch.set_num_threads(cfg.torch_threads)
    net = QNetwork(world.n_users, cfg, world.obs_mode)
    target = copy_network(net)
    optim = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    frames = slots = updates = 0
    best = -math.inf
    if resume:
        if not last_path.exists():
            raise ValueError(f"--resume: no checkpoint at {last_path} to resume from")
        blob = read_checkpoint(last_path)
        if blob["world"] != world.env_kwargs() or blob["learner"] != cfg.to_dict():
            raise ValueError(f"--resume: {last_path} was trained with another env or learner config")
        net.load_state_dict(blob["model"])
        target.load_state_dict(blob["target"])
        optim.load_state_dict(blob["optimizer"])
        frames, slots, updates, best = (int(blob["frames"]), int(blob["slots"]), int(blob["updates"]),
                                        float(blob["best_eval"]))
        torch.set_rng_state(blob["rng"])
    env = ChaseOrWaitTorchEnv(batch_size=cfg.batch_envs, seed=cfg.seed + frames, world=world, decision_level=True)
    policy, egreedy = net.exploring(cfg)
    egreedy.eps.fill_(epsilon_at(cfg, frames))
    collector = Collector(env, net, policy, cfg.hidden, n_max_of(world), world.obs_mode,
                          opening_len=cfg.slice_len if cfg.opening_slices else 0)
    replay = make_replay(cfg)
    openings = make_opening_replay(cfg) if cfg.opening_slices else None
    metrics_path = log_dir / "metrics.csv"
    new_file = not metrics_path.exists() or not resume
    metrics = metrics_path.open("w" if new_file else "a", newline="")
    writer = csv.writer(metrics)
    if new_file:
        writer.writerow(["frames", "slots", "updates", "seconds", "frames_per_s", "slots_per_s", "epsilon", "loss",
                         "eval_return", "eval_ci95"])
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.total_frames, initial=frames, unit="fr", unit_scale=True, desc=run, disable=None)
    t0 = time.perf_counter()
    deadline = None if minutes is None else t0 + 60.0 * minutes
    frames_per_collect = cfg.batch_envs * cfg.steps_per_collect
    next_eval = (frames // cfg.eval_every_frames + 1) * cfg.eval_every_frames
    loss_value = float("nan")
    eval_return, eval_ci = float("nan"), float("nan")
    stopped_by = "total_frames"
    start_frames, start_slots = frames, slots

    def checkpoint_last() -> None:
        save_checkpoint(last_path, world, cfg, net, target=target.state_dict(), optimizer=optim.state_dict(),
                        frames=frames, slots=slots, updates=updates, best_eval=best, rng=torch.get_rng_state())

    try:
        while frames < cfg.total_frames:
            if deadline is not None and time.perf_counter() > deadline:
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
            progress = frames / cfg.total_frames
            if deadline is not None:
                progress = max(progress, (time.perf_counter() - t0) / (60.0 * minutes))
            lr_now = learning_rate_at(cfg, progress)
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
            if frames >= next_eval or frames >= cfg.total_frames:
                next_eval += cfg.eval_every_frames
                eval_return, eval_ci = _evaluate(world, net, cfg, cfg.eval_episodes)
                if eval_return > best:
                    best = eval_return
                    save_checkpoint(model_path, world, cfg, net, frames=frames, slots=slots, updates=updates,
                                    best_eval=best, eval_ci95=eval_ci, run=run)
                checkpoint_last()
            elapsed = time.perf_counter() - t0
            writer.writerow([frames, slots, updates, round(elapsed, 2), round((frames - start_frames) / elapsed),
                             round((slots - start_slots) / elapsed), round(float(egreedy.eps), 4), loss_value,
                             eval_return, eval_ci])
            if bar is not None:
                bar.update(frames_per_collect)
                bar.set_postfix(fps=f"{(frames - start_frames) / elapsed:,.0f}", eps=f"{float(egreedy.eps):.2f}",
                                loss=f"{loss_value:.4f}", eval=f"{eval_return:.3f}")
    finally:
        metrics.close()
        if bar is not None:
            bar.close()
    # a final evaluation unless one just happened
    if stopped_by == "minutes" or not math.isfinite(eval_return):
        eval_return, eval_ci = _evaluate(world, net, cfg, cfg.eval_episodes)
        if eval_return > best or not model_path.exists():
            best = max(best, eval_return)
            save_checkpoint(model_path, world, cfg, net, frames=frames, slots=slots, updates=updates,
                            best_eval=best, eval_ci95=eval_ci, run=run)
    checkpoint_last()
    return TrainResult(run, model_path, frames, slots, updates, best, time.perf_counter() - t0, stopped_by)
