"""The off-policy training loop, written once for one UAV and for a fleet: collect, replay, update,
evaluate, keep the best, final selection, budget, resume, run folder. It reads top to bottom (:func:`run`).

What differs between learners is an :class:`Algorithm`: the network, the env copies and collector, the
replay and the TD loss, the greedy policy the evaluator runs, and the checkpoint format.

- :class:`cw_marl.learners.dqn_train.DQNAlgorithm`: one UAV on the **decision-level** MDP (a frame is a
  decision, a flight is one step of ``n`` slots discounted by ``gamma ** n``, eq. 12).
- :class:`cw_marl.learners.fleet_train.FleetAlgorithm`: ``M >= 1`` UAVs on the **slot-level** MDP (a
  frame is one slot of one env copy; the UAVs decide at different slots, so no decision level exists).

Why two algorithms over one loop and not the single UAV as the ``M = 1`` fleet: the two MDPs are
different problems for the learner. The decision-level one skips flight slots, so the GRU sees one step
per decision and the n-step target spans decisions; the slot-level one steps through every slot of a
flight. Running one UAV slot by slot would change what the shipped single-UAV networks learned and
every figure measured with them. The loop, the config base (:mod:`cw_marl.learners.config`), the run
folder and the checkpoint handling are shared, so every feature works for both.

A run folder ``<logs>/runs/<name>-<UTC time>/`` (:mod:`cw_marl.learners.runs`) holds ``metrics.csv``
(one row per collection), ``evaluations.csv`` (one row per evaluation: the learning curve),
``csv/scalars/`` (torchrl's loggers), ``best.pt``, ``last.pt`` (the resumable state: weights, target,
optimiser, counters, RNG, the selection's candidates, the weight average), ``selection.csv`` with
``select_top``, ``run.json`` and ``learning_curve.png``.

**Weight average** (``weight_average = w > 0``): the loop keeps ``avg <- w avg + (1 - w) online`` after
every gradient step (Polyak averaging), and evaluates, keeps (``best.pt``) and selects that network; the
online one acts and learns. The average is over about ``1 / (1 - w)`` steps, so what is scored moves less
from one evaluation to the next than the online weights do.

**Budget.** ``minutes`` counts from the call, set-up included (building the network, the env and its
kernels), on ``clock`` = ``"wall"`` or ``"cpu"`` (this process's CPU time: runs side by side on shared
cores each get the same work). With ``select_top`` the loop stops early by what the final evaluation and
the selection would cost (from the last evaluation's time per episode, times :data:`SELECT_MARGIN`), so
the whole run fits the budget. ``run.json`` records ``seconds`` and ``cpu_seconds`` (this invocation's),
``training_seconds`` (every invocation of the folder's) and ``init`` (the checkpoint a new run started from).

**Resume** (``resume=True`` or a run folder) continues a run from its ``last.pt``: weights, target,
optimiser, counters, exploration, RNG and the selection's candidates. The replay is not saved: it refills
(one slice per copy) before updates start again.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Protocol

import torch
from torch import nn

from cw_marl.evaluate import evaluate
from cw_marl.learners.config import OffPolicyConfig
from cw_marl.learners.dqn import copy_network, learning_rate_at, seed_everything, soft_update
from cw_marl.learners.runs import (
    RunLogger,
    TrainingError,
    find_run,
    new_run_dir,
    publish_file,
    read_run,
    training_seconds,
    write_json,
)
from cw_marl.model.config import WorldConfig
from cw_marl.model.validation import ConfigError, check_choice

#: episodes of the training-time evaluations (every ``eval_every_frames``) and of the final selection
#: (``select_top``): two sets of their own, neither the studies' nor ``cw-marl evaluate``'s (seed 0)
EVAL_SEED, SELECT_SEED = 12345, 2718
#: what the time reserved for the final evaluation and the selection is multiplied by (module docstring)
SELECT_MARGIN = 1.25
EVAL_FIELDS = ["frames", "slots", "updates", "seconds", "eval_return", "eval_ci95", "best_eval"]
#: what a ``last.pt`` must hold to be resumed
RESUME_KEYS = ("model", "target", "optimizer", "frames", "slots", "updates", "best_eval", "rng")
#: the settings added since runs were first written, as runs from before them trained (a resume compares a
#: run's recorded learner config with the new one; each learner's config holds those of them it has)
ADDED_SETTINGS = {"weight_average": 0.0, "exact_target_states": 0}
METRIC_FIELDS = ["frames", "slots", "updates", "seconds", "frames_per_s", "slots_per_s", "epsilon", "lr", "loss",
                 "q_mean", "eval_return", "eval_ci95"]


class Algorithm(Protocol):
    """What the loop asks of a learner. ``online`` is the trained module (its ``state_dict`` is the
    checkpoint's ``model``); the target network is the loop's copy of it."""

    world: WorldConfig
    cfg: OffPolicyConfig
    online: nn.Module
    kind: str  # "dqn" or "fleet" (run.json)

    def start(self, env_seed: int, frames: int) -> None:
        """Build the env copies, the collector and the replay; exploration as at ``frames``."""

    def collect(self, frames: int) -> tuple[int, int]:
        """One collection into the replay, exploring as at ``frames``: ``(frames, env slots)`` it took."""

    @property
    def epsilon(self) -> float:
        """The exploration rate of the latest collection."""

    def loss(self, target: nn.Module) -> tuple[torch.Tensor, dict]:
        """The TD loss on a fresh replay sample, and statistics (``q_mean``, if known)."""

    def greedy_policy(self, module: nn.Module):
        """``module``'s greedy policy for :func:`cw_marl.evaluate.evaluate` on ``world``."""

    def save(self, path: Path, module: nn.Module, **extra) -> Path:
        """Write ``module`` as this algorithm's checkpoint format (atomic)."""

    def read_last(self, path: Path) -> dict:
        """A ``last.pt`` of this algorithm, checked; the learner config in it as it was trained."""

    # optional: ``ready() -> bool`` (updates wait until it holds: the universal learner's pool after a resume),
    # ``score(module, episodes, seed)`` and ``score_name`` (:func:`score`), ``select_score(module, episodes,
    # seed)`` and ``selection_cost`` (:func:`select_best`)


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
    cpu_seconds: float = 0.0


def reference_line(world: WorldConfig, gamma: float) -> dict | None:
    """The learning curve's reference: the exact optimum where a solver holds the world (one UAV and
    N <= 5: ``cw-marl solve``; two UAVs and N <= 5: the team optimum with shared observations, the
    centralised reference of a decentralised fleet), else the smallest valid upper bound of
    :mod:`cw_marl.bounds` where it covers the world (``cw-marl bound``), else None."""
    from dataclasses import replace

    from cw_marl.solvers.api import solve_world

    if world.has_battery and world.n_uavs == 1 and world.n_users <= 4 and world.horizon is None:
        from cw_marl.solvers.api import default_memory_cap
        from cw_marl.solvers.battery import solve_battery

        sol = solve_battery(world, gamma, default_memory_cap(world))  # what cw-marl solve --battery-slots gives
        return {"kind": "optimum", "value": sol.value_stationary(), "method": "battery_value_iteration",
                "memory_cap": sol.memory_cap, "command": "cw-marl solve --battery-slots B (same world, gamma)"}
    if world.n_uavs == 1 and world.n_users <= 5 and not world.has_battery and world.horizon is None:
        sol = solve_world(world, gamma)
        return {"kind": "optimum", "value": float(sol["value_stationary"]), "method": sol["method"],
                "memory_cap": sol.get("memory_cap"), "cap_error": sol.get("cap_error"),
                "command": "cw-marl solve (same world, gamma)"}
    if world.n_uavs == 2 and world.n_users <= 5 and not world.has_battery and world.horizon is None:
        sol = solve_world(replace(world, share_observations=True), gamma)
        return {"kind": "optimum", "value": float(sol["value_stationary"]), "method": sol["method"],
                "command": "cw-marl solve --n-uavs 2 (same world, gamma)"}
    from cw_marl.bounds import upper_bounds

    try:
        b = upper_bounds(world, gamma)
    except (ConfigError, ValueError):  # a world the bounds do not cover (e.g. a fleet): no line
        return None
    return {"kind": "bound", "value": float(b["upper_bound"]), "name": b["best"],
            "command": "cw-marl bound (same world, gamma)"}


def check_minutes(minutes: float | None) -> None:
    if minutes is not None and not (isinstance(minutes, (int, float)) and minutes > 0 and math.isfinite(minutes)):
        raise ConfigError(f"minutes must be a number > 0, got {minutes!r}")


def run(algo_cls, world: WorldConfig, cfg: OffPolicyConfig, name: str, logs_dir: str | Path = "logs",
        minutes: float | None = None, resume: bool | str | Path = False, progress: bool = True,
        out: str | Path | None = None, force: bool = False, reference: bool = False,
        clock: str = "wall", init: str | Path | None = None) -> TrainResult:
    """Train ``algo_cls(world, cfg)`` in a run folder (module docstring) and return what it did.

    ``resume``: ``True`` continues the latest run called ``name``; a path or folder name continues that run.
    ``out``: publish ``best.pt`` there at the end (refused up front where it exists, unless ``force``).
    ``reference``: compute the learning curve's reference line (:func:`reference_line`).
    ``init``: start from this checkpoint's weights (fine-tuning, ``cw-marl train --init``; its network must
    be the one ``cfg`` builds, e.g. the universal network's belief network on any world). The run evaluates
    them before its first update, so its ``best.pt`` is never worse than where it started (on the
    evaluation episodes).
    """
    from cw_marl.learners.runs import check_publish_target

    cfg = cfg.validated()
    check_choice("clock", clock, ("wall", "cpu"))
    check_minutes(minutes)
    if out is not None:
        check_publish_target(out, force)
    now = time.process_time if clock == "cpu" else time.perf_counter
    cpu0, c0, t0 = time.process_time(), now(), time.perf_counter()  # the budget counts the set-up too
    deadline = None if minutes is None else c0 + 60.0 * minutes

    # --- the learner, its target copy and the optimiser; a resumed run takes them from last.pt
    seed_everything(cfg.seed)
    torch.set_num_threads(cfg.torch_threads)
    algo = algo_cls(world, cfg)
    cfg = algo.cfg  # as the algorithm resolved it for the world (the one-UAV network "auto"): what is recorded
    target = copy_network(algo.online)
    # weight_average: what is evaluated, kept and selected is the weights' exponential average; the online
    # network acts and learns (it is the one a resume continues)
    averaged = copy_network(algo.online) if cfg.weight_average else None
    optim = torch.optim.Adam(algo.online.parameters(), lr=cfg.lr)
    frames = slots = updates = 0
    best = -math.inf
    candidates: list[dict] = []  # the select_top best-evaluated networks so far, best first (remember)
    if init is not None:
        if resume:
            raise ConfigError("--init starts a new run from a checkpoint's weights; --resume continues a run: "
                              "give one of them")
        load_init(algo, target, init)
        if averaged is not None:
            averaged.load_state_dict(algo.online.state_dict())
    if resume:
        run_dir = find_run(name if resume is True else resume, logs_dir)
        last_path = run_dir / "last.pt"
        if not last_path.exists():
            raise ConfigError(f"--resume: no checkpoint at {last_path} to resume from")
        blob = algo.read_last(last_path)
        missing = [k for k in RESUME_KEYS if k not in blob]
        if missing:
            raise ConfigError(f"--resume: {last_path} lacks {missing} (written by an older cw-marl); it cannot be "
                              f"resumed, start a new run")
        current = cfg.to_dict()
        added = {k: v for k, v in ADDED_SETTINGS.items() if k in current}  # the learner's own settings
        if blob["world"] != world.env_kwargs() or {**added, **blob["learner"]} != current:
            raise ConfigError(f"--resume: {last_path} was trained with another env or learner config")
        algo.online.load_state_dict(blob["model"])
        target.load_state_dict(blob["target"])
        if averaged is not None:
            averaged.load_state_dict(blob["averaged"])
        optim.load_state_dict(blob["optimizer"])
        frames, slots, updates, best = (int(blob["frames"]), int(blob["slots"]), int(blob["updates"]),
                                        float(blob["best_eval"]))
        candidates = list(blob.get("candidates", []))
        if blob.get("score", "return") != score_name(algo):  # evaluations on another scale: not comparable
            best, candidates = -math.inf, []
        torch.set_rng_state(blob["rng"])
        info = read_run(run_dir)
        name = info["name"]
        header = None
        if (run_dir / "metrics.csv").exists():
            with (run_dir / "metrics.csv").open(newline="") as f:
                header = next(csv.reader(f), None)
        if header is not None and header != METRIC_FIELDS:  # none: the run was killed before it wrote one
            raise ConfigError(f"--resume: {run_dir / 'metrics.csv'} has the columns of an older cw-marl ({header}); "
                              f"start a new run")
        prior_seconds = training_seconds(info)
    else:
        prior_seconds = 0.0
        run_dir = new_run_dir(logs_dir, name)
        info = {"name": name, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "kind": algo.kind,
                "world": world.env_kwargs(), "learner": cfg.to_dict(), "gamma": cfg.gamma, "n_uavs": world.n_uavs}
        if init is not None:  # where its weights came from: a model's training is the chain of its runs
            info["init"] = str(init)
    best_path, last_path = run_dir / "best.pt", run_dir / "last.pt"
    info.update(status="running", run_dir=str(run_dir))
    write_json(run_dir / "run.json", info)

    # --- env copies, collector and replay (a resumed run's copies start new episodes from their own seed)
    algo.start(cfg.seed + frames, frames)
    metrics = (run_dir / "metrics.csv").open("a", newline="")
    evals = (run_dir / "evaluations.csv").open("a", newline="")
    writer, eval_writer = csv.writer(metrics), csv.writer(evals)
    if metrics.tell() == 0:  # a new file (or one a killed run left empty): its header first
        writer.writerow(METRIC_FIELDS)
    if evals.tell() == 0:
        eval_writer.writerow(EVAL_FIELDS)
    logger = RunLogger(run_dir)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.total_frames, initial=frames, unit="fr", unit_scale=True, desc=name, disable=None)
    start_frames, start_slots = frames, slots
    next_eval = (frames // cfg.eval_every_frames + 1) * cfg.eval_every_frames
    evaluated_at = -1
    seconds_per_episode = 0.0  # of the last evaluation, on the run's clock: what the selection will cost
    loss_value = q_mean = lr_now = eval_return = eval_ci = float("nan")
    stopped_by = "total_frames"

    evaluated = algo.online if averaged is None else averaged  # the network evaluations score and keep

    def evaluation() -> None:
        nonlocal eval_return, eval_ci, best, seconds_per_episode, evaluated_at
        evaluated.eval()
        c = now()
        mean, ci = score(algo, evaluated, cfg.eval_episodes, EVAL_SEED)
        seconds_per_episode = (now() - c) / cfg.eval_episodes
        evaluated.train()
        eval_return, eval_ci, evaluated_at = mean, ci, frames
        if cfg.select_top:
            remember(candidates, cfg.select_top, evaluated, eval_return, frames, updates)
        if eval_return > best or not best_path.exists():
            best = max(best, eval_return)
            algo.save(best_path, evaluated, frames=frames, slots=slots, updates=updates, best_eval=best,
                      eval_ci95=eval_ci, run=name, score=score_name(algo))
        eval_writer.writerow([frames, slots, updates, round(time.perf_counter() - t0, 2), eval_return, eval_ci, best])
        evals.flush()
        logger.log({"eval_return": eval_return, "eval_ci95": eval_ci, "best_eval": best}, step=frames)
        checkpoint_last()

    def checkpoint_last() -> None:
        extra = {} if averaged is None else {"averaged": averaged.state_dict()}
        algo.save(last_path, algo.online, target=target.state_dict(), optimizer=optim.state_dict(), frames=frames,
                  slots=slots, updates=updates, best_eval=best, rng=torch.get_rng_state(), candidates=candidates,
                  score=score_name(algo), **extra)

    stopped: BaseException | None = None
    try:
        if init is not None:  # where the weights start: best.pt is at least this
            evaluation()
        try:
            while frames < cfg.total_frames:
                # --- the budget: stop while the final evaluation and the selection still fit
                after = cfg.eval_episodes + cfg.select_episodes * (len(candidates) + 1) * getattr(
                    algo, "selection_cost", 1.0)
                reserve = SELECT_MARGIN * seconds_per_episode * after if cfg.select_top else 0.0
                if deadline is not None and now() > deadline - reserve:
                    stopped_by = "minutes"
                    break
                # --- collect into the replay
                got_frames, got_slots = algo.collect(frames)
                frames += got_frames
                slots += got_slots
                done = frames / cfg.total_frames
                if deadline is not None:
                    done = max(done, (now() - c0) / (60.0 * minutes))
                lr_now = learning_rate_at(cfg, done)
                # --- updates, once the replay holds enough (after a resume it refills first: a slice per copy)
                if (frames >= cfg.learning_starts and frames - start_frames >= cfg.slice_len * cfg.batch_envs
                        and getattr(algo, "ready", lambda: True)()):
                    for _ in range(cfg.updates_per_collect):
                        loss, stats = algo.loss(target)
                        loss_value, q_mean = float(loss.detach()), stats.get("q_mean", float("nan"))
                        if not math.isfinite(loss_value):
                            raise TrainingError(f"loss became {loss_value} at frame {frames}; the last good "
                                                f"checkpoints are kept ({best_path}, {last_path})")
                        optim.zero_grad()
                        loss.backward()
                        torch.nn.utils.clip_grad_norm_(algo.online.parameters(), cfg.grad_clip)
                        for group in optim.param_groups:
                            group["lr"] = lr_now
                        optim.step()
                        soft_update(target, algo.online, cfg.tau)
                        if averaged is not None:
                            soft_update(averaged, algo.online, 1.0 - cfg.weight_average)
                        updates += 1
                # --- evaluate, keep the best and the resumable state
                if frames >= next_eval or frames >= cfg.total_frames:
                    next_eval += cfg.eval_every_frames
                    evaluation()
                elapsed = time.perf_counter() - t0
                fps, sps = (frames - start_frames) / elapsed, (slots - start_slots) / elapsed
                writer.writerow([frames, slots, updates, round(elapsed, 2), round(fps), round(sps),
                                 round(algo.epsilon, 4), lr_now, loss_value, q_mean, eval_return, eval_ci])
                logger.log({"loss": loss_value, "epsilon": algo.epsilon, "lr": lr_now, "frames_per_s": fps,
                            "slots_per_s": sps, "updates": updates}, step=frames)
                if bar is not None:
                    bar.update(got_frames)
                    bar.set_postfix(fps=f"{fps:,.0f}", eps=f"{algo.epsilon:.2f}", loss=f"{loss_value:.4f}",
                                    eval=f"{eval_return:.3f}")
        finally:
            if bar is not None:
                bar.close()
        if evaluated_at != frames:  # the final evaluation, unless one just happened
            evaluation()
        if cfg.select_top:
            if all(c["frames"] != frames for c in candidates):  # the last network, if not among the top
                candidates.append({"frames": frames, "updates": updates, "eval_return": eval_return,
                                   "weights": weights_of(evaluated)})
            info["selection"] = select_best(algo, candidates, run_dir, name)
        info["status"] = "finished"
    except BaseException as exc:
        info["status"] = f"stopped: {type(exc).__name__}"
        stopped = exc
        raise
    finally:
        metrics.close()
        evals.close()
        logger.close()
        seconds = time.perf_counter() - t0
        info.update(frames=frames, slots=slots, updates=updates, best_eval=best, stopped_by=stopped_by,
                    seconds=round(seconds, 1), cpu_seconds=round(time.process_time() - cpu0, 1), clock=clock,
                    training_seconds=round(prior_seconds + seconds, 1))
        write_json(run_dir / "run.json", info)
        if isinstance(stopped, TrainingError) and best_path.exists():
            from cw_marl.viz.learning_curves import write_learning_curve

            write_learning_curve(run_dir)  # the curve up to the failure
    published = publish_file(best_path, out, force) if out is not None else None
    ref = info.get("reference")
    if reference and (ref is None or info.get("world") != world.env_kwargs()):
        ref = reference_line(world, cfg.gamma)
        info["reference"] = ref
        write_json(run_dir / "run.json", info)
    from cw_marl.viz.learning_curves import write_learning_curve

    curve = write_learning_curve(run_dir)
    return TrainResult(name, run_dir, best_path, published, frames, slots, updates, best, seconds, stopped_by,
                       curve, ref, info["cpu_seconds"])


def load_init(algo: Algorithm, target: nn.Module, path: str | Path) -> None:
    """``algo.online`` and ``target`` from the checkpoint ``path``'s weights (``cw-marl train --init``), or a
    one-line :class:`ConfigError`: not a checkpoint of this learner, or weights of another network."""
    from cw_marl.learners.dqn_policy import FORMAT, read_checkpoint

    if algo.kind not in ("dqn", "universal"):
        raise ConfigError(f"--init starts the one-UAV DQN from a {FORMAT} checkpoint; this run trains {algo.kind!r}")
    blob = read_checkpoint(path)  # a one-line refusal for anything but a cw-marl-dqn checkpoint
    state = blob["model"]
    from cw_marl.learners.networks import ADDED_INPUTS, with_new_inputs

    had = dict(blob.get("learner", {}))
    if bool(had.get("route_prior", False)) != bool(getattr(algo.cfg, "route_prior", False)):
        # the same weights, another function (the prior added or taken away): refused, never a silent change
        raise ConfigError(f"--init: {path} was trained with route_prior = {bool(had.get('route_prior', False))}; "
                          f"this run has route_prior = {bool(getattr(algo.cfg, 'route_prior', False))}, and the "
                          f"same weights would compute other values")
    added = {k for k in ADDED_INPUTS if getattr(algo.cfg, k, False) and not had.get(k, False)}
    if added:
        state = with_new_inputs(state, algo.online.state_dict(), added)
    try:
        algo.online.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise ConfigError(f"--init: {path}'s weights do not fit this run's network ({first}); a gru or mlp "
                          "network fits only its own N, the per_user and belief networks any world") from None
    target.load_state_dict(algo.online.state_dict())


# --------------------------------------------------------------------------------- the final selection
def score_name(algo: Algorithm) -> str:
    """What :func:`score` measures (``"return"``, or the algorithm's ``score_name``): kept in its checkpoints,
    so that a run resumed with another score starts its best evaluation afresh instead of comparing scales."""
    return str(getattr(algo, "score_name", "return"))


def score(algo: Algorithm, module: nn.Module, episodes: int, seed: int) -> tuple[float, float]:
    """``module``'s evaluation: ``(mean, ci95)`` of its greedy policy's return on ``algo.world`` (common
    random numbers from ``seed``), or the algorithm's own ``score`` where it has one (the universal learner
    scores a set of worlds by the fraction of the best baseline's return)."""
    own = getattr(algo, "score", None)
    if own is not None:
        return own(module, episodes, seed)
    ev = evaluate(algo.world, algo.greedy_policy(module), algo.cfg.gamma, episodes=episodes, seed=seed,
                  batch_size=min(episodes, 4096))
    return ev.mean_return, ev.ci95


def weights_of(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def remember(candidates: list[dict], top: int, module: nn.Module, eval_return: float, frames: int,
             updates: int) -> None:
    """Keep the network just evaluated if it is among the ``top`` best evaluations so far (ties: the earlier
    one stays ahead; a network already kept, evaluated again at the same frame, is not kept twice);
    ``candidates`` stays sorted, best first."""
    if any(c["frames"] == frames for c in candidates):
        return
    if len(candidates) >= top and eval_return <= candidates[-1]["eval_return"]:
        return
    candidates.append({"frames": frames, "updates": updates, "eval_return": eval_return,
                       "weights": weights_of(module)})
    candidates.sort(key=lambda c: -c["eval_return"])
    del candidates[top:]


def select_best(algo: Algorithm, candidates: list[dict], run_dir: Path, name: str) -> dict:
    """Evaluate every candidate (the ``select_top`` best training-time evaluations and the last network) on
    ``select_episodes`` episodes of their own (:data:`SELECT_SEED`, common random numbers) and write the
    best of them there as ``best.pt``; ``selection.csv`` has every candidate's two returns.

    Why: every training-time evaluation runs the same episodes, so the maximum over some 30-60 of them
    favours a network that was lucky on those, and on more episodes the order changes (docs/dqn.md,
    "The final selection"). The candidates are re-scored on new episodes, so the choice is not scored on
    the episodes that made it. An algorithm with its own ``select_score(module, episodes, seed)`` scores
    them with it (the universal learner: on worlds of their own, :class:`~cw_marl.learners.universal.
    UniversalAlgorithm`), and its ``selection_cost`` (a candidate's selection over one evaluation, per
    episode) sizes the budget's reserve for it."""
    cfg = algo.cfg
    scratch = copy_network(algo.online)
    scratch.eval()
    rows = []
    for c in candidates:
        scratch.load_state_dict(c["weights"])
        mean, ci = getattr(algo, "select_score", partial(score, algo))(scratch, cfg.select_episodes, SELECT_SEED)
        rows.append({"frames": c["frames"], "updates": c["updates"], "eval_return": c["eval_return"],
                     "select_return": mean, "select_ci95": ci})
    best = max(range(len(rows)), key=lambda i: rows[i]["select_return"])
    scratch.load_state_dict(candidates[best]["weights"])
    chosen = rows[best]
    algo.save(run_dir / "best.pt", scratch, frames=chosen["frames"], updates=chosen["updates"],
              best_eval=chosen["eval_return"], select_return=chosen["select_return"],
              select_ci95=chosen["select_ci95"], select_episodes=cfg.select_episodes, run=name)
    with (run_dir / "selection.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, ["frames", "updates", "eval_return", "select_return", "select_ci95", "chosen"])
        writer.writeheader()
        for i, row in enumerate(rows):
            writer.writerow({**row, "chosen": int(i == best)})
    return {"episodes": cfg.select_episodes, "seed": SELECT_SEED, "candidates": len(rows), **chosen}
