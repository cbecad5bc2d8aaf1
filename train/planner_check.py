"""Is the planner a real reference? Its return against the exact optimum on every small world (issue 31).

Worlds: the untuned draws of ``train/generalization.py`` (N <= 5, rings and lines, heterogeneous users,
travel 1-3, gamma 0.9) and the comparison rings of docs/RESULTS.md (N = 3, 4, 5, travel 2, gamma 0.9,
``p = 0.2, q = 0.8`` and the hot/cold pattern ``p = 0.3, 0.05``, ``q = 0.9, 0.6`` repeated). Per world: the
exact optimum (value iteration, :func:`cw_marl.registry.optimal_policy`), the planner (``--policy``,
default ``planner``) on the same episodes (common random numbers), their ratio with a paired 95% CI, and the
planner's single-environment decision latency (its detail string).

Writes ``OUT/results.json`` and ``OUT/results.md``; ``--write-docs`` puts the table into docs/RESULTS.md
(section ``planner_check``).

    python train/planner_check.py --episodes 1000 --write-docs
    python train/planner_check.py --only g0,c4_homogeneous --episodes 100 --out logs/planner_check_smoke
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

from cw_marl import registry  # noqa: E402
from cw_marl.evaluate import evaluate, paired_ratio  # noqa: E402
from cw_marl.model import make_world  # noqa: E402

GAMMA = 0.9
#: the exact solver's state budget: the largest generalization draw needs 3.4e7 belief states
STATE_BUDGET = 4e7


def worlds(seed: int = 2026, n_draws: int = 12) -> dict:
    """Name -> world: the generalization draws ``g<i>`` and the comparison rings ``c<N>_<pattern>``."""
    from generalization import draws

    out = {}
    for d in draws(n_draws, seed):
        out[f"g{d['id']}"] = make_world(d["topology"], d["n_users"], d["travel_slots"], d["p"], d["q"])
    for n in (3, 4, 5):
        out[f"c{n}_homogeneous"] = make_world("ring", n, 2, 0.2, 0.8)
        out[f"c{n}_hotcold"] = make_world("ring", n, 2, [(0.3, 0.05)[i % 2] for i in range(n)],
                                          [(0.9, 0.6)[i % 2] for i in range(n)])
    return out


def check(name: str, world, args: argparse.Namespace) -> dict:
    t = time.perf_counter()
    settings = registry.PolicySettings(episodes=args.episodes, seed=args.seed, search_episodes=args.search_episodes,
                                       progress=False).validated()
    optimal, sol = registry.optimal_policy(world, GAMMA, state_budget=STATE_BUDGET)
    policy, detail = registry.make_policy(args.policy, world, GAMMA, settings)
    ev = evaluate(world, policy, GAMMA, episodes=args.episodes, seed=args.seed)
    opt = evaluate(world, optimal, GAMMA, episodes=args.episodes, seed=args.seed)
    ratio, ci = paired_ratio(ev, opt)
    return {"world": name, "n_users": world.n_users, "topology": world.topology.name,
            "travel": sorted({int(n) for _, _, n in world.topology.edges}), "optimum_exact": sol.value_stationary(),
            "optimal_mean": opt.mean_return, "policy": args.policy, "mean": ev.mean_return, "ci95": ev.ci95,
            "ratio": ratio, "ratio_ci95": float(ci), "detail": detail, "seconds": time.perf_counter() - t}


def report(rows: list[dict], cmd: str, episodes: int) -> str:
    worst = min(rows, key=lambda r: r["ratio"])
    lines = [f"Made by `{cmd}` (gamma {GAMMA}, {episodes:,} episodes per world, common random numbers with the "
             f"optimal policy): the planner at **{100 * worst['ratio']:.2f}% ± {100 * worst['ratio_ci95']:.2f}** of "
             f"the optimum on its worst world ({worst['world']}), {sum(r['ratio'] >= 0.97 for r in rows)} of "
             f"{len(rows)} worlds at 97% or above.", "",
             "| world | N | travel | optimum (exact) | planner | planner / optimum ± 95% CI | detail |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        travel = ",".join(map(str, r["travel"]))
        lines.append(f"| {r['world']} | {r['n_users']} | {travel} | {r['optimum_exact']:.4f} | "
                     f"{r['mean']:.4f} ± {r['ci95']:.4f} | {100 * r['ratio']:.2f}% ± {100 * r['ratio_ci95']:.2f} | "
                     f"{r['detail']} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=None, help="comma-separated world names (g0..g11, c3_homogeneous, ...)")
    ap.add_argument("--policy", default="planner", help="the policy checked (a registry name)")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--search-episodes", type=int, default=2000, help="the planner's base search")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="logs/planner_check")
    ap.add_argument("--write-docs", action="store_true")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    if args.episodes < 2:
        ap.error("--episodes must be >= 2")
    if args.policy not in registry.REGISTRY:
        ap.error(f"--policy must be one of {', '.join(registry.REGISTRY)}, got {args.policy!r}")
    ws = worlds()
    if args.only:
        names = args.only.split(",")
        bad = [n for n in names if n not in ws]
        if bad:
            ap.error(f"--only: unknown world(s) {bad}; known: {', '.join(ws)}")
        ws = {n: ws[n] for n in names}
    out = ROOT / args.out
    out.mkdir(parents=True, exist_ok=True)
    from tqdm import tqdm

    rows = []
    for name, world in tqdm(ws.items(), desc="planner check", unit="world", disable=args.quiet or None):
        rows.append(check(name, world, args))
        (out / "results.json").write_text(json.dumps(rows, indent=2))
    cmd = "python train/planner_check.py " + " ".join(sys.argv[1:])
    md = report(rows, cmd, args.episodes)
    (out / "results.md").write_text(md)
    if args.write_docs:
        from cw_marl.viz.results_doc import write_section

        write_section(ROOT / "docs" / "RESULTS.md", "planner_check",
                      "## Is the planner a real reference? (issue 31)\n\n" + md)
    print(md)


if __name__ == "__main__":
    main()
