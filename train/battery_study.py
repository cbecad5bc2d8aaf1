"""A UAV with a battery: how near the exact optimum are the DQN and the safe baselines? (issue 33)

Worlds: rings and lines of 3 and 4 users, heterogeneous users drawn with ``--seed`` (p in [0.05, 0.35],
q - p in [0.25, 0.6]: correlations up to 0.6 keep the exact solver's memory cap small), the charging base
at user 0 (the start), a recharge of ``--recharge-slots`` slots, and batteries of 2, 4 and 10 times the
longest trip to the base (``--multiples``). Per world: the exact battery optimum
(:func:`cw_marl.solvers.battery.solve_battery` at the registry's cap rule), the recurrent DQN trained with
the default settings for ``--minutes`` CPU minutes into ``OUT/runs/`` (never into models/), and every
baseline of ``cw-marl compare``'s default table inside the return-to-base rule
(:class:`cw_marl.policies.battery.ReturnToBase`), all on the same episodes (common random numbers) with
the paired 95% CI of each fraction of the optimum.

Writes ``OUT/<world>.json`` per finished world (a rerun with the same settings skips it: resumable),
``OUT/results.md`` and the figure ``OUT/battery_study.png`` (each policy's fraction of the optimum against
the battery); ``--write-docs`` puts the summary and the figure into ``--doc`` (section ``battery_study``) and
the table into docs/notes/results_detail.md (section ``battery_study_detail``).

    python train/battery_study.py --minutes 10 --workers 2                        # the study: 12 worlds
    python train/battery_study.py --only ring3-b2 --minutes 0.5 --out logs/battery_smoke   # a smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cw_marl import registry  # noqa: E402
from cw_marl.evaluate import evaluate, paired_ratio  # noqa: E402
from cw_marl.model.config import make_world  # noqa: E402
from cw_marl.model.topology import shortest_travel  # noqa: E402
from cw_marl.viz.results_doc import add_doc_arguments, doc_path, write_section, write_study_doc  # noqa: E402

#: the baselines: compare's default table less the policies that need a solver, a table or a checkpoint
BASELINES = tuple(n for n in registry.compare_defaults() if n not in ("optimal", "tabular_q", "dqn"))
LAYOUTS = (("ring", 3), ("ring", 4), ("line", 3), ("line", 4))
#: where --write-docs puts the table of every world and policy (the doc keeps the summary and the figure)
DETAIL_DOC = "notes/results_detail.md"
DETAIL_TITLE = "A battery: every world and policy (issue 33)"
DETAIL_ANCHOR = "a-battery-every-world-and-policy-issue-33"
TRAVEL_SLOTS = 2


def study_worlds(args: argparse.Namespace) -> dict[str, dict]:
    """``name -> make_world keywords`` of every world of the study (``ring3-b2``: ring of 3, battery twice the
    longest trip to the base)."""
    rng = np.random.default_rng(args.seed)
    out = {}
    for topology, N in LAYOUTS:
        p = rng.uniform(0.05, 0.35, N)
        q = p + rng.uniform(0.25, 0.6, N)
        q = np.minimum(q, 0.95)
        travel = make_world(topology, n_users=N, travel_slots=TRAVEL_SLOTS).topology.travel
        trip = int(shortest_travel(travel)[:, 0].max())  # the longest trip to the base, user 0
        for m in args.multiples:
            out[f"{topology}{N}-b{m}"] = dict(topology=topology, n_users=N, travel_slots=TRAVEL_SLOTS,
                                              p=[round(float(v), 3) for v in p], q=[round(float(v), 3) for v in q],
                                              battery_slots=m * trip, recharge_slots=args.recharge_slots)
    return out


def settings_key(args: argparse.Namespace) -> dict:
    return {"minutes": args.minutes, "episodes": args.episodes, "gamma": args.gamma, "eval_seed": args.eval_seed,
            "search_episodes": args.search_episodes}


def run_world(name: str, kw: dict, args: argparse.Namespace, out: Path) -> dict:
    """Solve, train and evaluate one world; writes ``OUT/<name>.json``."""
    import torch

    from cw_marl.learners.dqn import DQNConfig
    from cw_marl.learners.dqn_train import train
    from cw_marl.policies.base import PolicySettings

    torch.set_num_threads(1)
    world = make_world(**kw)
    t0 = time.perf_counter()
    optimal, sol = registry.battery_optimal_policy(world, args.gamma)
    solve_seconds = time.perf_counter() - t0
    res = train(world, DQNConfig(gamma=args.gamma).for_world(world), name, logs_dir=out, minutes=args.minutes,
                progress=False, reference=False, clock="cpu")
    from cw_marl import checkpoints

    dqn = checkpoints.load(res.model_path).batched
    settings = PolicySettings(episodes=args.episodes, seed=args.eval_seed, search_episodes=args.search_episodes,
                              progress=False)
    evals = {"optimal": evaluate(world, optimal, args.gamma, episodes=args.episodes, seed=args.eval_seed),
             "dqn": evaluate(world, dqn, args.gamma, episodes=args.episodes, seed=args.eval_seed)}
    details = {"optimal": f"K={sol.memory_cap}", "dqn": str(res.model_path)}
    for base in BASELINES:
        policy, details[base] = registry.make_policy(base, world, args.gamma, settings)
        evals[base] = evaluate(world, policy, args.gamma, episodes=args.episodes, seed=args.eval_seed)
    rows = {}
    for pol, ev in evals.items():
        ratio, ci = paired_ratio(ev, evals["optimal"])
        rows[pol] = {"mean_return": ev.mean_return, "ci95": ev.ci95, "fraction_of_optimal": ratio,
                     "fraction_ci95": float(ci), "detail": details[pol]}
    result = {"world": name, "env": world.env_kwargs(), "settings": settings_key(args),
              "optimal_value_exact": sol.value_stationary(), "solve_seconds": solve_seconds,
              "train": {"frames": res.frames, "cpu_seconds": res.cpu_seconds, "run_dir": str(res.run_dir)},
              "policies": rows}
    (out / f"{name}.json").write_text(json.dumps(result, indent=2))
    return result


def finished(name: str, args: argparse.Namespace, out: Path) -> dict | None:
    path = out / f"{name}.json"
    if not path.exists():
        return None
    r = json.loads(path.read_text())
    return r if r.get("settings") == settings_key(args) else None


def table(results: list[dict]) -> str:
    """One row per world: the optimum, then every policy's fraction of it (± paired 95% CI)."""
    names = ["dqn", *BASELINES]
    lines = ["| world | B | optimum | " + " | ".join(names) + " |", "|---|---|---|" + "---|" * len(names)]
    for r in results:
        pols = r["policies"]
        cells = [f"{100 * pols[n]['fraction_of_optimal']:.2f}% ± {100 * pols[n]['fraction_ci95']:.2f}" for n in names]
        cells[0] = f"**{cells[0]}**"
        name = r["world"].split("-")[0]
        lines.append(f"| {name} | {r['env']['battery_slots']} | {r['optimal_value_exact']:.4f} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def summary(results: list[dict], args: argparse.Namespace) -> str:
    dqn = [r["policies"]["dqn"]["fraction_of_optimal"] for r in results]
    worst = min(results, key=lambda r: r["policies"]["dqn"]["fraction_of_optimal"])
    best = [max(r["policies"][b]["fraction_of_optimal"] for b in BASELINES) for r in results]
    above = sum(r["policies"]["dqn"]["fraction_of_optimal"] > b for r, b in zip(results, best, strict=True))
    return (f"The DQN reaches {100 * min(dqn):.2f}-{100 * max(dqn):.2f}% of the exact battery optimum on "
            f"{len(results)} worlds (worst: {worst['world']}); {sum(v >= 0.98 for v in dqn)} of {len(results)} are at "
            f"or above 98%. The best safe baseline of each world reaches {100 * min(best):.2f}-{100 * max(best):.2f}%, "
            f"below the DQN on {above} of {len(results)}.\n")


def figure(results: list[dict], path: Path) -> Path:
    import matplotlib.pyplot as plt

    names = ["dqn", *BASELINES]
    groups = sorted({r["world"].split("-")[0] for r in results})
    fig, axes = plt.subplots(1, len(groups), figsize=(4.2 * len(groups), 3.8), squeeze=False, sharey=True)
    for ax, g in zip(axes[0], groups, strict=True):
        mine = sorted((r for r in results if r["world"].startswith(g + "-")), key=lambda r: r["env"]["battery_slots"])
        B = [r["env"]["battery_slots"] for r in mine]
        for n in names:
            y = [r["policies"][n]["fraction_of_optimal"] for r in mine]
            e = [r["policies"][n]["fraction_ci95"] for r in mine]
            ax.errorbar(B, y, yerr=e, marker="o", ms=4, capsize=2, label=n, lw=2.2 if n == "dqn" else 1.0)
        ax.axhline(0.98, color="k", ls=":", lw=0.8)
        ax.set_title(g)
        ax.set_xlabel("battery B (slots)")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("fraction of the exact optimum")
    axes[0, -1].legend(fontsize=7)
    fig.suptitle(f"battery worlds (recharge {results[0]['env']['recharge_slots']} slots): policies against the optimum")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="training CPU minutes per world")
    ap.add_argument("--episodes", type=int, default=4000)
    ap.add_argument("--search-episodes", type=int, default=2000)
    ap.add_argument("--gamma", type=float, default=0.95)
    ap.add_argument("--seed", type=int, default=33, help="the users' draw")
    ap.add_argument("--eval-seed", type=int, default=0)
    ap.add_argument("--recharge-slots", type=int, default=5)
    ap.add_argument("--multiples", default="2,4,10", help="batteries as multiples of the longest trip to the base")
    ap.add_argument("--only", default=None, help="comma-separated world names (e.g. ring3-b2,line4-b10)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", default="logs/battery_study")
    add_doc_arguments(ap, "battery_study", "A battery: the DQN and the safe baselines against the exact optimum "
                      "(issue 33)")
    args = ap.parse_args()
    try:
        doc_path(args)
        args.multiples = [int(m) for m in args.multiples.split(",")]
        if min(args.multiples) < 2:
            raise ValueError("--multiples must be integers >= 2 (the battery must hold the round trip)")
    except ValueError as exc:
        ap.error(str(exc))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    worlds = study_worlds(args)
    if args.only:
        wanted = args.only.split(",")
        unknown = [w for w in wanted if w not in worlds]
        if unknown:
            ap.error(f"--only: unknown world(s) {unknown}; known: {', '.join(worlds)}")
        worlds = {k: worlds[k] for k in wanted}
    done = {k: r for k in worlds if (r := finished(k, args, out)) is not None}
    todo = [k for k in worlds if k not in done]
    from tqdm import tqdm

    bar = tqdm(total=len(worlds), initial=len(done), desc="battery study", unit="world", disable=None)
    if args.workers > 1 and len(todo) > 1:
        with ProcessPoolExecutor(args.workers) as pool:
            futures = {pool.submit(run_world, k, worlds[k], args, out): k for k in todo}
            for f in futures:
                done[futures[f]] = f.result()
                bar.update()
    else:
        for k in todo:
            done[k] = run_world(k, worlds[k], args, out)
            bar.update()
    bar.close()
    results = [done[k] for k in worlds]
    fig = figure(results, out / "battery_study.png")
    command = "python train/battery_study.py " + " ".join(sys.argv[1:])

    made = (f"Made by `{command}` (gamma {args.gamma}, recharge {args.recharge_slots} slots, {args.episodes:,} "
            f"episodes per policy on common random numbers, {args.minutes:g} training CPU-minutes per world, default "
            "learner settings; baselines inside the return-to-base rule).\n")

    def page(figure_link: str, table_link: str | None = None) -> str:
        shown = table(results) if table_link is None else f"Every world and policy: {table_link}.\n"
        return (summary(results, args) + "\n" + shown + "\n" + made + "\n"
                + f"![each policy's fraction of the battery optimum against the battery]({figure_link})\n")

    (out / "results.md").write_text(page(fig.name))
    print(page(str(fig)))
    if args.write_docs:  # the doc gets the summary and the figure, the notes page the table
        doc = doc_path(args)
        docs_fig = ROOT / "docs" / "figures" / fig.name
        docs_fig.write_bytes(fig.read_bytes())
        detail = ROOT / "docs" / DETAIL_DOC
        link = f"[{os.path.relpath(detail, doc.parent)}]({os.path.relpath(detail, doc.parent)}#{DETAIL_ANCHOR})"
        path = write_study_doc(args, page(os.path.relpath(docs_fig, doc.parent), link))
        write_section(detail, "battery_study_detail", f"## {DETAIL_TITLE}\n\n" + table(results) + "\n" + made)
        print(f"wrote section {args.section} of {path}, its table into {detail} and {docs_fig}")


if __name__ == "__main__":
    main()
