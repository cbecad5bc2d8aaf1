"""Do the default learner settings work on configurations nobody tuned them for?

Draws random rings and lines (N <= 5, heterogeneous users, travel slots 1-3), trains each with only
environment flags and a wall-clock budget (`cw-marl train ... --minutes M`), evaluates the result against
the exact optimum on common random numbers (`cw-marl evaluate --vs-optimal`) and writes the table into
docs/RESULTS.md. Two runs at a time (one per core).

    python train/generalization.py --draws 12 --minutes 10
    python train/generalization.py --draws 12 --minutes 10 --evaluate-only   # evaluate the drawK.pt trained

``--state-budget`` is the exact solver's (``cw-marl evaluate --vs-optimal --state-budget``): 4e7 belief states
by default, so draw 6 (a line of 5 users whose memory cap is 22 at cap error 3e-3: 34,188,010 states) is
solved rather than skipped; it holds in memory here.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cw_marl.viz.results_doc import write_section  # noqa: E402

#: the exact solver's belief-state budget (module docstring: the largest draw needs 3.4e7)
STATE_BUDGET = 4e7


def draws(n: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        N = int(rng.integers(3, 6))
        p = rng.uniform(0.03, 0.35, N).round(3)
        q = np.maximum(p + 0.2, rng.uniform(0.55, 0.96, N)).round(3)
        out.append({"id": i, "topology": "ring" if i % 3 else "line", "n_users": N,
                    "travel_slots": int(rng.integers(1, 4)), "p": p.tolist(), "q": q.tolist()})
    return out


def run_one(d: dict, minutes: float, out_dir: Path, episodes: int, state_budget: float = STATE_BUDGET,
            evaluate_only: bool = False) -> dict:
    cli = [sys.executable, "-m", "cw_marl.cli"]
    flags = ["--topology", d["topology"], "--n-users", str(d["n_users"]), "--travel-slots", str(d["travel_slots"]),
             "--p", ",".join(map(str, d["p"])), "--q", ",".join(map(str, d["q"])), "--gamma", "0.9"]
    model = out_dir / f"draw{d['id']}.pt"
    # --force: the study replaces its own drawK.pt of an earlier run; --no-optimum: evaluate --vs-optimal solves
    run = f"generalization_draw{d['id']}"
    if evaluate_only:  # the model an earlier run of this command trained, and what its run recorded
        from cw_marl.learners.runs import find_run, read_run

        trained = read_run(find_run(run, ROOT / "logs"))
        if not model.is_file():
            return {**d, "error": f"--evaluate-only: no {model}"}
    else:
        train = subprocess.run(cli + ["train", *flags, "--minutes", str(minutes), "--out", str(model), "--force",
                                      "--no-optimum", "--run", run, "--json"], cwd=ROOT, capture_output=True, text=True)
        if train.returncode != 0:
            return {**d, "error": train.stderr.strip().splitlines()[-1]}
        trained = json.loads(train.stdout)
    ev = subprocess.run(cli + ["evaluate", "--model", str(model), "--episodes", str(episodes), "--vs-optimal",
                               "--state-budget", str(state_budget), "--json"], cwd=ROOT, capture_output=True, text=True)
    if ev.returncode != 0:
        return {**d, "error": ev.stderr.strip().splitlines()[-1]}
    return {**d, "frames": trained["frames"], **json.loads(ev.stdout)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=12)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--episodes", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="logs/generalization")
    ap.add_argument("--state-budget", type=float, default=STATE_BUDGET, help="the exact solver's belief-state budget")
    ap.add_argument("--evaluate-only", action="store_true",
                    help="evaluate the drawK.pt of an earlier run of this command instead of training again")
    args = ap.parse_args()
    out_dir = ROOT / args.out
    out_dir.mkdir(parents=True, exist_ok=True)
    ds = draws(args.draws, args.seed)
    with ThreadPoolExecutor(args.workers) as pool:
        results = list(pool.map(lambda d: run_one(d, args.minutes, out_dir, args.episodes, args.state_budget,
                                                  args.evaluate_only), ds))
    (out_dir / "results.json").write_text(json.dumps(results, indent=2))
    rows = ["| draw | topology | N | n | p | q | decisions trained | DQN / optimum |",
            "|---|---|---|---|---|---|---|---|"]
    ok = 0
    for r in results:
        if "error" in r:
            rows.append(f"| {r['id']} | {r['topology']} | {r['n_users']} | {r['travel_slots']} | {r['p']} | {r['q']} "
                        f"| failed: {r['error']} | |")
            continue
        ok += r["ratio_to_optimal"] >= 0.98
        rows.append(f"| {r['id']} | {r['topology']} | {r['n_users']} | {r['travel_slots']} | {r['p']} | {r['q']} | "
                    f"{r['frames']:,} | {100 * r['ratio_to_optimal']:.2f}% +- {100 * r['ratio_ci95']:.2f} |")
    body = (f"## Recurrent DQN: untuned configurations\n\nMade by `python train/generalization.py --draws "
            f"{args.draws} --minutes {args.minutes:g}` (seed {args.seed}): default learner settings, only "
            f"environment flags, {args.minutes:g} minutes of training each (two runs sharing the 2 cores), "
            f"evaluated on {args.episodes:,} episodes with common random numbers against the exact optimum.\n\n"
            + "\n".join(rows) + f"\n\n{ok} of {len(results)} draws reach 98% of the optimum.\n")
    write_section(ROOT / "docs" / "RESULTS.md", "dqn_generalization", body)
    print(body)


if __name__ == "__main__":
    main()
