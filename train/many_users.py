"""Untuned large worlds: how close is the recurrent DQN to the best known policy at N = 8 to 128? (issue 14, 3)

Draws the worlds of :mod:`cw_marl.model.draws` (N = 8, 16, 32, 64, 128; rings, lines and random geometric
graphs; a hot minority, sticky and fast-mixing users; gamma 0.9, 0.95 or 0.99), trains the recurrent DQN on
each with the default learner settings for ``--minutes`` into ``OUT/runs/draw<i>-<time>/`` (never into
models/), then evaluates on the same episodes (common random numbers) every baseline of the policy
registry, the ``planner`` where one is registered, and the DQN, and computes the upper bound
(:mod:`cw_marl.bounds`) where that module imports. Per world: the DQN as a fraction of the best of the
planner and the baselines, with its paired 95% CI, and every policy as a fraction of the bound.

Writes ``OUT/draw<i>.json`` per finished draw (a rerun skips it when the draw and the settings match:
resumable; a trained run whose evaluation did not finish is reused), and ``OUT/results.json``,
``OUT/results.csv`` (one row per world and policy) and ``OUT/results.md``: the per-world table, every policy
as a fraction of the bound and of the best per world, each policy's worst world, and the cost against N
(training speed, parameters, replay bytes, batch-1 decision latency, minutes to 98% of the best evaluation:
computed when the report is made, from each draw's checkpoint and run folder, also in ``OUT/costs.json``),
with the figure ``OUT/many_users_bound.png`` (:mod:`cw_marl.viz.many_users_plot`). ``--write-docs`` puts
the tables and the figure into docs/RESULTS.md (section ``many_users``, figure
docs/figures/many_users_bound.png) and the worst worlds and the cost into docs/notes/results_detail.md
(section ``many_users_detail``); only the full study should do that. ``--report-only`` trains and
evaluates nothing: it re-renders the report from the finished draws of ``--out`` that match the other flags.

    python train/many_users.py --minutes 10 --workers 2              # the study: 15 draws, two at a time
    python train/many_users.py --only 0,3 --minutes 1 --out logs/many_users_smoke   # a smoke run
    python train/many_users.py --minutes 10 --workers 2 --report-only --write-docs   # re-render the study's report
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import json
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cw_marl import registry  # noqa: E402
from cw_marl.evaluate import Evaluation, evaluate, paired_ratio  # noqa: E402
from cw_marl.model import draws as world_draws  # noqa: E402

#: the baselines: every policy of ``cw-marl compare``'s default table that needs no solver, no Q-table and
#: no checkpoint (the exact optimum stops at N <= 5; tabular_q's tables do not fit these worlds)
#: what ``--minutes`` of training counts: one core's CPU minutes (``dqn_train.train(clock="cpu")``), so that
#: every world gets the same training however busy the shared cores are while the study runs
TRAIN_CLOCK = "cpu"

#: where ``--write-docs`` puts each policy's worst world and the cost against N (the results page keeps the
#: tables and the figure), under this heading
DETAIL_DOC = "notes/results_detail.md"
DETAIL_TITLE = "Many users: worst worlds and cost against N (issue 14)"
DETAIL_ANCHOR = "many-users-worst-worlds-and-cost-against-n-issue-14"

#: the planner's episode set starts from seed ``--eval-seed`` + this (its own common random numbers)
PLANNER_SEED_OFFSET = 1_000_003

BASELINES = tuple(n for n in registry.compare_defaults() if n not in ("optimal", "tabular_q", "dqn"))


def reference_policies() -> tuple[tuple[str, ...], list[str]]:
    """The policies the DQN is measured against (the baselines, and ``planner`` where registered), and notes."""
    notes = []
    names = list(BASELINES)
    if "planner" in registry.REGISTRY:
        names.append("planner")
    else:
        notes.append("no planner column: no policy 'planner' in cw_marl/registry.py when this ran")
    if importlib.util.find_spec("cw_marl.bounds") is None:
        notes.append("no bound column: cw_marl.bounds does not import")
    return tuple(names), notes


def settings_key(args: argparse.Namespace) -> dict:
    """What a finished draw's numbers depend on besides the draw itself (a match means: skip it)."""
    return {"minutes": args.minutes, "episodes": args.episodes, "search_episodes": args.search_episodes,
            "eval_seed": args.eval_seed, "full_max_users": args.full_max_users,
            "planner": [args.planner_seconds, args.planner_chunk, args.planner_max_episodes], "clock": TRAIN_CLOCK}


def train_draw(d: dict, world, args: argparse.Namespace, out: Path) -> dict:
    """The draw's trained DQN: a finished earlier run of it with the same minutes, or a new one."""
    from cw_marl.learners.dqn import DQNConfig
    from cw_marl.learners.dqn_train import train

    marker = out / f"draw{d['id']}.train.json"
    # the default learner settings (network "auto" resolved for the world); only the world's discount
    cfg = DQNConfig(gamma=d["gamma"]).for_world(world)
    if marker.is_file():
        done = json.loads(marker.read_text())
        # a run of other learner defaults is not reused (markers from before the learner was recorded: the
        # settings read from the checkpoint)
        if (done.get("draw") == d and done.get("minutes") == args.minutes and done.get("clock") == TRAIN_CLOCK
                and Path(done["model"]).is_file() and trained_learner(done, out) == cfg.to_dict()):
            return done
    res = train(world, cfg, f"draw{d['id']}", logs_dir=out, minutes=args.minutes, progress=not args.quiet,
                reference=False, clock=TRAIN_CLOCK)
    done = {"draw": d, "minutes": args.minutes, "clock": TRAIN_CLOCK, "model": str(res.model_path),
            "run_dir": str(res.run_dir),
            "frames": res.frames, "slots": res.slots, "updates": res.updates, "seconds": res.seconds,
            "best_eval_return": res.best_eval, "stopped_by": res.stopped_by, "learner": cfg.to_dict()}
    marker.write_text(json.dumps(done, indent=2))
    return done


def trained_learner(train: dict, out: Path) -> dict | None:
    """The learner settings of a draw's training run: as recorded, else (a run from before they were
    recorded) read from its checkpoint; None if neither is there."""
    from cw_marl.learners.dqn_policy import learner_as_trained, read_checkpoint

    if train.get("learner") is not None:
        return learner_as_trained(train["learner"])
    from cw_marl.model.validation import ConfigError

    model, _ = _checkpoint({"train": train}, out)
    try:
        return None if model is None else learner_as_trained(read_checkpoint(model)["learner"])
    except ConfigError:
        return None


def upper_bound(world, gamma: float, full_max_users: int) -> dict | None:
    if importlib.util.find_spec("cw_marl.bounds") is None:
        return None
    from cw_marl.bounds.api import upper_bounds

    b = upper_bounds(world, gamma, full_max_users=full_max_users)
    return {"upper_bound": b["upper_bound"], "best": b["best"], "bounds": b["bounds"], "seconds": b["seconds"]}


#: the bounds' version in ``draw<i>.bound.json``: raise it when a bound of cw_marl/bounds changes its value, so
#: that cached bounds are computed again
BOUND_VERSION = 1


def draw_bound(d: dict, world, args: argparse.Namespace, out: Path) -> tuple[dict | None, float]:
    """The draw's upper bound and the seconds it took: ``OUT/draw<i>.bound.json`` where it holds this draw,
    ``--full-max-users`` and :data:`BOUND_VERSION` (the bound depends on nothing else; the coupled bound of
    the complete graph of 128 users takes a quarter of an hour), else computed and written there."""
    path = out / f"draw{d['id']}.bound.json"
    key = {"draw": d, "full_max_users": args.full_max_users, "bounds": BOUND_VERSION}
    if path.is_file():
        done = json.loads(path.read_text())
        if done.get("key") == key:
            return done["bound"], done["seconds"]
    t = time.perf_counter()
    bound = upper_bound(world, d["gamma"], args.full_max_users)
    seconds = time.perf_counter() - t
    if bound is not None:
        path.write_text(json.dumps({"key": key, "bound": bound, "seconds": seconds}, indent=2))
    return bound, seconds


def planner_set(world, gamma: float, built: dict, args: argparse.Namespace) -> dict:
    """The planner on a time-budgeted episode set, and every other built policy on the same episodes.

    The rollout planner costs about (evaluation slots) x (rollout slots) x N per episode: at gamma = 0.99 and
    N = 128 one episode takes minutes here, so it cannot run the study's ``--episodes``. It runs
    ``K x --planner-chunk`` episodes from seed ``--eval-seed + PLANNER_SEED_OFFSET``, K from the first
    chunk's time and ``--planner-seconds`` (at most ``--planner-max-episodes``), and so does every other
    policy (cheap), so the planner is compared in pairs (common random numbers) on its own set."""
    chunk, seed = args.planner_chunk, args.eval_seed + PLANNER_SEED_OFFSET
    t, c = time.perf_counter(), time.process_time()
    first = evaluate(world, built["planner"], gamma, episodes=chunk, seed=seed, batch_size=chunk)
    t1 = time.process_time() - c  # CPU seconds: the budget does not shrink on busy shared cores
    k = max(1, min(args.planner_max_episodes // chunk, int(args.planner_seconds // max(t1, 1e-9))))
    ev = first if k == 1 else evaluate(world, built["planner"], gamma, episodes=k * chunk, seed=seed,
                                       batch_size=chunk)
    out = {"planner": ev, "_seconds": time.perf_counter() - t}
    for name, policy in built.items():
        if name != "planner":
            out[name] = evaluate(world, policy, gamma, episodes=k * chunk, seed=seed, batch_size=chunk)
    return out


def run_draw(d: dict, args: argparse.Namespace, out: Path, bar=None) -> dict:
    """Train, bound and evaluate one draw; returns (and writes) its result."""
    world = world_draws.world(d)
    gamma = d["gamma"]
    names, notes = reference_policies()
    stage = (lambda s: bar.set_postfix(draw=d["id"], N=d["n_users"], stage=s)) if bar is not None else (lambda s: None)
    stage("train")
    trained = train_draw(d, world, args, out)
    stage("bound")
    bound, bound_seconds = draw_bound(d, world, args, out)
    settings = registry.PolicySettings(episodes=args.episodes, seed=args.eval_seed,
                                       search_episodes=args.search_episodes, dqn_model=Path(trained["model"]),
                                       progress=False).validated()
    evals: dict[str, Evaluation] = {}
    rows: dict[str, dict] = {}
    built = {}
    for name in (*names, "dqn"):
        stage(name)
        t = time.perf_counter()
        try:
            policy, detail = registry.make_policy(name, world, gamma, settings)
        except registry.PolicyUnavailableError as exc:
            rows[name] = {"detail": str(exc), "seconds": time.perf_counter() - t}
            continue
        built[name] = policy
        if name != "planner":  # the planner is evaluated on its own, smaller, paired episode set below
            evals[name] = evaluate(world, policy, gamma, episodes=args.episodes, seed=args.eval_seed)
        rows[name] = {"detail": detail, "seconds": time.perf_counter() - t}
    for name, ev in evals.items():
        rows[name].update(mean_return=ev.mean_return, ci95=ev.ci95, hit_rate=ev.hit_rate, episodes=ev.episodes)
    small: dict[str, Evaluation] = {}
    if "planner" in built:
        stage("planner")
        small = planner_set(world, gamma, built, args)
        ev = small["planner"]
        rows["planner"].update(mean_return=ev.mean_return, ci95=ev.ci95, hit_rate=ev.hit_rate, episodes=ev.episodes,
                               seconds=rows["planner"]["seconds"] + small.pop("_seconds"))
        evals["planner"] = ev
    refs = [n for n in names if n in evals]
    best = max(refs, key=lambda n: evals[n].mean_return)

    def ratio(a: str, b: str) -> tuple[float, float]:
        """``a / b`` paired on common episodes: the planner's set where either is the planner."""
        if "planner" in (a, b):
            return paired_ratio(small[a], small[b])
        return paired_ratio(evals[a], evals[b])

    for name in evals:
        rows[name]["fraction_of_best"], rows[name]["fraction_of_best_ci95"] = ratio(name, best)
        if bound is not None:
            rows[name]["fraction_of_bound"] = evals[name].mean_return / bound["upper_bound"]
            rows[name]["fraction_of_bound_ci95"] = evals[name].ci95 / bound["upper_bound"]
    result = {"draw": d, "settings": settings_key(args), "world": world.env_kwargs(), "gamma": gamma,
              "train": trained, "bound": bound, "bound_seconds": bound_seconds, "policies": rows, "best": best,
              "notes": notes}
    if "dqn" in evals:
        r, ci = rows["dqn"]["fraction_of_best"], rows["dqn"]["fraction_of_best_ci95"]
        beaten = [n for n in refs if (rc := ratio(n, "dqn"))[0] - 1 > rc[1]]
        result.update(dqn_fraction_of_best=r, dqn_fraction_of_best_ci95=ci, baselines_above_dqn_beyond_ci=beaten)
    (out / f"draw{d['id']}.json").write_text(json.dumps(result, indent=2))
    return result


def finished(d: dict, args: argparse.Namespace, out: Path) -> dict | None:
    path = out / f"draw{d['id']}.json"
    if not path.is_file():
        return None
    r = json.loads(path.read_text())
    if r.get("draw") != d or r.get("settings") != settings_key(args):
        return None
    from cw_marl.learners.dqn import DQNConfig

    # trained with other learner defaults than today's (e.g. before updates_for_gamma): not finished
    default = DQNConfig(gamma=d["gamma"]).for_world(world_draws.world(d))
    return r if trained_learner(r["train"], out) == default.to_dict() else None


def _pct(v: float | None, ci: float | None = None) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    return f"{100 * v:.2f}%" + ("" if ci is None else f" ± {100 * ci:.2f}")


def tables(results: list[dict], out: Path) -> str:
    """``results.csv`` (world x policy) and the markdown summary (one row per world)."""
    with open(out / "results.csv", "w", newline="") as f:
        cols = ["draw", "topology", "n_users", "gamma", "policy", "mean_return", "ci95", "hit_rate",
                "fraction_of_best", "fraction_of_best_ci95", "fraction_of_bound", "upper_bound", "detail"]
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in results:
            d = r["draw"]
            for name, row in r["policies"].items():
                w.writerow({"draw": d["id"], "topology": d["topology"], "n_users": d["n_users"], "gamma": d["gamma"],
                            "policy": name, "upper_bound": (r["bound"] or {}).get("upper_bound", ""),
                            **{k: row.get(k, "") for k in cols[5:11] if k != "upper_bound"},
                            "detail": row["detail"]})
    lines = ["| draw | topology | N | gamma | travel | hot / sticky / fast | upper bound (which) | best of planner + "
             "baselines | best / bound | DQN | DQN / best ± 95% CI | DQN / bound | decisions trained |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        d = r["draw"]
        kinds = "/".join(str(d["kinds"].count(k.name)) for k in world_draws.MIXTURE)
        travel = (f"n = {d['travel_slots']}" if "travel_slots" in d else
                  f"1..3 per edge (travel seed {d['travel_seed']})" if "travel_seed" in d else
                  f"1..4 (graph seed {d['graph_seed']})")
        best, dqn = r["policies"][r["best"]], r["policies"].get("dqn", {})
        ub = f"{r['bound']['upper_bound']:.3f} ({r['bound']['best']})" if r["bound"] else "n/a"
        dqn_ret = f"{dqn['mean_return']:.3f} ± {dqn['ci95']:.3f}" if "mean_return" in dqn else dqn.get("detail", "")
        lines.append(f"| {d['id']} | {d['topology']} | {d['n_users']} | {d['gamma']} | {travel} | {kinds} | {ub} | "
                     f"{r['best']} {best['mean_return']:.3f} ± {best['ci95']:.3f} | "
                     f"{_pct(best.get('fraction_of_bound'))} | {dqn_ret} | "
                     f"{_pct(r.get('dqn_fraction_of_best'), r.get('dqn_fraction_of_best_ci95'))} | "
                     f"{_pct(dqn.get('fraction_of_bound'))} | {r['train']['frames']:,} |")
    notes = sorted({n for r in results for n in r["notes"]})
    return "\n".join(lines) + "\n" + "".join(f"\n- {n}" for n in notes) + ("\n" if notes else "")


# ------------------------------------------------------------------------------------------ the report
#: "minutes to 98%": the first training evaluation with this fraction of the run's best evaluation return
TIME_TO_FRACTION = 0.98
#: decisions timed for the decision latency (after LATENCY_WARMUP untimed ones)
LATENCY_CALLS, LATENCY_WARMUP = 200, 10
FIGURE = "many_users_bound.png"


def policy_order(results: list[dict]) -> list[str]:
    """The policies of the results, baselines first, then the planner and the DQN (first-seen order)."""
    seen: list[str] = []
    for r in results:
        seen += [n for n in r["policies"] if n not in seen]
    return seen


def _world(r: dict) -> str:
    d = r["draw"]
    return f"draw {d['id']} ({d['topology']}, N = {d['n_users']}, gamma {d['gamma']})"


def fraction_table(results: list[dict]) -> str:
    """World rows x policy columns: ``fraction of the bound / fraction of the best`` (percent)."""
    names = policy_order(results)
    head = ["draw", "N", "gamma", "bound", *names]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        d, ub = r["draw"], (r["bound"] or {}).get("upper_bound")
        best = r["policies"][r["best"]]["mean_return"]
        cells = [str(d["id"]), str(d["n_users"]), str(d["gamma"]),
                 "n/a" if ub is None else f"100 / {100 * ub / best:.1f}"]
        for n in names:
            row = r["policies"].get(n, {})
            if "mean_return" not in row:
                cells.append("n/a")
                continue
            fb = row.get("fraction_of_bound")
            cell = f"{'n/a' if fb is None else f'{100 * fb:.1f}'} / {100 * row['fraction_of_best']:.1f}"
            cells.append(f"**{cell}**" if n == r["best"] else cell)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def worst_worlds(results: list[dict]) -> str:
    """Per policy: its worst world (lowest fraction of the best), the mean over the worlds, and how often
    it reaches the best (is it, ties with it, or, the DQN and the planner, exceeds it)."""
    lines = ["| policy | worst world | there: fraction of best ± 95% CI | there: fraction of bound | "
             "mean fraction of best (worlds) | worlds at 100% of best or above |", "|---|---|---|---|---|---|"]
    for n in policy_order(results):
        mine = [r for r in results if "fraction_of_best" in r["policies"].get(n, {})]
        if not mine:
            lines.append(f"| {n} | n/a (no evaluation) | | | | |")
            continue
        w = min(mine, key=lambda r: r["policies"][n]["fraction_of_best"])
        row = w["policies"][n]
        mean = sum(r["policies"][n]["fraction_of_best"] for r in mine) / len(mine)
        wins = sum(r["policies"][n]["fraction_of_best"] >= 1 - 1e-9 for r in mine)  # the best, or tied with it
        fb = row.get("fraction_of_bound")
        lines.append(f"| {n} | {_world(w)} | {_pct(row['fraction_of_best'], row.get('fraction_of_best_ci95'))} | "
                     f"{'n/a' if fb is None else _pct(fb)} | {_pct(mean)} ({len(mine)}) | {wins} |")
    return "\n".join(lines) + "\n"


def _checkpoint(r: dict, out: Path) -> tuple[Path | None, Path | None]:
    """The draw's checkpoint and run folder: the recorded paths, else the same folder name under
    ``OUT/runs/`` (a study output moved or copied elsewhere); None where neither exists."""
    t = r["train"]
    run = Path(t.get("run_dir", ""))
    runs = [run, out / "runs" / run.name] if run.name else []
    run_dir = next((p for p in runs if p.is_dir()), None)
    model = Path(t.get("model", ""))
    models = [model, *([] if run_dir is None else [run_dir / model.name])] if model.name else []
    return next((p for p in models if p.is_file()), None), run_dir


def parameters_of(model: Path) -> int:
    """Numbers in the checkpoint's weights: the elements of every tensor of its ``model`` state dict (the
    online network; :func:`cw_marl.learners.dqn_policy.save_checkpoint` saves it under ``model``)."""
    from cw_marl.learners.dqn_policy import read_checkpoint

    return sum(int(t.numel()) for t in read_checkpoint(model)["model"].values())


def replay_bytes(model: Path) -> tuple[int, int]:
    """Bytes of the training replay for this checkpoint's world and learner config: ``(replay, openings)``.

    Builds :func:`~cw_marl.learners.dqn.make_replay` and :func:`~cw_marl.learners.dqn.make_opening_replay`
    of the checkpoint's DQNConfig on torch's ``meta`` device (shapes and dtypes, no memory), fills them
    from one batch the training :class:`~cw_marl.learners.dqn.Collector` collects (4 decisions of every
    copy, the checkpoint's network exploring), so the storages take their full training shapes, and adds
    up their tensors' bytes: what the replay holds once full."""
    import torch

    from cw_marl.envs.torchrl_env import ChaseOrWaitTorchEnv
    from cw_marl.learners.dqn import SLICE_KEYS, Collector, make_opening_replay, make_replay, n_max_of
    from cw_marl.learners.dqn_policy import network_from_checkpoint, read_checkpoint

    world, cfg, net = network_from_checkpoint(read_checkpoint(model), model)
    env = ChaseOrWaitTorchEnv(batch_size=cfg.batch_envs, seed=cfg.seed, world=world, decision_level=True)
    policy, _ = net.exploring(cfg)
    collector = Collector(env, net, policy, cfg.hidden, n_max_of(world), world.obs_mode)
    batch = collector.collect(4)

    def nbytes(buffer, data) -> int:
        buffer._storage.device = torch.device("meta")
        buffer.extend(data)
        return sum(v.numel() * v.element_size() for v in buffer._storage._storage.values(True, True))

    main = nbytes(make_replay(cfg), batch)
    # an opening is [slice_len] steps of the SLICE_KEYS (Collector._keep_opening)
    opening = batch.select(*SLICE_KEYS)[:1, :1].expand(1, cfg.slice_len).clone()
    return main, nbytes(make_opening_replay(cfg), opening) if cfg.opening_slices else 0


def decision_latency_ms(model: Path, calls: int = LATENCY_CALLS, seed: int = 0) -> float:
    """Median wall time of one greedy decision, batch 1, in ms: ``load_policy(model).batched.act`` (the
    path of the evaluators and of ``LoadedPolicy.act``: :func:`~cw_marl.learners.dqn_policy.greedy_step`)
    on a one-copy core of the checkpoint's world, timing only the slots where the UAV decides."""
    import numpy as np

    from cw_marl import load_policy
    from cw_marl.core import BatchedCore

    policy = load_policy(model).batched
    core = BatchedCore(policy.world, 1, np.random.default_rng(seed))
    policy.reset(core)
    times: list[float] = []
    while len(times) < calls + LATENCY_WARMUP:
        deciding = bool(core.remaining[0, 0] == 0)
        t = time.perf_counter()
        actions = policy.act(core)
        if deciding:
            times.append(time.perf_counter() - t)
        core.step(actions)
    return 1e3 * float(np.median(times[LATENCY_WARMUP:]))


def minutes_to_fraction(run_dir: Path, fraction: float = TIME_TO_FRACTION) -> tuple[float, float]:
    """Training minutes (wall, evaluations included) to the first evaluation with a return of at least
    ``fraction`` x the best evaluation return of the run (the best one is the checkpoint ``best.pt``), and
    that best return. From ``evaluations.csv`` (else the evaluation columns of ``metrics.csv``)."""
    for name, ret in (("evaluations.csv", "eval_return"), ("metrics.csv", "eval_return")):
        path = run_dir / name
        if path.is_file():
            with open(path, newline="") as f:
                rows = [(float(row["seconds"]), float(row[ret])) for row in csv.DictReader(f)
                        if row.get(ret) not in (None, "") and math.isfinite(float(row[ret]))]
            if rows:
                break
    else:
        raise FileNotFoundError(f"{run_dir}: no evaluations.csv or metrics.csv with an evaluation")
    best = max(v for _, v in rows)
    if not best > 0:
        raise ValueError(f"{run_dir}: best evaluation return {best:.4g} is not positive (no 98% of it)")
    return next(s for s, v in rows if v >= fraction * best) / 60.0, best


def draw_costs(r: dict, out: Path) -> tuple[dict, list[str]]:
    """Cost numbers of one finished draw, computed now from its checkpoint and run folder; None (and a
    note) where a file is missing or a measurement fails."""
    d, t = r["draw"], r["train"]
    notes: list[str] = []
    c: dict = {"draw": d["id"], "n_users": d["n_users"]}
    secs = t.get("seconds")
    if t.get("clock") == "cpu" and t.get("stopped_by") == "minutes":
        secs = 60.0 * t["minutes"]  # the CPU budget it trained for: per one core's second, not per busy wall second
    ok = isinstance(secs, (int, float)) and secs > 0
    c["decisions_per_s"] = t["frames"] / secs if ok else None
    c["slots_per_s"] = t["slots"] / secs if ok else None
    model, run_dir = _checkpoint(r, out)
    if model is None:
        notes.append(f"draw {d['id']}: no checkpoint at {t.get('model')} (nor in {out / 'runs'}): parameters, "
                     "memory, latency n/a")
    jobs = (("parameters", model, parameters_of), ("replay_bytes", model, replay_bytes),
            ("latency_ms", model, decision_latency_ms), ("minutes_to_98", run_dir, minutes_to_fraction))
    for key, path, fn in jobs:
        if path is None:
            c[key] = None
            continue
        try:
            c[key] = fn(path)
        except Exception as exc:  # noqa: BLE001 - a report never crashes on one draw's files
            c[key] = None
            notes.append(f"draw {d['id']}: {key} n/a ({type(exc).__name__}: {str(exc).splitlines()[0][:160]})")
    if run_dir is None:
        notes.append(f"draw {d['id']}: no run folder at {t.get('run_dir')} (nor in {out / 'runs'}): minutes to 98% n/a")
    rb = c.pop("replay_bytes")
    c["replay_bytes"], c["opening_bytes"] = rb if rb is not None else (None, None)
    m = c.pop("minutes_to_98")
    c["minutes_to_98"], c["best_eval_return"] = m if m is not None else (None, None)
    return c, notes


def _spread(values: list, fmt: str) -> str:
    """``mean`` of one value or ``mean (min-max)`` of several; n/a where none (and ``k of n`` if some)."""
    v = [x for x in values if x is not None]
    if not v:
        return "n/a"
    text = format(v[0], fmt) if len(set(v)) == 1 else (
        f"{format(sum(v) / len(v), fmt)} ({format(min(v), fmt)}–{format(max(v), fmt)})")
    return text + ("" if len(v) == len(values) else f" [{len(v)} of {len(values)}]")


def cost_table(costs: list[dict]) -> str:
    """One row per N: the mean over that N's draws and, where they differ, the range."""
    lines = ["| N | worlds | decisions/s trained | env slots/s trained | parameters | replay memory (MiB) | "
             "of it: episode openings (MiB) | decision latency, batch 1 (ms) | minutes to 98% of best eval |",
             "|---|---|---|---|---|---|---|---|---|"]
    for n in sorted({c["n_users"] for c in costs}):
        mine = [c for c in costs if c["n_users"] == n]
        mib = [None if c["replay_bytes"] is None else (c["replay_bytes"] + c["opening_bytes"]) / 2**20 for c in mine]
        opening = [None if c["opening_bytes"] is None else c["opening_bytes"] / 2**20 for c in mine]
        lines.append(f"| {n} | {len(mine)} | {_spread([c['decisions_per_s'] for c in mine], ',.0f')} | "
                     f"{_spread([c['slots_per_s'] for c in mine], ',.0f')} | "
                     f"{_spread([c['parameters'] for c in mine], ',.0f')} | {_spread(mib, ',.1f')} | "
                     f"{_spread(opening, ',.1f')} | "
                     f"{_spread([c['latency_ms'] for c in mine], '.3f')} | "
                     f"{_spread([c['minutes_to_98'] for c in mine], '.2f')} |")
    return "\n".join(lines) + "\n"


def cost_notes(workers: int) -> str:
    """How the cost columns were measured (the short text under the cost table). In full: the columns are
    computed at report time from each draw's checkpoint (``best.pt``) and run folder. Decisions/s and
    slots/s: the run's decisions (frames) and env slots over its training CPU time (one core; the
    ``--minutes`` budget; its wall time where a run stopped otherwise), evaluations during training
    included. Parameters: the elements of every tensor of the checkpoint's ``model`` state dict. Replay
    memory: the ``make_replay`` storage plus the episode-opening ``make_opening_replay`` one, of the
    checkpoint's DQNConfig, given their full shapes from one collected batch on torch's meta device, tensors'
    bytes summed (what the buffers hold once full). Decision latency: median of ``LATENCY_CALLS`` greedy
    decisions, batch 1, one torch thread, through ``load_policy(...).batched.act`` (the evaluator's path),
    measured now. Minutes to 98%: wall minutes from the start of training (its budget counts CPU time, so on
    busy cores the wall minutes run longer) to the first evaluation (``evaluations.csv``) with at least
    ``TIME_TO_FRACTION`` of the run's best evaluation return (training-time evaluations use their own
    episodes)."""
    side = f"{workers} worlds side by side, one core each" if workers > 1 else "one world at a time"
    return " ".join((
        "Costs come from each draw's checkpoint and run folder at report time; training rates were measured",
        f"while the study ran ({side}, shared cores: noisy) per training CPU second. Replay memory: both",
        f"replay storages at full size. Latency: median of {LATENCY_CALLS} greedy batch-1 decisions, one",
        f"thread. Minutes to {100 * TIME_TO_FRACTION:g}%: wall minutes to the first training evaluation at",
        f"{100 * TIME_TO_FRACTION:g}% of the run's best. In full: `cost_notes` in `train/many_users.py`."))


def report(results: list[dict], out: Path, figure_link: str | None, workers: int = 1
           ) -> tuple[str, str, list[dict]]:
    """The markdown of the results page (the per-world table, the fractions, the figure), of its detail (each
    policy's worst world, the cost against N), and the costs."""
    costs, missing = [], []
    for r in results:
        c, notes = draw_costs(r, out)
        costs.append(c)
        missing += notes
    fig = "" if figure_link is None else (
        f"\n![fraction of the bound against N]({figure_link})\n\nEvery policy's mean return over the upper bound "
        f"against N: the mean over each N's worlds (markers) and every world (faint points); dashed: "
        f"{100 * TIME_TO_FRACTION:g}% of the bound.\n")
    main = [tables(results, out),
            "\n### Every policy as a fraction of the bound and of the best\n\n"
            "Per world, in percent, `fraction of the bound / fraction of the best`: the policy's mean return over "
            "the upper bound, then over the best of the planner and the baselines (in bold; the planner's ratio is "
            "paired on its own smaller episode set; the DQN's can exceed 100). Column `bound`: the bound itself. "
            "95% CIs: `results.csv`.\n\n" + fraction_table(results) + fig]
    detail = ["\n### Each policy's worst world\n\nThe world where the policy's fraction of the best is lowest.\n\n"
              + worst_worlds(results),
              "\n### Cost against N\n\n" + cost_table(costs) + "\n" + cost_notes(workers) + "\n"
              + "".join(f"\n- {n}" for n in missing) + ("\n" if missing else "")]
    return "".join(main), "".join(detail), costs


def figure(results: list[dict], path: Path) -> Path | None:
    """The fraction-of-bound figure, or None where no world has a bound."""
    from cw_marl.viz.many_users_plot import WorldPoint, plot_fraction_of_bound

    pts = [WorldPoint(r["draw"]["n_users"], n, row["fraction_of_bound"]) for r in results
           for n, row in r["policies"].items() if row.get("fraction_of_bound") is not None]
    if not pts:
        return None
    return plot_fraction_of_bound(pts, policy_order(results), path,
                                  f"Many users: every policy as a fraction of the upper bound ({len(results)} worlds)")


def _one_thread() -> None:
    """One torch thread per process, as training uses (``DQNConfig.torch_threads``): on shared cores torch's
    default thread pool made a DQN decision step at N = 128 about 40x slower here (256 evaluation episodes
    of draw 13: 248 s with the default 2 threads, 6 s with one)."""
    import torch

    torch.set_num_threads(1)
    import_everything()


def import_everything() -> None:
    """Import now every module a draw imports lazily (the registry's builders, the bounds, the planner):
    a study runs for hours, and a module first imported mid-study from a tree edited meanwhile would mix
    two versions of the code in one process."""
    import importlib

    for spec in registry.REGISTRY.values():
        if isinstance(spec.build, str):
            importlib.import_module(spec.build.partition(":")[0])
    for module in ("cw_marl.bounds", "cw_marl.bounds.coupled", "cw_marl.policies.planner", "cw_marl.policies.index",
                   "cw_marl.policies.baselines", "cw_marl.policies.search", "cw_marl.policies.battery",
                   "cw_marl.policies.optimal", "cw_marl.learners.dqn_train", "cw_marl.learners.dqn_policy",
                   "cw_marl.checkpoints", "cw_marl.solvers.value_iteration"):
        importlib.import_module(module)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=world_draws.DESIGN_SIZE, help="the first DRAWS draws of the design")
    ap.add_argument("--complete", type=int, default=len(world_draws.COMPLETE_USERS),
                    help="and the first COMPLETE complete-graph draws (ids from "
                         f"{world_draws.COMPLETE_FIRST_ID}: N = 32, 64, 128; 0 = none)")
    ap.add_argument("--only", default=None, help="comma-separated draw ids (of the first --draws) to run")
    ap.add_argument("--minutes", type=float, default=10.0, help="training per draw: one core's CPU minutes")
    ap.add_argument("--episodes", type=int, default=4000, help="evaluation episodes per policy (common random numbers)")
    ap.add_argument("--search-episodes", type=int, default=2000, help="episodes per k_th candidate of threshold")
    ap.add_argument("--seed", type=int, default=world_draws.STUDY_SEED, help="seed of the world draws")
    ap.add_argument("--planner-seconds", type=float, default=120.0,
                    help="planner: evaluation CPU-time budget per world (its episode set, see planner_set)")
    ap.add_argument("--planner-chunk", type=int, default=16, help="planner: episodes per chunk")
    ap.add_argument("--planner-max-episodes", type=int, default=1024, help="planner: at most this many episodes")
    ap.add_argument("--eval-seed", type=int, default=0, help="seed of the evaluation episodes")
    ap.add_argument("--full-max-users", type=int, default=12, help="bound: fully observed MDP up to this many users")
    ap.add_argument("--out", default="logs/many_users", help="results and training runs (OUT/runs/)")
    ap.add_argument("--write-docs", action="store_true", help="write the table into docs/RESULTS.md (the full study)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.add_argument("--workers", type=int, default=1, help="worlds run side by side (one process and core each)")
    ap.add_argument("--report-only", action="store_true",
                    help="train and evaluate nothing: re-render the report from the finished draws in --out "
                         "(those matching these flags; the others are left out with a note)")
    args = ap.parse_args()
    from tqdm import tqdm

    if args.workers < 1:
        ap.error(f"--workers must be >= 1, got {args.workers}")
    if not args.planner_seconds > 0 or args.planner_chunk < 1 or args.planner_max_episodes < args.planner_chunk:
        ap.error("--planner-seconds must be > 0, --planner-chunk >= 1 and --planner-max-episodes >= --planner-chunk")
    _one_thread()

    out = ROOT / args.out
    if out.resolve().is_relative_to((ROOT / "models").resolve()):
        ap.error("--out must not be under models/ (the study never writes there)")
    out.mkdir(parents=True, exist_ok=True)
    if args.complete < 0:
        ap.error(f"--complete must be >= 0, got {args.complete}")
    ds = world_draws.draws(args.draws, args.seed) + world_draws.complete_draws(args.complete, args.seed)
    if args.only:
        ids = {int(v) for v in args.only.split(",")}
        bad = sorted(ids - {d["id"] for d in ds})
        if bad:
            ap.error(f"--only: no draw(s) {bad} among the first {args.draws} and the {args.complete} complete "
                     f"graph(s)")
        ds = [d for d in ds if d["id"] in ids]
    t0 = time.perf_counter()
    done = {d["id"]: r for d in ds if (r := finished(d, args, out)) is not None}
    left_out = []
    if args.report_only:
        left_out = [d["id"] for d in ds if d["id"] not in done]
        ds = [d for d in ds if d["id"] in done]
        if not ds:
            ap.error(f"--report-only: no finished draw in {out} matches these flags (settings {settings_key(args)})")
    # the costliest worlds first (the planner's and the evaluation's cost grow with N and gamma), so the
    # workers do not wait on one long world at the end
    todo = sorted((d for d in ds if d["id"] not in done), key=lambda d: (-d["n_users"], -d["gamma"]))
    with tqdm(total=len(ds), initial=len(done), desc="many users", unit="world", disable=args.quiet or None) as bar:
        if args.workers == 1:
            for d in todo:
                done[d["id"]] = run_draw(d, args, out, bar)
                bar.update(1)
        else:  # one process per world at a time (each trains on one thread), like train/generalization.py
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor, as_completed

            args.quiet = True  # no nested bars from the workers
            with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn"),
                                     initializer=_one_thread) as pool:
                jobs = {pool.submit(run_draw, d, args, out): d["id"] for d in todo}
                for job in as_completed(jobs):
                    done[jobs[job]] = job.result()
                    bar.set_postfix(finished=jobs[job])
                    bar.update(1)
    results = [done[d["id"]] for d in ds]
    (out / "results.json").write_text(json.dumps(results, indent=2))
    fig = figure(results, out / FIGURE)
    if fig is not None and args.write_docs:
        docs_fig = ROOT / "docs" / "figures" / FIGURE
        docs_fig.parent.mkdir(parents=True, exist_ok=True)
        docs_fig.write_bytes(fig.read_bytes())
    cmd = "python train/many_users.py " + " ".join(a for a in sys.argv[1:] if a != "--report-only")
    head = (f"Made by `{cmd}` (draw seed {args.seed}, evaluation seed {args.eval_seed}, {args.episodes:,} episodes "
            f"per policy, {args.minutes:g} minutes of training per world, default learner settings)"
            + (f"; draws {left_out} had no finished result matching these flags and are left out" if left_out
               else "") + ".\n\n")
    body, detail, costs = report(results, out, None if fig is None else FIGURE, args.workers)
    (out / "costs.json").write_text(json.dumps(costs, indent=2))
    md = head + body + detail
    (out / "results.md").write_text(md)
    if args.write_docs:  # the results page gets the tables and the figure, its detail page the rest
        from cw_marl.viz.results_doc import write_section

        docs_body = body if fig is None else body.replace(f"]({FIGURE})", f"](figures/{FIGURE})")
        link = ("\nEach policy's worst world and the cost against N (training speed, parameters, replay memory, "
                f"decision latency, minutes to 98% of the best evaluation): [{DETAIL_DOC}]({DETAIL_DOC}"
                f"#{DETAIL_ANCHOR}).\n")
        write_section(ROOT / "docs" / "RESULTS.md", "many_users",
                      "## Many users: untuned large worlds (issue 14)\n\n" + head + docs_body + link)
        write_section(ROOT / "docs" / DETAIL_DOC, "many_users_detail",
                      f"## {DETAIL_TITLE}\n\n" + head + detail.lstrip("\n"))
    print(md)
    print(f"{len(results)} world(s) in {time.perf_counter() - t0:.0f} s; files in {out}/")


if __name__ == "__main__":
    main()
