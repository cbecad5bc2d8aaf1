"""One pretrained network for any world (issue 32): train it, and measure it on worlds it never saw.

    python train/universal.py train --minutes 60              # a run into logs/universal/runs/ (resumable)
    python train/universal.py train --minutes 60 --resume     # continue the latest run where it stopped
    python train/universal.py publish                         # its best.pt to models/universal.pt
    python train/universal.py study --write-docs              # zero-shot on 24 fresh worlds (table, worst world)
    python train/universal.py versus --write-docs             # against the many-users study's 10-minute DQNs
    python train/universal.py heldout --model RUN/best.pt     # 30 worlds the run's selection never saw
    python train/universal.py heldout --policy myopic --seed 31337 --worlds 15   # a rule on the validation set

``train`` runs :func:`cw_marl.learners.universal.train_universal` (:class:`UniversalConfig`'s defaults plus
``--set KEY=VALUE``) on the wall clock; the training budget of the shipped model is the sum of its runs'
``seconds`` in ``run.json`` (``publish`` records it in the manifest entry).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import time  # noqa: E402

import numpy as np  # noqa: E402

from cw_marl import checkpoints, registry  # noqa: E402
from cw_marl.bench import UNIVERSAL_RECIPE  # noqa: E402
from cw_marl.evaluate import Evaluation, evaluate, paired_ratio  # noqa: E402
from cw_marl.learners.universal import (  # noqa: E402
    RECIPES,
    TOPOLOGIES,
    ZERO_SHOT_SEED,
    UniversalConfig,
    WorldRange,
    train_universal,
)
from cw_marl.model.validation import parse_settings  # noqa: E402
from cw_marl.viz.results_doc import add_doc_arguments, doc_path, write_study_doc  # noqa: E402

OUT = ROOT / "logs" / "universal"
#: the recipe of the shipped model: UniversalConfig's defaults with shorter slices and more of them, more
#: gradient steps a collection and a wider validation set (one definition, cw_marl/bench.py's)
RECIPE = UNIVERSAL_RECIPE


def cmd_train(args: argparse.Namespace) -> None:
    cfg = UniversalConfig.from_dict({**RECIPE, **parse_settings(args.set)})
    res = train_universal(cfg, run="universal", logs_dir=args.out, minutes=args.minutes,
                          resume=args.resume, progress=not args.quiet, collectors=args.collectors,
                          address=args.address, init=args.init)
    print(json.dumps({"run_dir": str(res.run_dir), "frames": res.frames, "updates": res.updates,
                      "best_eval": res.best_eval, "seconds": res.seconds, "stopped_by": res.stopped_by}))


# ------------------------------------------------------------------------------------------- the study
#: the zero-shot worlds' user counts: 8 with N <= 5 (measured against the exact optimum; a grid of 4 is 2 x 2, and
#: the mixture has two sticky users at N = 5, too long a memory for the exact solver), 16 up to 128
ZERO_SHOT_USERS = (3, 4, 4, 3, 4, 5, 5, 4, 8, 12, 16, 24, 32, 48, 64, 96, 128, 128, 20, 40, 80, 100, 64, 10)
GAMMAS = (0.9, 0.95, 0.99)
#: the baselines of the many-users study (compare's default table less optimal, tabular_q and dqn) and the
#: planner's own base
BASELINES = tuple(n for n in registry.compare_defaults() if n not in ("optimal", "tabular_q", "dqn")) + (
    "head_for_best",)
MODEL = ROOT / "models" / "universal.pt"
#: the planner's episodes are run in chunks of this many (a quarter of it above 32 users), from this seed
PLANNER_CHUNK = 16
PLANNER_SEED = 1_000_003


def zero_shot_worlds(seed: int = ZERO_SHOT_SEED) -> list[dict]:
    """The 24 worlds of the zero-shot study: world ``i`` has ``ZERO_SHOT_USERS[i]`` users (a grid rounds
    it to rows x cols), topology ``i mod 5``, discount ``i mod 3`` and recipe ``(i // 5) mod 2``, drawn
    from ``numpy.random.default_rng([seed, i])`` (a seed the training never uses). A world of N <= 5 whose
    exact optimum the solver cannot hold (over its 3e7 belief states at the cap error of
    :func:`cw_marl.registry.optimal_cap`: sticky users need long memories) is drawn again from
    ``[seed, i, a]``, ``a = 1, 2, ...`` (``redraws``), so that every small world has its optimum."""
    out = []
    for i, n in enumerate(ZERO_SHOT_USERS):
        r = WorldRange(n_min=n, n_max=n, topologies=(TOPOLOGIES[i % 5],), gammas=(GAMMAS[i % 3],),
                       recipes=(RECIPES[(i // 5) % 2],))
        for a in range(200):
            world, gamma, about = r.draw(np.random.default_rng([seed, i] + ([a] if a else [])))
            if world.n_users > 5:
                break
            try:
                registry.optimal_cap(world)
                break
            except registry.PolicyUnavailableError:
                continue
        out.append({"id": i, "world": world, "gamma": gamma, "redraws": a, **about})
    return out


def planner_chunk(world) -> int:
    """Episodes of one planner batch on ``world``: :data:`PLANNER_CHUNK`, a quarter of it above 32 users."""
    return PLANNER_CHUNK if world.n_users <= 32 else PLANNER_CHUNK // 4


def references(w: dict, episodes: int, planner_seconds: float, out: Path) -> dict:
    """What the universal network is measured against on world ``w``, which does not depend on the model:
    every baseline (and with N <= 5 the optimum) on ``episodes`` episodes of seed 0, and the planner on a
    time-budgeted set of its own (chunks of PLANNER_CHUNK, fewer at large N, where one chunk takes minutes).
    Kept per episode in ``out/world{id}.refs.npz``, so a new model is measured on the same episodes."""
    path = out / f"world{w['id']}.refs.npz"
    if path.is_file():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    world, gamma = w["world"], w["gamma"]
    settings = registry.PolicySettings(episodes=episodes, seed=0, progress=False).validated()
    refs = {}
    for name in list(BASELINES) + (["optimal"] if world.n_users <= 5 else []):
        policy, _ = registry.make_policy(name, world, gamma, settings)
        refs[name] = evaluate(world, policy, gamma, episodes=episodes, seed=0).returns
    chunk = planner_chunk(world)
    planner, _ = registry.make_policy("planner", world, gamma, settings)
    t = time.process_time()
    first = evaluate(world, planner, gamma, episodes=chunk, seed=PLANNER_SEED, batch_size=chunk)
    k = max(1, min(episodes // chunk, int(planner_seconds // max(time.process_time() - t, 1e-9))))
    refs["planner"] = (first if k == 1 else evaluate(world, planner, gamma, episodes=chunk * k, seed=PLANNER_SEED,
                                                     batch_size=chunk)).returns
    np.savez(path, **refs)
    return refs


def evaluate_world(w: dict, model: Path, episodes: int, planner_seconds: float, out: Path) -> dict:
    """The universal network on world ``w`` against the best of every baseline and the planner
    (:func:`references`), on common random numbers (paired CI); with N <= 5 also against the optimum.
    ``out/world{id}.json`` keeps the row of ``model`` (a row of another model is measured again)."""
    path = out / f"world{w['id']}.json"
    if path.is_file():
        row = json.loads(path.read_text())
        if row.get("model") == str(model):
            return row
    world, gamma = w["world"], w["gamma"]
    refs = {k: Evaluation.of_returns(k, v) for k, v in references(w, episodes, planner_seconds, out).items()}
    t = time.perf_counter()
    universal = checkpoints.load(model, world, gamma).batched
    evals = {"universal": evaluate(world, universal, gamma, episodes=episodes, seed=0)}
    seconds = time.perf_counter() - t
    planner = refs.pop("planner")
    on_planner_set = evaluate(world, universal, gamma, episodes=planner.episodes, seed=PLANNER_SEED,
                              batch_size=planner_chunk(world))
    evals.update(refs)
    means = {n: evals[n].mean_return for n in BASELINES}
    best = max(means, key=means.get)
    r_best, ci_best = paired_ratio(evals["universal"], evals[best])
    r_plan, ci_plan = paired_ratio(on_planner_set, planner)
    row = {k: v for k, v in w.items() if k != "world"}
    row.update(model=str(model), world_kwargs=world.env_kwargs(), episodes=episodes,
               planner_episodes=planner.episodes, returns={n: [e.mean_return, e.ci95] for n, e in evals.items()},
               planner=[planner.mean_return, planner.ci95], best_baseline=best, vs_best=[r_best, ci_best],
               vs_planner=[r_plan, ci_plan], universal_seconds=round(seconds, 2))
    # the reference: the best of the planner and every baseline (each ratio on its own paired set)
    row["vs_reference"] = min([r_best, ci_best], [r_plan, ci_plan])
    if "optimal" in evals:
        row["vs_optimal"] = list(paired_ratio(evals["universal"], evals["optimal"]))
    path.write_text(json.dumps(row, indent=1))
    return row


def torch_one_thread() -> None:
    """A worker's torch on one thread (the workers share the machine's cores)."""
    import torch

    torch.set_num_threads(1)


def study_world(i: int, model: Path | None, episodes: int, planner_seconds: float, out: Path) -> dict | None:
    """:func:`evaluate_world` of zero-shot world ``i`` (in a worker: the world is rebuilt from its id); with
    no model only its :func:`references`."""
    w = next(w for w in zero_shot_worlds() if w["id"] == i)
    if model is None:
        references(w, episodes, planner_seconds, out)
        return None
    return evaluate_world(w, model, episodes, planner_seconds, out)


def study_table(rows: list[dict]) -> str:
    head = ("| world | topology | N | travel | users | gamma | universal | best baseline | universal / best "
            "| universal / planner | universal / optimum |\n|---|---|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for r in rows:
        u = r["returns"]["universal"]
        b = r["returns"][r["best_baseline"]]
        opt = f"{100 * r['vs_optimal'][0]:.2f}% ± {100 * r['vs_optimal'][1]:.2f}" if "vs_optimal" in r else ""
        lines.append(f"| {r['id']} | {r['topology']} | {r['n_users']} | 1-{r['travel_max']} | {r['recipe']} | "
                     f"{r['gamma']} | {u[0]:.4f} ± {u[1]:.4f} | {r['best_baseline']} {b[0]:.4f} | "
                     f"{100 * r['vs_best'][0]:.2f}% ± {100 * r['vs_best'][1]:.2f} | "
                     f"{100 * r['vs_planner'][0]:.2f}% ± {100 * r['vs_planner'][1]:.2f} | {opt} |")
    return head + "\n".join(lines) + "\n"


def study_summary(rows: list[dict]) -> str:
    small = [r for r in rows if "vs_optimal" in r]
    large = [r for r in rows if "vs_optimal" not in r]
    worst_small = min(small, key=lambda r: r["vs_optimal"][0]) if small else None
    worst_large = min(large, key=lambda r: r["vs_reference"][0]) if large else None
    at_best = sum(r["vs_best"][0] + r["vs_best"][1] >= 1.0 and r["vs_planner"][0] + r["vs_planner"][1] >= 1.0
                  for r in rows)
    lines = []
    if small:
        ok = sum(r["vs_optimal"][0] >= 0.98 for r in small)
        lines.append(f"- N <= 5: {ok} of {len(small)} worlds at or above 98% of the exact optimum; worst world "
                     f"{worst_small['id']} ({worst_small['topology']} {worst_small['n_users']}, gamma "
                     f"{worst_small['gamma']}) at {100 * worst_small['vs_optimal'][0]:.2f}% ± "
                     f"{100 * worst_small['vs_optimal'][1]:.2f}.")
    if large:
        ok = sum(r["vs_reference"][0] >= 0.97 for r in large)
        lines.append(f"- N > 5: {ok} of {len(large)} worlds at or above 97% of the best of the planner and every "
                     f"baseline; worst world {worst_large['id']} ({worst_large['topology']} {worst_large['n_users']}, "
                     f"gamma {worst_large['gamma']}) at {100 * worst_large['vs_reference'][0]:.2f}% ± "
                     f"{100 * worst_large['vs_reference'][1]:.2f}.")
    lines.append(f"- At or above the best of the planner and every baseline (within the paired CI): {at_best} of "
                 f"{len(rows)} worlds.")
    return "\n".join(lines) + "\n"


def command_options(args: argparse.Namespace) -> str:
    """The options of a study's command line that change what it measures: another model, a subset."""
    out = ""
    if args.model != MODEL:
        out += f" --model {args.model.relative_to(ROOT) if args.model.is_relative_to(ROOT) else args.model}"
    if args.only:
        out += f" --only {args.only}"
    return out


def cmd_study(args: argparse.Namespace) -> None:
    if args.write_docs:
        doc_path(args)
    out = args.out / "zero_shot"
    out.mkdir(parents=True, exist_ok=True)
    worlds = zero_shot_worlds()
    if args.only:
        keep = {int(v) for v in args.only.split(",")}
        worlds = [w for w in worlds if w["id"] in keep]
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    ids = [w["id"] for w in worlds]
    with ProcessPoolExecutor(args.workers, initializer=torch_one_thread) as pool:
        model = None if args.references_only else args.model
        jobs = [pool.submit(study_world, i, model, args.episodes, args.planner_seconds, out) for i in ids]
        rows = [j.result() for j in tqdm(jobs, desc="zero-shot worlds", disable=None)]
    if model is None:
        print(f"references of {len(ids)} worlds in {out}")
        return
    md = (study_summary(rows) + "\n" + study_table(rows) + "\n"
          + f"Command: `python train/universal.py study{command_options(args)} --workers 2 --write-docs` "
          f"({args.episodes:,} episodes a world, "
          f"seed 0; the planner on its own set of {PLANNER_CHUNK} x K episodes ({PLANNER_CHUNK // 4} x K above 32 "
          f"users), K from {args.planner_seconds:g} CPU seconds, every ratio paired on common random numbers). "
          "Worlds from `zero_shot_worlds()` in train/universal.py (seed 4242, never used in training).\n")
    (out / "results.md").write_text(md)
    print(md)
    write_study_doc(args, md)


# ------------------------------------------------------------------ against the many-users study's DQNs
#: the many-users study's worlds (train/many_users.py) with a trained 10-minute DQN
MANY_USERS = ROOT / "logs" / "many_users"
VERSUS_DRAWS = (0, 3, 4, 6, 7, 8, 9, 10, 11, 12, 13, 14)


def study_dqn_returns(i: int, episodes: int, out: Path) -> np.ndarray:
    """The many-users study's 10-minute DQN of draw ``i`` on ``episodes`` episodes of seed 0, per episode
    (kept in ``out/draw{i}.dqn.{episodes}.npy``: it does not depend on the universal model)."""
    from cw_marl.model import draws

    path = out / f"draw{i}.dqn.{episodes}.npy"
    if path.is_file():
        return np.load(path)
    trained = json.loads((MANY_USERS / f"draw{i}.train.json").read_text())
    d = draws.draw(i)
    world = draws.world(d)
    returns = evaluate(world, checkpoints.load(trained["model"]).batched, d["gamma"], episodes=episodes, seed=0).returns
    np.save(path, returns)
    return returns


def versus_draw(i: int, model: Path | None, episodes: int, minutes: float, out: Path) -> dict | None:
    """Draw ``i`` of the many-users study: the universal network zero-shot, and after ``minutes`` CPU
    minutes of ``--init`` fine-tuning with the default settings, each against the study's own 10-minute DQN
    on the same ``episodes`` (seed 0, paired). With no model only the DQN's returns
    (:func:`study_dqn_returns`)."""
    from cw_marl.learners.dqn_train import resolve_options, train
    from cw_marl.model import draws

    path = out / f"draw{i}.json"
    if path.is_file():
        row = json.loads(path.read_text())
        if row.get("model") == str(model):
            return row
    d = draws.draw(i)
    world, gamma = draws.world(d), d["gamma"]
    ev_dqn = Evaluation.of_returns("dqn", study_dqn_returns(i, episodes, out))
    if model is None:
        return None
    zero = checkpoints.load(model, world, gamma).batched
    ev_zero = evaluate(world, zero, gamma, episodes=episodes, seed=0)
    flags = {"p": d["p"], "q": d["q"], "gamma": gamma, "topology": d["topology"], "n_users": d["n_users"]}
    flags.update({"graph_seed": d["graph_seed"]} if d["topology"] == "geometric" else
                 {"travel_slots": d["travel_slots"]})
    _, train_world, cfg = resolve_options(None, flags, init=model)
    res = train(train_world, cfg, f"finetune_draw{i}", logs_dir=out, minutes=minutes, progress=False, init=model,
                clock="cpu")
    ev_tuned = evaluate(world, checkpoints.load(res.model_path).batched, gamma, episodes=episodes, seed=0)
    row = {"draw": i, "model": str(model), "topology": d["topology"], "n_users": d["n_users"], "gamma": gamma,
           "episodes": episodes,
           "dqn": [ev_dqn.mean_return, ev_dqn.ci95], "zero_shot": [ev_zero.mean_return, ev_zero.ci95],
           "fine_tuned": [ev_tuned.mean_return, ev_tuned.ci95], "zero_vs_dqn": list(paired_ratio(ev_zero, ev_dqn)),
           "tuned_vs_dqn": list(paired_ratio(ev_tuned, ev_dqn)), "fine_tune_minutes": minutes,
           "fine_tune_frames": res.frames, "fine_tune_run": str(res.run_dir)}
    path.write_text(json.dumps(row, indent=1))
    return row


def versus_report(rows: list[dict], minutes: float) -> str:
    head = ("| draw | world | gamma | study DQN (10 min) | zero-shot | zero-shot / DQN | after "
            f"{minutes:g} min --init | fine-tuned / DQN |\n|---|---|---|---|---|---|---|---|\n")
    lines = [f"| {r['draw']} | {r['topology']} {r['n_users']} | {r['gamma']} | {r['dqn'][0]:.4f} | "
             f"{r['zero_shot'][0]:.4f} | {100 * r['zero_vs_dqn'][0]:.2f}% ± {100 * r['zero_vs_dqn'][1]:.2f} | "
             f"{r['fine_tuned'][0]:.4f} | {100 * r['tuned_vs_dqn'][0]:.2f}% ± {100 * r['tuned_vs_dqn'][1]:.2f} |"
             for r in rows]
    zero_ok = sum(r["zero_vs_dqn"][0] >= 0.97 for r in rows)
    tuned_ok = sum(r["tuned_vs_dqn"][0] + r["tuned_vs_dqn"][1] >= 1.0 for r in rows)
    worst = min(rows, key=lambda r: r["zero_vs_dqn"][0])
    summary = (f"- Zero-shot at or above 97% of the study's 10-minute DQN on {zero_ok} of {len(rows)} worlds; worst "
               f"draw {worst['draw']} ({worst['topology']} {worst['n_users']}) at "
               f"{100 * worst['zero_vs_dqn'][0]:.2f}%.\n"
               f"- After {minutes:g} CPU minutes of `cw-marl train --init MODEL`: at or above the DQN "
               f"within the paired CI on {tuned_ok} of {len(rows)} worlds.\n")
    return summary + "\n" + head + "\n".join(lines) + "\n"


def cmd_versus(args: argparse.Namespace) -> None:
    if args.write_docs:
        doc_path(args)
    out = args.out / "versus"
    out.mkdir(parents=True, exist_ok=True)
    draws_ = VERSUS_DRAWS if not args.only else tuple(int(v) for v in args.only.split(","))
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    with ProcessPoolExecutor(args.workers, initializer=torch_one_thread) as pool:
        model = None if args.references_only else args.model
        jobs = [pool.submit(versus_draw, i, model, args.episodes, args.minutes, out) for i in draws_]
        rows = [j.result() for j in tqdm(jobs, desc="many-users worlds", disable=None)]
    if model is None:
        print(f"the study DQNs' returns on {len(draws_)} draws in {out}")
        return
    md = (versus_report(rows, args.minutes) + "\n"
          + f"Command: `python train/universal.py versus{command_options(args)} --workers 2 --write-docs` "
          f"({args.episodes:,} episodes a world, seed 0, paired; the DQNs of `python train/many_users.py`, their "
          "checkpoints in logs/many_users/; fine-tuning on the CPU clock with the default --init settings).\n")
    (out / "results.md").write_text(md)
    print(md)
    write_study_doc(args, md)


#: the held-out check's default seed: neither the training's validation seed nor the zero-shot study's
HELDOUT_SEED = 777


def cmd_heldout(args: argparse.Namespace) -> None:
    """The model on ``--worlds`` validation-style worlds from a seed the run's selection never saw: each
    world's return over the best baseline's (:func:`cw_marl.learners.universal.reference_return`, the same
    episodes), worst first; the mean the training scores, and how many worlds are below 97%. A check of
    the selection: a run's best validation score can rise while these do not. ``--policy NAME`` scores a
    registered policy instead (a rule's score on the same worlds; the validation seed is allowed there, so
    a rule's score says what a run's validation scores are worth)."""
    from dataclasses import replace

    from tqdm import tqdm

    from cw_marl.core import BatchedCore
    from cw_marl.learners.universal import reference_returns, validation_set

    cfg = UniversalConfig.from_dict(RECIPE)
    worlds = validation_set(replace(cfg, validation_worlds=args.worlds), seed=args.seed)
    rows = []
    for world, gamma, about in tqdm(worlds, desc="held-out worlds", disable=None):
        if args.policy is not None:
            policy = registry.make_policy(args.policy, world, gamma)[0]
        else:
            policy = checkpoints.load(args.model, world, gamma).batched
        got = evaluate(world, policy, gamma, episodes=args.episodes, seed=args.seed).mean_return
        refs = reference_returns(world, gamma, args.episodes, args.seed)
        best = max(refs, key=refs.get)
        start_value = None
        if args.policy is None:
            # the network's own value of the standard start (its largest Q at the first decision, every
            # episode's first state): against its measured return, how far its values are off on this world
            policy.reset(start := BatchedCore(world, 1, np.random.default_rng(0)))
            policy.act(start)
            start_value = float(policy.last_q_values[0].max())
        rows.append({**about, "n_users": world.n_users, "universal": got, "best_baseline": refs[best],
                     "best_name": best, "baselines": refs, "start_value": start_value,
                     "fraction": got / refs[best]})
    fr = np.array([r["fraction"] for r in rows])
    out = {"model": args.policy or str(args.model), "seed": args.seed, "worlds": args.worlds, "episodes": args.episodes,
           "mean_fraction": float(fr.mean()), "worst_fraction": float(fr.min()),
           "below_97": int((fr < 0.97).sum()), "rows": sorted(rows, key=lambda r: r["fraction"])}
    if args.json:
        print(json.dumps(out, indent=1))
        return
    print(f"{args.model}: mean {out['mean_fraction']:.4f} of the best baseline over {args.worlds} worlds (seed "
          f"{args.seed}), worst {out['worst_fraction']:.4f}, {out['below_97']} below 0.97")
    for r in out["rows"]:
        if r["fraction"] < 0.97:
            same = [k for k, v in r["baselines"].items() if abs(v - r["universal"]) <= 1e-9 * abs(v)]
            print(f"  {r['fraction']:.4f}  {r['topology']} N={r['n_users']} travel<={r['travel_max']} "
                  f"{r['recipe']} gamma={r['gamma']}: best {r['best_name']}"
                  + ("" if r["start_value"] is None else
                     f"; start value {r['start_value']:.2f} for a return of {r['universal']:.2f}")
                  + (f"; returns what {', '.join(same)} returns" if same else ""))


def cmd_ray_check(args: argparse.Namespace) -> None:
    """``--frames`` decisions of the recipe collected in this process, then by two local Ray actors, for each
    of ``--seeds`` seeds: the final evaluation of every run (validation worlds, fraction of the best
    baseline), and the two paths' mean over the seeds with the 95% CI of their difference (Welch, t with
    the seeds' degrees of freedom). One run's evaluation moves with its seed more than with how it
    collects, so one seed a path cannot tell the paths apart."""
    from scipy import stats

    out = {"frames": args.frames, "seeds": args.seeds, "runs": {"local": [], "ray2": []}}
    for seed in range(args.seeds):
        cfg = UniversalConfig.from_dict({**RECIPE, "total_frames": args.frames, "seed": seed,
                                         "eval_every_frames": max(args.frames // 4, 1)})
        for name, collectors in (("local", 0), ("ray2", 2)):
            res = train_universal(cfg, run=f"ray_check_{name}_seed{seed}", logs_dir=args.out, progress=False,
                                  collectors=collectors)
            last = (res.run_dir / "evaluations.csv").read_text().splitlines()[-1].split(",")
            out["runs"][name].append({"seed": seed, "frames": res.frames, "seconds": round(res.seconds, 1),
                                      "final_eval": float(last[4]), "final_ci95": float(last[5])})
    a, b = (np.array([r["final_eval"] for r in out["runs"][k]]) for k in ("local", "ray2"))
    out["mean"] = {"local": float(a.mean()), "ray2": float(b.mean())}
    out["final_difference"] = float(b.mean() - a.mean())
    if args.seeds >= 2:
        va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
        dof = (va + vb) ** 2 / max(va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1), 1e-300)
        out["difference_ci95"] = float(stats.t.ppf(0.975, dof) * np.sqrt(va + vb))
        out["within_ci"] = bool(abs(out["final_difference"]) <= out["difference_ci95"])
    (args.out / "results.json").write_text(json.dumps(out, indent=1))
    print(json.dumps(out, indent=1))


#: the shipped model's training budget (issue 32): the seconds of every run in its lineage, at most this
TRAINING_BUDGET_SECONDS = 2 * 3600


def lineage(run_dir: Path) -> list[tuple[Path, dict]]:
    """``run_dir`` and the runs its weights came from (``run.json``'s ``init``: a checkpoint inside another run
    folder), oldest first."""
    from cw_marl.learners.runs import read_run

    chain: list[tuple[Path, dict]] = []
    while True:
        info = read_run(run_dir)
        chain.append((run_dir, info))
        init = info.get("init")
        if init is None:
            return chain[::-1]
        parent = Path(init) if Path(init).is_absolute() else ROOT / init
        if not (parent.parent / "run.json").is_file() or any(parent.parent == d for d, _ in chain):
            raise SystemExit(f"publish: {run_dir} started from {init}, which is not a checkpoint in a run folder: "
                             "its training time cannot be counted")
        run_dir = parent.parent


def run_command(info: dict) -> str:
    """The ``train`` command line that made a run: its minutes, its ``--init`` and the settings in which its
    learner differs from the recipe."""
    from cw_marl.learners.runs import training_seconds

    recipe = json.loads(json.dumps(UniversalConfig.from_dict(RECIPE).to_dict()))  # as run.json holds it
    sets = " ".join(f"--set {k}={v}" for k, v in info["learner"].items() if recipe.get(k) != v)
    init = f" --init {info['init']}" if info.get("init") else ""
    minutes = round(training_seconds(info) / 60)
    return f"python train/universal.py train --minutes {minutes}{init}{' ' + sets if sets else ''}"


def cmd_publish(args: argparse.Namespace) -> None:
    """The latest run's ``best.pt`` to ``models/universal.pt`` with its manifest entry: what it was trained
    on, the commands of its lineage (:func:`lineage`), their training time (``run.json``'s
    ``training_seconds``, refused over :data:`TRAINING_BUDGET_SECONDS`) and its measured quality (its own
    world, and where the zero-shot study has run, where its table is)."""
    from cw_marl import models_manifest
    from cw_marl.learners.runs import find_run, training_seconds

    run_dir = find_run(args.run, args.out)
    chain = lineage(run_dir)
    seconds = sum(training_seconds(i) for _, i in chain)
    if seconds > TRAINING_BUDGET_SECONDS:
        raise SystemExit(f"publish: {run_dir}'s lineage trained {seconds / 60:.0f} min, over the budget of "
                         f"{TRAINING_BUDGET_SECONDS // 60} min")
    blob = checkpoints.read(run_dir / "best.pt")
    checkpoints.publish(run_dir / "best.pt", MODEL, force=True)
    entries = [e for e in models_manifest.read() if e["file"] != MODEL.name]
    pol = checkpoints.load(MODEL)
    check = evaluate(pol.world, pol.batched, pol.gamma, episodes=200, seed=0)
    u = blob["universal"]
    entry = {"file": MODEL.name,
             "world": (f"any world of one UAV: N {u['n_min']}-{u['n_max']}, {', '.join(u['topologies'])}, travel 1-"
                       f"{u['travel_max']} slots an edge, gamma {min(u['gammas'])}-{max(u['gammas'])} (its own "
                       f"example: {models_manifest.describe(blob)})"),
             "purpose": "zero-shot on a new world (load_policy(..., world=, gamma=), cw-marl compare --policies "
                        "universal), or a start for cw-marl train --init",
             "made_by": ", then ".join([run_command(i) for _, i in chain] + ["python train/universal.py publish"]),
             "trained": {"run": str(run_dir.relative_to(ROOT)) if run_dir.is_relative_to(ROOT) else str(run_dir),
                         "seconds": round(seconds, 1), "runs": len(chain), "frames": blob.get("frames"),
                         "worlds_trained": blob.get("worlds_trained"), "best_eval": blob.get("best_eval")},
             "check": {"episodes": 200, "seed": 0, "mean_return": check.mean_return, "ci95": check.ci95,
                       "made_at": "python train/universal.py publish"}}
    entry["measured"] = models_manifest.measure(entry)
    summary = args.out / "zero_shot" / "results.md"
    if summary.is_file():
        entry["zero_shot"] = ("docs/notes/results_detail.md, 'One network for any world' "
                              "(python train/universal.py study --workers 2 --write-docs)")
    models_manifest.write(sorted(entries + [entry], key=lambda e: e["file"]))
    models_manifest.README.write_text(models_manifest.render(models_manifest.read()))
    print(json.dumps({k: entry[k] for k in ("file", "trained", "measured")}, indent=1))


def study_parser(sub, name: str, help_text: str, episodes: int, ids: str, section: str, title: str):
    """A study's subcommand with the options ``study`` and ``versus`` share (the model, episodes, worker
    processes, a subset, the output folder and where --write-docs writes)."""
    p = sub.add_parser(name, help=help_text)
    p.add_argument("--model", type=Path, default=MODEL)
    p.add_argument("--episodes", type=int, default=episodes)
    p.add_argument("--workers", type=int, default=1, help="worlds at once (processes)")
    p.add_argument("--only", default=None, help=f"comma-separated {ids} ids")
    p.add_argument("--out", type=Path, default=OUT)
    add_doc_arguments(p, section, title, doc="docs/notes/results_detail.md")
    return p


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("train", help="train (or --resume) the universal network")
    p.add_argument("--minutes", type=float, default=60.0)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--init", type=Path, default=None,
                   help="a new run from this universal checkpoint's weights (e.g. with another --set)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--collectors", type=int, default=0,
                   help="Ray actors collecting the pool's worlds (0: in this process, the default)")
    p.add_argument("--address", default=None, help="a Ray cluster: auto or HOST:PORT (default: a local instance)")
    p.set_defaults(func=cmd_train)
    p = sub.add_parser("ray-check", help="the same run in this process and on two Ray actors: their evaluations")
    p.add_argument("--frames", type=int, default=600_000)
    p.add_argument("--seeds", type=int, default=3, help="runs a path (seeds 0, 1, ...)")
    p.add_argument("--out", type=Path, default=OUT / "ray_check")
    p.set_defaults(func=cmd_ray_check)
    p = sub.add_parser("publish", help="the latest run's best.pt to models/universal.pt, with its manifest entry")
    p.add_argument("--run", default="universal", help="a run folder or name (default: the latest universal run)")
    p.add_argument("--out", type=Path, default=OUT)
    p.set_defaults(func=cmd_publish)
    p = sub.add_parser("heldout", help="the model on validation-style worlds of a seed its selection never saw")
    p.add_argument("--model", type=Path, default=MODEL)
    p.add_argument("--policy", default=None,
                   help="a registered policy (e.g. myopic) in place of the model: a rule's score on the same worlds")
    p.add_argument("--worlds", type=int, default=30)
    p.add_argument("--seed", type=int, default=HELDOUT_SEED)
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_heldout)
    p = study_parser(sub, "study", "zero-shot on the 24 worlds of zero_shot_worlds()", 2_000, "world",
                     "universal_zero_shot", "One network for any world: zero-shot on 24 new worlds (issue 32)")
    p.add_argument("--planner-seconds", type=float, default=20.0, help="CPU seconds of the planner a world")
    p.add_argument("--references-only", action="store_true",
                   help="only what the model is measured against (cached per world; needs no model)")
    p.set_defaults(func=cmd_study)
    p = study_parser(sub, "versus", "zero-shot and fine-tuned against the many-users study's 10-minute DQNs", 4_000,
                     "draw", "universal_versus", "One network for any world: against the many-users DQNs (issue 32)")
    p.add_argument("--minutes", type=float, default=2.0, help="CPU minutes of --init fine-tuning a world")
    p.add_argument("--references-only", action="store_true",
                   help="only the study DQNs' returns (cached per draw; needs no model)")
    p.set_defaults(func=cmd_versus)
    args = parser.parse_args(argv)
    if args.command == "heldout":
        from cw_marl.learners.universal import VALIDATION_SEED

        if args.worlds < 1 or args.episodes < 2:
            parser.error(f"heldout: --worlds must be >= 1 and --episodes >= 2, got {args.worlds} and {args.episodes}")
        if args.policy is not None:
            try:
                registry.check_names([args.policy], "--policy")
            except ValueError as exc:
                parser.error(str(exc))
        elif args.seed == VALIDATION_SEED:  # a rule may be scored there: what the validation scores mean
            parser.error(f"heldout: --seed {VALIDATION_SEED} is the training's validation seed; a held-out check "
                         "needs another")
    args.func(args)


if __name__ == "__main__":
    main()
