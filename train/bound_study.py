"""How tight is each upper bound at large N? Every bound against the baselines' measured returns (issue 31).

For each world of the many-users study (:mod:`cw_marl.model.draws`: ``--only`` ids, default the N = 128
ring, line and geometric draws 12-14 and the complete graphs 100-102), computes every bound of
``cw-marl bound`` (:func:`cw_marl.bounds.api.upper_bounds`, each with its seconds) and evaluates every
baseline of ``train/many_users.py`` on the same episodes (common random numbers). Per world and bound: the
slack ``(bound - best baseline) / bound``, and the check that no policy's return is above any bound beyond
its CI (a bound below a measured return would be invalid). The baselines' best is a lower bound on the
optimum, so the slack is an upper bound on how far the optimum can be from the bound; the DQN's and the
planner's returns come from ``train/many_users.py``, which reports them against the same bounds.

Writes ``OUT/draw<i>.json`` per world (resumable: a finished world is skipped when its settings match),
``OUT/results.json`` and ``OUT/results.md``; ``--write-docs`` puts the table into
docs/notes/results_detail.md (section ``bound_study``; docs/RESULTS.md holds the headline).

    python train/bound_study.py --workers 2 --write-docs          # draws 12-14 and 100-102
    python train/bound_study.py --only 3,100 --episodes 500 --out logs/bound_study_smoke
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "train"))

from many_users import BASELINES  # noqa: E402  (the same baselines as the many-users study)

from cw_marl import registry  # noqa: E402
from cw_marl.model import draws as world_draws  # noqa: E402

DEFAULT_ONLY = "12,13,14,100,101,102"


def settings_key(args: argparse.Namespace) -> dict:
    return {"episodes": args.episodes, "search_episodes": args.search_episodes, "eval_seed": args.eval_seed,
            "window": args.window, "memory": args.memory}


def run_world(d: dict, args: argparse.Namespace, out: Path) -> dict:
    from cw_marl.bounds.api import upper_bounds

    world = world_draws.world(d)
    gamma = d["gamma"]
    t = time.perf_counter()
    b = upper_bounds(world, gamma, window=args.window, memory=args.memory)
    bound_seconds = time.perf_counter() - t
    settings = registry.PolicySettings(episodes=args.episodes, seed=args.eval_seed,
                                       search_episodes=args.search_episodes, progress=False).validated()
    policies = {}
    for name in BASELINES:
        ev, detail = registry.run_policy(name, world, gamma, settings)
        if ev is not None:
            policies[name] = {"mean_return": ev.mean_return, "ci95": ev.ci95, "detail": detail}
    best = max(policies, key=lambda n: policies[n]["mean_return"])
    top = policies[best]["mean_return"]
    slack = {k: (v - top) / v for k, v in b["bounds"].items()}
    above = [f"{n} {p['mean_return']:.4f} > {k} {v:.4f}" for n, p in policies.items() for k, v in b["bounds"].items()
             if p["mean_return"] - p["ci95"] > v]
    seconds = {k: v["seconds"] for k, v in b["details"].items() if isinstance(v, dict)}
    result = {"draw": d, "settings": settings_key(args), "gamma": gamma, "bounds": b["bounds"],
              "upper_bound": b["upper_bound"], "tightest": b["best"], "bound_seconds": seconds,
              "all_bounds_seconds": bound_seconds, "details": b["details"], "policies": policies, "best": best,
              "slack": slack, "policies_above_a_bound": above}
    (out / f"draw{d['id']}.json").write_text(json.dumps(result, indent=2, default=float))
    return result


def finished(d: dict, args: argparse.Namespace, out: Path) -> dict | None:
    path = out / f"draw{d['id']}.json"
    if not path.is_file():
        return None
    r = json.loads(path.read_text())
    return r if r.get("draw") == d and r.get("settings") == settings_key(args) else None


def report(results: list[dict], cmd: str) -> str:
    names = ["whittle", "whittle_travel", "coupled"]
    head = ("| draw | topology | N | gamma | best baseline | " + " | ".join(f"{n} (slack)" for n in names)
            + " | coupled seconds | returns above a bound |")
    lines = [f"Made by `{cmd}` (draw seed {world_draws.STUDY_SEED}; every baseline of `train/many_users.py` on "
             f"the same {results[0]['settings']['episodes']:,} episodes; slack = (bound - best baseline) / bound, "
             "an upper bound on the optimum's distance from the bound).", "", head,
             "|" + "---|" * (head.count("|") - 1)]
    for r in results:
        d = r["draw"]
        cells = []
        for n in names:
            v = r["bounds"].get(n)
            cells.append("n/a" if v is None else f"{v:.3f} ({100 * r['slack'][n]:.2f}%)")
        sec = r["bound_seconds"].get("coupled")
        best = r["policies"][r["best"]]
        lines.append(f"| {d['id']} | {d['topology']} | {d['n_users']} | {d['gamma']} | {r['best']} "
                     f"{best['mean_return']:.3f} ± {best['ci95']:.3f} | " + " | ".join(cells)
                     + f" | {'n/a' if sec is None else f'{sec:.0f}'} | {len(r['policies_above_a_bound'])} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=DEFAULT_ONLY, help="comma-separated draw ids (design 0-14, complete 100-102)")
    ap.add_argument("--episodes", type=int, default=4000, help="evaluation episodes per baseline")
    ap.add_argument("--search-episodes", type=int, default=2000, help="episodes per k_th candidate of threshold")
    ap.add_argument("--eval-seed", type=int, default=0)
    ap.add_argument("--window", type=int, default=None, help="coupled bound's window (default: its own)")
    ap.add_argument("--memory", type=int, default=None, help="coupled bound's memory cap (default: its own)")
    ap.add_argument("--workers", type=int, default=1, help="worlds run side by side (one process each)")
    ap.add_argument("--out", default="logs/bound_study")
    ap.add_argument("--write-docs", action="store_true", help="write the table into docs/notes/results_detail.md")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    if args.workers < 1 or args.episodes < 2:
        ap.error("--workers must be >= 1 and --episodes >= 2")
    try:
        ids = [int(v) for v in args.only.split(",")]
        ds = [world_draws.draw(i) for i in ids]
    except ValueError as exc:
        ap.error(f"--only: {exc}")
    out = ROOT / args.out
    out.mkdir(parents=True, exist_ok=True)
    from tqdm import tqdm

    done = {d["id"]: r for d in ds if (r := finished(d, args, out)) is not None}
    todo = [d for d in ds if d["id"] not in done]
    with tqdm(total=len(ds), initial=len(done), desc="bound study", unit="world", disable=args.quiet or None) as bar:
        if args.workers == 1:
            for d in todo:
                bar.set_postfix(draw=d["id"])
                done[d["id"]] = run_world(d, args, out)
                bar.update()
        else:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
                jobs = {pool.submit(run_world, d, args, out): d["id"] for d in todo}
                for job in as_completed(jobs):
                    done[jobs[job]] = job.result()
                    bar.update()
    results = [done[d["id"]] for d in ds]
    (out / "results.json").write_text(json.dumps(results, indent=2, default=float))
    cmd = "python train/bound_study.py " + " ".join(sys.argv[1:])
    md = report(results, cmd)
    (out / "results.md").write_text(md)
    if args.write_docs:
        from cw_marl.viz.results_doc import write_section

        write_section(ROOT / "docs" / "notes" / "results_detail.md", "bound_study",
                      "## How tight are the bounds at N = 128? (issue 31)\n\n" + md)
    print(md)


if __name__ == "__main__":
    main()
