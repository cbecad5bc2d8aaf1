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
``OUT/results.csv`` (one row per world and policy) and ``OUT/results.md``. ``--write-docs`` puts the table
into docs/RESULTS.md (section ``many_users``); only the full study should do that.

    python train/many_users.py --minutes 10 --workers 2              # the study: 15 draws, two at a time
    python train/many_users.py --only 0,3 --minutes 1 --out logs/many_users_smoke   # a smoke run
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

from cw_marl.evaluate import Evaluation, evaluate, paired_ratio  # noqa: E402
from cw_marl.model import draws as world_draws  # noqa: E402
from cw_marl.policies import registry  # noqa: E402

#: the baselines: every policy of ``cw-marl compare``'s default table that needs no solver, no Q-table and
#: no checkpoint (the exact optimum stops at N <= 5; tabular_q's tables do not fit these worlds)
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
        notes.append("no planner column: no policy 'planner' in cw_marl/policies/registry.py when this ran")
    if importlib.util.find_spec("cw_marl.bounds") is None:
        notes.append("no bound column: cw_marl.bounds does not import")
    return tuple(names), notes


def settings_key(args: argparse.Namespace) -> dict:
    """What a finished draw's numbers depend on besides the draw itself (a match means: skip it)."""
    return {"minutes": args.minutes, "episodes": args.episodes, "search_episodes": args.search_episodes,
            "eval_seed": args.eval_seed, "full_max_users": args.full_max_users,
            "planner": [args.planner_seconds, args.planner_chunk, args.planner_max_episodes]}


def train_draw(d: dict, world, args: argparse.Namespace, out: Path) -> dict:
    """The draw's trained DQN: a finished earlier run of it with the same minutes, or a new one."""
    from cw_marl.learners.dqn import DQNConfig
    from cw_marl.learners.dqn_train import train

    marker = out / f"draw{d['id']}.train.json"
    if marker.is_file():
        done = json.loads(marker.read_text())
        if done.get("draw") == d and done.get("minutes") == args.minutes and Path(done["model"]).is_file():
            return done
    cfg = DQNConfig(gamma=d["gamma"])  # the default learner settings; only the world's discount
    res = train(world, cfg, f"draw{d['id']}", logs_dir=out, minutes=args.minutes, progress=not args.quiet,
                reference=False)
    done = {"draw": d, "minutes": args.minutes, "model": str(res.model_path), "run_dir": str(res.run_dir),
            "frames": res.frames, "slots": res.slots, "updates": res.updates, "seconds": res.seconds,
            "best_eval_return": res.best_eval, "stopped_by": res.stopped_by}
    marker.write_text(json.dumps(done, indent=2))
    return done


def upper_bound(world, gamma: float, full_max_users: int) -> dict | None:
    if importlib.util.find_spec("cw_marl.bounds") is None:
        return None
    from cw_marl.bounds.api import upper_bounds

    b = upper_bounds(world, gamma, full_max_users=full_max_users)
    return {"upper_bound": b["upper_bound"], "best": b["best"], "bounds": b["bounds"], "seconds": b["seconds"]}


def planner_set(world, gamma: float, built: dict, args: argparse.Namespace) -> dict:
    """The planner on a time-budgeted episode set, and every other built policy on the same episodes.

    The rollout planner costs about (evaluation slots) x (rollout slots) x N per episode: at gamma = 0.99 and
    N = 128 one episode takes minutes here, so it cannot run the study's ``--episodes``. It runs
    ``K x --planner-chunk`` episodes from seed ``--eval-seed + PLANNER_SEED_OFFSET``, K from the first
    chunk's time and ``--planner-seconds`` (at most ``--planner-max-episodes``), and so does every other
    policy (cheap), so the planner is compared in pairs (common random numbers) on its own set."""
    chunk, seed = args.planner_chunk, args.eval_seed + PLANNER_SEED_OFFSET
    t = time.perf_counter()
    first = evaluate(world, built["planner"], gamma, episodes=chunk, seed=seed, batch_size=chunk)
    t1 = time.perf_counter() - t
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
    t = time.perf_counter()
    bound = upper_bound(world, gamma, args.full_max_users)
    bound_seconds = time.perf_counter() - t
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
    return r if r.get("draw") == d and r.get("settings") == settings_key(args) else None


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
    lines = ["| draw | topology | N | gamma | travel | hot / sticky / fast | upper bound | best of planner + "
             "baselines | DQN | DQN / best ± 95% CI | DQN / bound | decisions trained |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        d = r["draw"]
        kinds = "/".join(str(d["kinds"].count(k.name)) for k in world_draws.MIXTURE)
        travel = f"n = {d['travel_slots']}" if "travel_slots" in d else f"1..4 (graph seed {d['graph_seed']})"
        best, dqn = r["policies"][r["best"]], r["policies"].get("dqn", {})
        ub = f"{r['bound']['upper_bound']:.3f}" if r["bound"] else "n/a"
        dqn_ret = f"{dqn['mean_return']:.3f} ± {dqn['ci95']:.3f}" if "mean_return" in dqn else dqn.get("detail", "")
        lines.append(f"| {d['id']} | {d['topology']} | {d['n_users']} | {d['gamma']} | {travel} | {kinds} | {ub} | "
                     f"{r['best']} {best['mean_return']:.3f} ± {best['ci95']:.3f} | {dqn_ret} | "
                     f"{_pct(r.get('dqn_fraction_of_best'), r.get('dqn_fraction_of_best_ci95'))} | "
                     f"{_pct(dqn.get('fraction_of_bound'))} | {r['train']['frames']:,} |")
    notes = sorted({n for r in results for n in r["notes"]})
    return "\n".join(lines) + "\n" + "".join(f"\n- {n}" for n in notes) + ("\n" if notes else "")


def _one_thread() -> None:
    """One torch thread per process, as training uses (``DQNConfig.torch_threads``): on shared cores torch's
    default thread pool made a DQN decision step at N = 128 about 40x slower here (256 evaluation episodes
    of draw 13: 248 s with the default 2 threads, 6 s with one)."""
    import torch

    torch.set_num_threads(1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=world_draws.DESIGN_SIZE, help="the first DRAWS draws of the design")
    ap.add_argument("--only", default=None, help="comma-separated draw ids (of the first --draws) to run")
    ap.add_argument("--minutes", type=float, default=10.0, help="training wall-clock per draw")
    ap.add_argument("--episodes", type=int, default=4000, help="evaluation episodes per policy (common random numbers)")
    ap.add_argument("--search-episodes", type=int, default=2000, help="episodes per k_th candidate of threshold")
    ap.add_argument("--seed", type=int, default=world_draws.STUDY_SEED, help="seed of the world draws")
    ap.add_argument("--planner-seconds", type=float, default=120.0,
                    help="planner: evaluation time budget per world (its episode set, see planner_set)")
    ap.add_argument("--planner-chunk", type=int, default=16, help="planner: episodes per chunk")
    ap.add_argument("--planner-max-episodes", type=int, default=1024, help="planner: at most this many episodes")
    ap.add_argument("--eval-seed", type=int, default=0, help="seed of the evaluation episodes")
    ap.add_argument("--full-max-users", type=int, default=12, help="bound: fully observed MDP up to this many users")
    ap.add_argument("--out", default="logs/many_users", help="results and training runs (OUT/runs/)")
    ap.add_argument("--write-docs", action="store_true", help="write the table into docs/RESULTS.md (the full study)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.add_argument("--workers", type=int, default=1, help="worlds run side by side (one process and core each)")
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
    ds = world_draws.draws(args.draws, args.seed)
    if args.only:
        ids = {int(v) for v in args.only.split(",")}
        bad = sorted(ids - {d["id"] for d in ds})
        if bad:
            ap.error(f"--only: no draw(s) {bad} among the first {args.draws}")
        ds = [d for d in ds if d["id"] in ids]
    t0 = time.perf_counter()
    done = {d["id"]: r for d in ds if (r := finished(d, args, out)) is not None}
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
    body = tables(results, out)
    cmd = "python train/many_users.py " + " ".join(sys.argv[1:])
    md = (f"Made by `{cmd}` (draw seed {args.seed}, evaluation seed {args.eval_seed}, {args.episodes:,} episodes "
          f"per policy, {args.minutes:g} minutes of training per world, default learner settings).\n\n" + body)
    (out / "results.md").write_text(md)
    if args.write_docs:
        from cw_marl.viz.results_doc import write_section

        write_section(ROOT / "docs" / "RESULTS.md", "many_users",
                      "## Many users: untuned large worlds (issue 14)\n\n" + md)
    print(md)
    print(f"{len(results)} world(s) in {time.perf_counter() - t0:.0f} s; files in {out}/")


if __name__ == "__main__":
    main()
