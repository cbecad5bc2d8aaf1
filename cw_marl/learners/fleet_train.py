"""Training loop, checkpoints and the evaluator's policy of the learned fleet (:mod:`cw_marl.learners.fleet_dqn`).

A run writes to its own folder ``logs/runs/<name>-<UTC time>/`` (the helpers of
:mod:`cw_marl.learners.dqn_train`): ``metrics.csv`` (one row per collect), ``evaluations.csv`` (the learning
curve), ``csv/scalars/*.csv`` through torchrl's loggers, ``best.pt`` (best evaluation) and ``last.pt``
(with the target network and optimizer), ``run.json`` and ``learning_curve.png``.

A checkpoint is ``{"format": "cw-marl-fleet-dqn", "format_version": 1, "world": ..., "learner": ...,
"n_uavs": M, "mixer": ..., "model": state_dict}`` (``torch.load(weights_only=True)``). Loading it for a world
of another ``n_uavs`` or ``n_users``, or loading a single-UAV checkpoint (``cw-marl-dqn``) for a fleet,
is refused with one :class:`~cw_marl.model.validation.ConfigError` line naming the field.

Evaluation runs the greedy fleet through :func:`cw_marl.evaluate.evaluate` as a
:class:`FleetBatchedPolicy`, slot by slot as in training, on the user's world (common random numbers with
the team optimum and the fleet baselines).
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from cw_marl.core import BatchedCore
from cw_marl.envs.torchrl_env import ChaseOrWaitTorchEnv
from cw_marl.evaluate import evaluate
from cw_marl.learners.dqn import copy_network, epsilon_at, learning_rate_at, seed_everything, soft_update
from cw_marl.learners.dqn_policy import FORMAT as SINGLE_FORMAT
from cw_marl.learners.dqn_policy import load_blob, save_checkpoint
from cw_marl.learners.dqn_train import (
    EVAL_FIELDS,
    RunLogger,
    TrainingError,
    TrainResult,
    _write_json,
    new_run_dir,
)
from cw_marl.learners.fleet_dqn import (
    FleetCollector,
    FleetDQNConfig,
    FleetLearner,
    FleetQNetwork,
    PreviousPosition,
    greedy,
    make_replay,
    network_features,
    td_loss,
    training_batch,
    training_world,
    uav_features,
    with_previous,
)
from cw_marl.model.config import WorldConfig, make_world
from cw_marl.model.validation import ConfigError, check_choice

FORMAT = "cw-marl-fleet-dqn"
FORMAT_VERSION = 1
#: episodes of the training-time evaluations (every ``eval_every_frames``) and of the final selection
#: (``select_top``): two sets of their own, neither the studies' nor ``cw-marl evaluate``'s (seed 0)
EVAL_SEED, SELECT_SEED = 12345, 2718
#: what the time reserved for the final evaluation and the selection is multiplied by (see ``train_fleet``)
SELECT_MARGIN = 1.25


def demonstration(world: WorldConfig, cfg: FleetDQNConfig) -> tuple[object | None, int]:
    """``(rule, copies)``: the fleet rule ``cfg.demonstrator`` built by the registry on the training world
    and how many env copies it flies (``round(demo_share * batch_envs)``); ``(None, 0)`` without one. A rule
    that cannot fly this world (spaced round robin off a ring) is refused in one line."""
    if cfg.demonstrator == "none":
        return None, 0
    from cw_marl.policies.registry import PolicyUnavailableError, make_policy

    try:
        rule, _ = make_policy(cfg.demonstrator, world, cfg.gamma)
    except PolicyUnavailableError as exc:
        raise ConfigError(f"demonstrator {cfg.demonstrator!r} cannot fly this world: {exc}") from None
    return rule, round(cfg.demo_share * cfg.batch_envs)


# ------------------------------------------------------------------------------------------ the policy
class FleetBatchedPolicy:
    """The greedy learned fleet on the batched core: every UAV, every slot, reads its own memory-mode
    observation (the team memory with ``share_observations``) and its own GRU state, as in training."""

    name = "fleet_dqn"

    def __init__(self, world: WorldConfig, net: FleetQNetwork):
        check_fleet_world(world, net.n_users, net.n_uavs, "the fleet network")
        self.world = world
        self.net = net

    def reset(self, core: BatchedCore) -> None:
        check_fleet_world(core.world, self.net.n_users, self.net.n_uavs, "the fleet network")
        self.state = self.net.initial_state(core.batch_size)
        self.previous = PreviousPosition(torch.from_numpy(core.observations("memory")))

    @torch.no_grad()
    def act(self, core: BatchedCore) -> np.ndarray:
        obs = torch.from_numpy(core.observations("memory"))
        self.previous.update(obs)
        q, self.state = self.net.step(network_features(self.net, obs, self.previous), self.state)
        mask = torch.from_numpy(core.action_mask().astype(bool))
        return greedy(q, mask).numpy()


def check_fleet_world(world: WorldConfig, n_users: int, n_uavs: int, what: object) -> None:
    """Refuse (one-line ConfigError naming the field) a world the fleet network cannot fly."""
    if world.n_uavs != n_uavs:
        raise ConfigError(f"n_uavs: {what} was trained for n_uavs = {n_uavs}, this world has n_uavs = "
                          f"{world.n_uavs} (train a fleet of {world.n_uavs}: cw-marl train --n-uavs {world.n_uavs})")
    if world.n_users != n_users:
        raise ConfigError(f"n_users: {what} was trained for n_users = {n_users}, this world has n_users = "
                          f"{world.n_users}")


# ---------------------------------------------------------------------------------------- checkpoints
def save_fleet_checkpoint(path: str | Path, world: WorldConfig, cfg: FleetDQNConfig, learner: FleetLearner,
                          **extra) -> Path:
    """The single-UAV writer (atomic, weights_only-loadable) with this format, ``n_uavs`` and the mixer."""
    return save_checkpoint(path, world, cfg, learner, format=FORMAT, format_version=FORMAT_VERSION,
                           n_uavs=world.n_uavs, mixer=cfg.mixer, **extra)


def read_fleet_checkpoint(path: str | Path, n_uavs: int | None = None) -> dict:
    """Load and check a fleet checkpoint; refuse anything else in one line (``n_uavs``: the fleet size it is
    asked to fly, for the message about a single-UAV checkpoint)."""
    path = Path(path)
    blob = load_blob(path)
    if isinstance(blob, dict) and blob.get("format") == SINGLE_FORMAT:
        asked = f"a fleet of {n_uavs}" if n_uavs else "a fleet"
        raise ConfigError(f"n_uavs: {path} is a single-UAV DQN checkpoint (n_uavs = 1) and cannot fly {asked}; "
                          f"train a fleet checkpoint (cw-marl train --n-uavs M)")
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise ConfigError(f"{path}: not a {FORMAT} checkpoint")
    if blob.get("format_version") != FORMAT_VERSION:
        raise ConfigError(f"{path}: format version {blob.get('format_version')!r}, this cw-marl reads "
                          f"version {FORMAT_VERSION}")
    for key in ("world", "learner", "model", "n_uavs"):
        if key not in blob:
            raise ConfigError(f"{path}: checkpoint lacks {key!r}")
    return blob


def load_fleet(path: str | Path, world: WorldConfig | None = None
               ) -> tuple[WorldConfig, FleetDQNConfig, FleetLearner]:
    """The checkpoint's world (or ``world``, which must have its ``n_uavs`` and ``n_users``), learner config
    and learner (network and mixer), in eval mode."""
    blob = read_fleet_checkpoint(path, None if world is None else world.n_uavs)
    trained = make_world(**blob["world"])
    cfg = FleetDQNConfig.from_dict(dict(blob["learner"]))
    if world is None:
        world = trained
    check_fleet_world(world, trained.n_users, int(blob["n_uavs"]), path)
    learner = FleetLearner(trained.n_users, trained.n_uavs, cfg, value_scale(trained, cfg), world.topology.travel)
    try:
        learner.load_state_dict(blob["model"], strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise ConfigError(f"{path}: weights do not fit the network of its own config ({first})") from None
    learner.eval()
    return world, cfg, learner


def load_fleet_policy(path: str | Path, world: WorldConfig | None = None) -> FleetBatchedPolicy:
    """A fleet checkpoint as a batched policy for :func:`cw_marl.evaluate.evaluate` (``cw-marl evaluate``)."""
    world, _, learner = load_fleet(path, world)
    return FleetBatchedPolicy(world, learner.net)


class LoadedFleetPolicy:
    """A fleet checkpoint ready to drive ``ChaseOrWaitEnv(**env_config)`` (the fleet analogue of
    ``cw_marl.load_policy``): ``act(observations)`` maps the UAVs' PettingZoo observations (memory mode,
    target actions) to ``{uav_m: target}`` and keeps each UAV's GRU state between calls; ``reset()``
    starts a new episode. Every UAV's state moves every slot, in flight too, as in training.

    :meth:`uav_step` is one UAV acting on its own observation (decentralised execution): what the policy
    service runs for a session per UAV. It equals :meth:`act` (and the evaluators' :class:`FleetBatchedPolicy`);
    a network with ``see_others`` also needs the users the other UAVs hover over or fly to.
    """

    def __init__(self, path: str | Path, world: WorldConfig | None = None):
        self.path = Path(path)
        self.world, self.config, learner = load_fleet(path, world)
        self.net = learner.net
        self.n_uavs = self.world.n_uavs
        self.agents = [f"uav_{m}" for m in range(self.n_uavs)]
        self.env_config = {**self.world.env_kwargs(), "obs_mode": "memory", "action_space": "target"}
        self.uav_world = replace(self.world, obs_mode="memory")  # what one UAV's observation is checked against
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode (``seed`` for symmetry with env.reset; the policy is greedy)."""
        self.state = self.net.initial_state(1)
        self.previous: PreviousPosition | None = None  # from the episode's first observations
        self.last_q_values: np.ndarray | None = None

    @torch.no_grad()
    def act(self, observations: dict) -> dict:
        from cw_marl.learners.dqn_policy import check_uav_observation

        obs, masks = [], []
        for agent in self.agents:
            if agent not in observations:
                raise ValueError(f"observations must hold every UAV ({', '.join(self.agents)}); {agent} is missing")
            o, k, _, _ = check_uav_observation(self.uav_world, observations[agent]["observation"],
                                               observations[agent]["action_mask"])
            obs.append(o)
            masks.append(k)
        obs = torch.from_numpy(np.stack(obs))[None]
        if self.previous is None:
            self.previous = PreviousPosition(obs)
        self.previous.update(obs)
        q, self.state = self.net.step(network_features(self.net, obs, self.previous), self.state)
        action = greedy(q, torch.from_numpy(np.stack(masks).astype(bool))[None])[0]
        self.last_q_values = q[0].numpy()
        return {agent: int(action[m]) for m, agent in enumerate(self.agents)}

    def uav_memory(self) -> dict:
        """A fresh memory of one UAV for :meth:`uav_step`: its GRU state ``[1, H]`` and, for networks with
        ``previous_position``, its last and previous one-hot positions ``[1, N]`` (None before its first slot)."""
        return {"state": self.net.initial_state(1)[:, 0], "last": None, "prev": None}

    @torch.no_grad()
    def uav_step(self, uav: np.ndarray, obs: np.ndarray, mask: np.ndarray, memories: list[dict],
                 others: list[np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, list[dict]]:
        """Rows of single UAVs: indices ``uav [B]``, checked observations ``obs [B, D]``, masks ``[B, N]`` and
        memories (:meth:`uav_memory`) -> ``(target [B], q [B, N] unmasked, next memories)``; the memories
        given are not changed.

        A network with ``see_others`` also reads, per row, ``others``: the users the fleet's other
        ``M - 1`` UAVs hover over or fly to this slot (the position block of their own observations), the
        input :func:`fleet_features` builds from the whole fleet's observations."""
        if self.net.see_others and others is None:
            raise ValueError("others: this fleet network (see_others) reads the users the other UAVs hover over "
                             "or fly to; give them per row")
        obs_t = torch.from_numpy(obs)
        feats = uav_features(obs_t, torch.from_numpy(np.asarray(uav, dtype=np.int64)), self.n_uavs)
        if self.net.see_others:  # how many other UAVs hover over or head for each user, as fleet_features
            users = torch.from_numpy(np.stack([np.asarray(u, dtype=np.int64) for u in others]))  # [B, M - 1]
            counts = torch.nn.functional.one_hot(users, self.world.n_users).sum(dim=-2).to(feats.dtype)
            feats = torch.cat([feats, counts], dim=-1)
        previous = PreviousPosition(obs_t)  # rows without a past: their first slot
        for i, m in enumerate(memories):
            if m["last"] is not None:
                previous.last[i], previous.prev[i] = m["last"], m["prev"]
        previous.update(obs_t)
        feats = with_previous(self.net, feats, previous)
        q, state = self.net.step(feats[:, None], torch.cat([m["state"] for m in memories])[:, None])
        action = greedy(q[:, 0], torch.from_numpy(np.asarray(mask).astype(bool)))
        out = [{"state": state[i:i + 1, 0], "last": previous.last[i].clone(), "prev": previous.prev[i].clone()}
               for i in range(len(memories))]
        return action.numpy(), q[:, 0].numpy(), out


# ------------------------------------------------------------------------------------------- training
def value_scale(world: WorldConfig, cfg: FleetDQNConfig) -> float:
    """The network's unit of value: one UAV's largest discounted return ``R / (1 - gamma)`` with
    ``scale_values``, else 1."""
    return float(world.reward / (1.0 - cfg.gamma)) if cfg.scale_values else 1.0


def reference_line(world: WorldConfig, gamma: float) -> dict | None:
    """The exact team optimum (shared observations; on a decentralised world the centralised reference)
    where the team solver holds the world (M = 2, N <= 5), else None."""
    if world.n_uavs != 2 or world.n_users > 5:
        return None
    from cw_marl.solvers.api import solve_world

    sol = solve_world(replace(world, share_observations=True), gamma)
    return {"kind": "optimum", "value": float(sol["value_stationary"]), "method": sol["method"],
            "command": "cw-marl solve --n-uavs 2 (same world, gamma)"}


def train_fleet(world: WorldConfig, cfg: FleetDQNConfig, name: str, logs_dir: str | Path = "logs",
                minutes: float | None = None, progress: bool = False, reference: bool = False,
                clock: str = "wall") -> TrainResult:
    """Train the fleet of ``world`` (``n_uavs`` >= 1) in a new run folder ``<logs_dir>/runs/<name>-<time>/``.

    Stops at ``cfg.total_frames`` or after ``minutes``, then evaluates once more; ``best.pt`` is the best
    evaluated policy. ``reference``: solve the team optimum for the learning curve (M = 2, N <= 5).
    ``clock``: what ``minutes`` counts, as in :func:`cw_marl.learners.dqn_train.train` (``"wall"`` or
    ``"cpu"``, this process's CPU time, so runs side by side on shared cores get the same work).
    """
    cfg = cfg.validated()
    check_choice("clock", clock, ("wall", "cpu"))
    now = time.process_time if clock == "cpu" else time.perf_counter
    if minutes is not None and not (isinstance(minutes, (int, float)) and minutes > 0 and math.isfinite(minutes)):
        raise ConfigError(f"minutes must be a number > 0, got {minutes!r}")
    seed_everything(cfg.seed)
    torch.set_num_threads(cfg.torch_threads)
    M, N = world.n_uavs, world.n_users
    cpu0, c0 = time.process_time(), now()  # the budget counts the setup too (building the env, the kernels)
    learner = FleetLearner(N, M, cfg, value_scale(world, cfg), world.topology.travel)
    target = copy_network(learner)
    optim = torch.optim.Adam(learner.parameters(), lr=cfg.lr)
    run_dir = new_run_dir(logs_dir, name)
    info = {"name": name, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "kind": "fleet",
            "world": world.env_kwargs(), "learner": cfg.to_dict(), "gamma": cfg.gamma, "n_uavs": M,
            "status": "running", "run_dir": str(run_dir)}
    _write_json(run_dir / "run.json", info)
    env = ChaseOrWaitTorchEnv(batch_size=cfg.batch_envs, seed=cfg.seed, world=training_world(world, cfg.max_slots),
                              random_start=cfg.random_start)
    collector = FleetCollector(env, learner.net, *demonstration(env.core.world, cfg))
    replay = make_replay(cfg)
    best_path, last_path = run_dir / "best.pt", run_dir / "last.pt"
    candidates: list[dict] = []  # the select_top best-evaluated networks so far, best first (select_best)
    seconds_per_episode = 0.0    # of the last evaluation, on the run's clock: what the selection will cost
    metrics = (run_dir / "metrics.csv").open("w", newline="")
    evals = (run_dir / "evaluations.csv").open("w", newline="")
    writer, eval_writer = csv.writer(metrics), csv.writer(evals)
    writer.writerow(["frames", "slots", "updates", "seconds", "frames_per_s", "epsilon", "lr", "loss", "q_mean",
                     "eval_return", "eval_ci95"])
    eval_writer.writerow(EVAL_FIELDS)
    logger = RunLogger(run_dir)
    frames = updates = 0
    best = -math.inf
    eval_return = eval_ci = loss_value = q_mean = float("nan")
    stopped_by = "total_frames"
    frames_per_collect = cfg.batch_envs * cfg.steps_per_collect
    next_eval = cfg.eval_every_frames
    t0 = time.perf_counter()
    deadline = None if minutes is None else c0 + 60.0 * minutes

    def evaluation() -> None:
        nonlocal eval_return, eval_ci, best, seconds_per_episode
        learner.eval()
        c = now()
        ev = evaluate(world, FleetBatchedPolicy(world, learner.net), cfg.gamma, episodes=cfg.eval_episodes,
                      seed=EVAL_SEED, batch_size=min(cfg.eval_episodes, 4096))
        seconds_per_episode = (now() - c) / cfg.eval_episodes
        learner.train()
        eval_return, eval_ci = ev.mean_return, ev.ci95
        if cfg.select_top:
            remember(candidates, cfg.select_top, learner, eval_return, frames, updates)
        if eval_return > best:
            best = eval_return
            save_fleet_checkpoint(best_path, world, cfg, learner, frames=frames, updates=updates, best_eval=best,
                                  eval_ci95=eval_ci, run=name)
        eval_writer.writerow([frames, frames, updates, round(time.perf_counter() - t0, 2), eval_return, eval_ci, best])
        evals.flush()
        logger.log({"eval_return": eval_return, "eval_ci95": eval_ci, "best_eval": best}, step=frames)

    try:
        while frames < cfg.total_frames:
            # the selection at the end runs inside the budget: stop early by what it and the final evaluation
            # would cost if the run stopped now (the networks kept so far and the last one), estimated from
            # the last evaluation, with a margin (reserving the selection alone, without a margin, ring16_m3
            # ran 15.3 CPU-minutes of 15: logs/fleet_study_select_seed0)
            after = cfg.eval_episodes + cfg.select_episodes * (len(candidates) + 1)
            reserve = SELECT_MARGIN * seconds_per_episode * after if cfg.select_top else 0.0
            if deadline is not None and now() > deadline - reserve:
                stopped_by = "minutes"
                break
            eps = epsilon_at(cfg, frames)
            replay.extend(collector.collect(cfg.steps_per_collect, eps))
            frames += frames_per_collect
            done = frames / cfg.total_frames
            if deadline is not None:
                done = max(done, (now() - c0) / (60.0 * minutes))
            lr_now = learning_rate_at(cfg, done)
            if frames >= max(cfg.learning_starts, cfg.slice_len * cfg.batch_envs):
                for _ in range(cfg.updates_per_collect):
                    loss, stats = td_loss(learner, target, training_batch(replay, cfg), cfg)
                    loss_value, q_mean = float(loss.detach()), stats["q_mean"]
                    if not math.isfinite(loss_value):
                        raise TrainingError(f"loss became {loss_value} at frame {frames}; the best checkpoint "
                                            f"so far is kept ({best_path})")
                    optim.zero_grad()
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(learner.parameters(), cfg.grad_clip)
                    for group in optim.param_groups:
                        group["lr"] = lr_now
                    optim.step()
                    soft_update(target, learner, cfg.tau)
                    updates += 1
            if frames >= next_eval:
                next_eval += cfg.eval_every_frames
                evaluation()
            elapsed = time.perf_counter() - t0
            writer.writerow([frames, frames, updates, round(elapsed, 2), round(frames / elapsed), round(eps, 4),
                             lr_now, loss_value, q_mean, eval_return, eval_ci])
            logger.log({"loss": loss_value, "epsilon": eps, "lr": lr_now, "frames_per_s": frames / elapsed,
                        "updates": updates}, step=frames)
            if progress:
                print(f"\r{name}: {frames:,} frames, {frames / elapsed:,.0f}/s, eps {eps:.2f}, loss {loss_value:.4f},"
                      f" eval {eval_return:.3f}", end="", flush=True)
        evaluation()
        save_fleet_checkpoint(last_path, world, cfg, learner, target=target.state_dict(),
                              optimizer=optim.state_dict(), frames=frames, updates=updates, best_eval=best)
        if cfg.select_top:
            if all(c["frames"] != frames for c in candidates):  # the last network, if not among the top
                candidates.append({"frames": frames, "updates": updates, "eval_return": eval_return,
                                   "weights": weights_of(learner)})
            info["selection"] = select_best(world, cfg, learner, candidates, run_dir, name)
        info["status"] = "finished"
    except BaseException as exc:
        info["status"] = f"stopped: {type(exc).__name__}"
        raise
    finally:
        if progress:
            print()
        metrics.close()
        evals.close()
        logger.close()
        seconds = time.perf_counter() - t0
        info.update(frames=frames, slots=frames, updates=updates, best_eval=best, stopped_by=stopped_by,
                    seconds=round(seconds, 1), cpu_seconds=round(time.process_time() - cpu0, 1), clock=clock)
        _write_json(run_dir / "run.json", info)
    ref = reference_line(world, cfg.gamma) if reference else None
    if ref is not None:
        info["reference"] = ref
        _write_json(run_dir / "run.json", info)
    from cw_marl.viz.learning_curves import write_learning_curve

    curve = write_learning_curve(run_dir)
    return TrainResult(name, run_dir, best_path, None, frames, frames, updates, best, seconds, stopped_by, curve, ref)


# --------------------------------------------------------------------------------- the final selection
def weights_of(learner: FleetLearner) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in learner.state_dict().items()}


def remember(candidates: list[dict], top: int, learner: FleetLearner, eval_return: float, frames: int,
             updates: int) -> None:
    """Keep the network just evaluated if it is among the ``top`` best evaluations so far (ties: the earlier
    one stays ahead; a network already kept, evaluated again at the same frame, is not kept twice);
    ``candidates`` stays sorted, best first."""
    if any(c["frames"] == frames for c in candidates):
        return
    if len(candidates) >= top and eval_return <= candidates[-1]["eval_return"]:
        return
    candidates.append({"frames": frames, "updates": updates, "eval_return": eval_return,
                       "weights": weights_of(learner)})
    candidates.sort(key=lambda c: -c["eval_return"])
    del candidates[top:]


def select_best(world: WorldConfig, cfg: FleetDQNConfig, learner: FleetLearner, candidates: list[dict],
                run_dir: Path, name: str) -> dict:
    """Evaluate every candidate (the ``select_top`` best training-time evaluations and the last network) on
    ``cfg.select_episodes`` episodes of their own (:data:`SELECT_SEED`, common random numbers) and write the
    best of them there as ``best.pt``; ``selection.csv`` has every candidate's two returns.

    Why: every training-time evaluation runs the same 1,000 episodes, so the maximum over some 30-60 of
    them favours a network that was lucky on those, and on more episodes the order changes (docs/dqn.md,
    "The final selection"). The candidates are re-scored on new episodes, so the choice is not scored on
    the episodes that made it."""
    scratch = copy_network(learner)
    scratch.eval()
    rows = []
    for c in candidates:
        scratch.load_state_dict(c["weights"])
        ev = evaluate(world, FleetBatchedPolicy(world, scratch.net), cfg.gamma, episodes=cfg.select_episodes,
                      seed=SELECT_SEED, batch_size=min(cfg.select_episodes, 4096))
        rows.append({"frames": c["frames"], "updates": c["updates"], "eval_return": c["eval_return"],
                     "select_return": ev.mean_return, "select_ci95": ev.ci95})
    best = max(range(len(rows)), key=lambda i: rows[i]["select_return"])
    scratch.load_state_dict(candidates[best]["weights"])
    chosen = rows[best]
    save_fleet_checkpoint(run_dir / "best.pt", world, cfg, scratch, frames=chosen["frames"], updates=chosen["updates"],
                          best_eval=chosen["eval_return"], select_return=chosen["select_return"],
                          select_ci95=chosen["select_ci95"], select_episodes=cfg.select_episodes, run=name)
    with (run_dir / "selection.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, ["frames", "updates", "eval_return", "select_return", "select_ci95", "chosen"])
        writer.writeheader()
        for i, row in enumerate(rows):
            writer.writerow({**row, "chosen": int(i == best)})
    return {"episodes": cfg.select_episodes, "seed": SELECT_SEED, "candidates": len(rows), **chosen}


# ------------------------------------------------------------------------------------- for the registry
def is_fleet_checkpoint(path: str | Path) -> bool:
    """Whether ``path`` is a readable fleet checkpoint (for ``cw-marl evaluate`` to pick its loader)."""
    try:
        read_fleet_checkpoint(path)
    except ConfigError:
        return False
    return True


def find_fleet_checkpoint(world: WorldConfig, models_dir: str | Path, gamma: float) -> Path | None:
    """The newest fleet checkpoint in ``models_dir`` trained on exactly ``world`` with this ``gamma``."""
    root = Path(models_dir)
    found = []
    for path in sorted(root.glob("*.pt")) if root.is_dir() else []:
        try:
            blob = read_fleet_checkpoint(path)
        except ConfigError:
            continue
        if blob["world"] == world.env_kwargs() and blob["learner"].get("gamma") == gamma:
            found.append(path)
    return max(found, key=lambda p: p.stat().st_mtime) if found else None


def build_fleet_policy(world: WorldConfig, gamma: float, settings) -> tuple[FleetBatchedPolicy, str]:
    """The registry's ``fleet_dqn``: ``settings.dqn_model`` if it is a fleet checkpoint, else one of this
    world in ``settings.models_dir``, else (``settings.train``) a fresh ``train_fleet`` run of
    ``settings.train_minutes`` under ``logs/``; ``PolicyUnavailableError`` otherwise."""
    from cw_marl.policies.registry import PolicyUnavailableError

    if world.n_uavs < 2:
        raise PolicyUnavailableError("the learned fleet needs n_uavs >= 2 (one UAV: dqn)")
    path = settings.dqn_model if settings.dqn_model is not None and is_fleet_checkpoint(settings.dqn_model) else None
    path = path or find_fleet_checkpoint(world, settings.models_dir, gamma)
    if path is None and settings.train:
        name = f"fleet_{world.topology.name}{world.n_users}_m{world.n_uavs}"
        path = train_fleet(world, FleetDQNConfig(gamma=gamma), name, minutes=settings.train_minutes).model_path
    if path is None:
        raise PolicyUnavailableError(f"no fleet checkpoint in {settings.models_dir}/ for this world (pass --train "
                                     f"to train one)")
    return load_fleet_policy(path, world), str(path)
