"""Is the planner a real reference? Its return against the exact optimum on every small world (issue 31).

Worlds: the untuned draws of ``train/generalization.py`` (N <= 5, rings and lines, heterogeneous users,
travel 1-3, gamma 0.9) and the comparison rings of docs/RESULTS.md (N = 3, 4, 5, travel 2, gamma 0.9,
``p = 0.2, q = 0.8`` and the hot/cold pattern ``p = 0.3, 0.05``, ``q = 0.9, 0.6`` repeated). Per world: the
exact optimum (value iteration, :func:`cw_marl.registry.optimal_policy`), the planner (``--policy``,
default ``planner``) on the same episodes (common random numbers), their ratio with a paired 95% CI, and the
planner's single-environment decision latency (its detail string).

Writes ``OUT/results.json`` and ``OUT/results.md``; ``--write-docs`` puts the table into
docs/notes/results_detail.md (section ``planner_check_<policy>``; docs/RESULTS.md holds the headline).
``--policy planner_dqn --versus dqn``: the planner over this world's DQN checkpoint (worlds without one are
skipped), paired with the DQN itself: where one-step improvement on the learner helps.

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
    try:
        policy, detail = registry.make_policy(args.policy, world, GAMMA, settings)
        versus = None if args.versus is None else registry.make_policy(args.versus, world, GAMMA, settings)[0]
    except registry.PolicyUnavailableError as exc:
        return {"world": name, "skipped": str(exc)}
    from generalization import STATE_BUDGET  # the budget that solves every generalization draw

    optimal, sol = registry.optimal_policy(world, GAMMA, state_budget=STATE_BUDGET)
    ev = evaluate(world, policy, GAMMA, episodes=args.episodes, seed=args.seed)
    opt = evaluate(world, optimal, GAMMA, episodes=args.episodes, seed=args.seed)
    ratio, ci = paired_ratio(ev, opt)
    row = {"world": name, "n_users": world.n_users, "topology": world.topology.name,
           "travel": sorted({int(n) for _, _, n in world.topology.edges}), "optimum_exact": sol.value_stationary(),
           "optimal_mean": opt.mean_return, "policy": args.policy, "mean": ev.mean_return, "ci95": ev.ci95,
           "ratio": ratio, "ratio_ci95": float(ci), "detail": detail}
    if versus is not None:
        vs = evaluate(world, versus, GAMMA, episodes=args.episodes, seed=args.seed)
        row["versus"], row["versus_mean"], row["versus_ci95"] = args.versus, vs.mean_return, vs.ci95
        row["ratio_to_versus"], ci = paired_ratio(ev, vs)
        row["ratio_to_versus_ci95"] = float(ci)
    row["seconds"] = time.perf_counter() - t
    return row


def report(rows: list[dict], cmd: str, episodes: int) -> str:
    done = [r for r in rows if "ratio" in r]
    skipped = [f"{r['world']} ({r['skipped']})" for r in rows if "skipped" in r]
    worst = min(done, key=lambda r: r["ratio"])
    pol = worst["policy"]
    vs = worst.get("versus")
    lines = [f"Made by `{cmd}` (gamma {GAMMA}, {episodes:,} episodes per world, common random numbers with the "
             f"optimal policy): `{pol}` at **{100 * worst['ratio']:.2f}% ± {100 * worst['ratio_ci95']:.2f}** of "
             f"the optimum on its worst world ({worst['world']}), {sum(r['ratio'] >= 0.97 for r in done)} of "
             f"{len(done)} worlds at 97% or above."
             + (f" Against `{vs}`: above it beyond the CI on "
                f"{sum(r['ratio_to_versus'] - 1 > r['ratio_to_versus_ci95'] for r in done)} of {len(done)} worlds."
                if vs else "")
             + (f" Skipped: {'; '.join(skipped)}." if skipped else ""), "",
             f"| world | N | travel | optimum (exact) | {pol} | {pol} / optimum ± 95% CI |"
             + (f" {pol} / {vs} ± 95% CI |" if vs else "") + " detail |",
             "|---|---|---|---|---|---|" + ("---|" if vs else "") + "---|"]
    for r in done:
        travel = ",".join(map(str, r["travel"]))
        against = (f" {100 * r['ratio_to_versus']:.2f}% ± {100 * r['ratio_to_versus_ci95']:.2f} |" if vs else "")
        lines.append(f"| {r['world']} | {r['n_users']} | {travel} | {r['optimum_exact']:.4f} | "
                     f"{r['mean']:.4f} ± {r['ci95']:.4f} | {100 * r['ratio']:.2f}% ± {100 * r['ratio_ci95']:.2f} |"
                     f"{against} {r['detail']} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=None, help="comma-separated world names (g0..g11, c3_homogeneous, ...)")
    ap.add_argument("--policy", default="planner", help="the policy checked (a registry name)")
    ap.add_argument("--versus", default=None, help="also pair it with this policy (e.g. dqn for planner_dqn)")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--search-episodes", type=int, default=2000, help="the planner's base search")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="logs/planner_check")
    ap.add_argument("--write-docs", action="store_true")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--report-only", action="store_true", help="re-render OUT/results.json, evaluate nothing")
    args = ap.parse_args()
    if args.episodes < 2:
        ap.error("--episodes must be >= 2")
    for flag, name in (("--policy", args.policy), ("--versus", args.versus)):
        if name is not None and name not in registry.REGISTRY:
            ap.error(f"{flag} must be one of {', '.join(registry.REGISTRY)}, got {name!r}")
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

    if args.report_only:
        if not (out / "results.json").is_file():
            ap.error(f"--report-only: no {out / 'results.json'}")
        rows = [r for r in json.loads((out / "results.json").read_text()) if r["world"] in ws]
    else:
        rows = []
        for name, world in tqdm(ws.items(), desc="planner check", unit="world", disable=args.quiet or None):
            rows.append(check(name, world, args))
            (out / "results.json").write_text(json.dumps(rows, indent=2))
    cmd = "python train/planner_check.py " + " ".join(a for a in sys.argv[1:] if a != "--report-only")
    md = report(rows, cmd, args.episodes)
    (out / "results.md").write_text(md)
    if args.write_docs:
        from cw_marl.viz.results_doc import write_section

        write_section(ROOT / "docs" / "notes" / "results_detail.md", f"planner_check_{args.policy}",
                      "## Is the planner a real reference? (issue 31)\n\n" + md)
    print(md)


if __name__ == "__main__":
    main()
