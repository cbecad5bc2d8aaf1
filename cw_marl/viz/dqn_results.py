"""The recurrent DQN's shipped checkpoints beside the optimum, the best memoryless rule and the best
threshold rule, on common random numbers (``cw-marl figures --only dqn``)."""

from __future__ import annotations

from pathlib import Path

from cw_marl.evaluate import Evaluation, evaluate, paired_diff, paired_ratio
from cw_marl.learners.dqn_policy import load_policy
from cw_marl.policies.baselines import AlwaysStay, RoundRobin
from cw_marl.policies.optimal import TablePolicy
from cw_marl.policies.search import MemorylessPolicy, best_memoryless, best_round_robin_threshold
from cw_marl.solvers.api import DEFAULT_STATE_BUDGET, default_memory_cap
from cw_marl.solvers.value_iteration import solve

SHIPPED = ("ring4_hetero", "ring5_hotcold", "ring4_far", "ring16_hetero")
ABLATION = ("ring5_hotcold", "ring5_hotcold_memory_gru", "ring5_hotcold_memory_mlp")


def compare_model(path: Path, episodes: int, seed: int = 0, search_episodes: int = 8000) -> dict:
    pol = load_policy(path)
    world = pol.world
    gamma = pol.config.gamma
    N = world.n_users
    rows: dict[str, Evaluation] = {"dqn": evaluate(world, pol.batched, gamma, episodes=episodes, seed=seed)}
    exact = None
    K = default_memory_cap(world, tolerance=3e-3)
    if N <= 5 and N * 2 * (2 * K - 1) ** (N - 1) <= DEFAULT_STATE_BUDGET:
        sol = solve(world, gamma, K, tolerance=1e-7)
        exact = (sol.value_stationary(), sol.memory_cap, sol.cap_error)
        rows["optimal"] = evaluate(world, TablePolicy(sol), gamma, episodes=episodes, seed=seed)
    table, _ = best_memoryless(world, gamma, episodes=search_episodes, seed=seed + 1)
    rows["memoryless"] = evaluate(world, MemorylessPolicy(table), gamma, episodes=episodes, seed=seed)
    thr, _ = best_round_robin_threshold(world, gamma, episodes=search_episodes, seed=seed + 1)
    rows["threshold"] = evaluate(world, thr, gamma, episodes=episodes, seed=seed)
    for tie in ("low", "high"):
        rows[f"round_robin_{tie}"] = evaluate(world, RoundRobin(0, tie), gamma, episodes=episodes, seed=seed)
    rows["always_stay"] = evaluate(world, AlwaysStay(), gamma, episodes=episodes, seed=seed)
    return {"path": path, "world": world, "rows": rows, "exact": exact, "threshold": thr,
            "memoryless": table, "meta": pol.metadata}


def _fmt(e: Evaluation) -> str:
    return f"{e.mean_return:.4f} +- {e.ci95:.4f}"


def dqn_section(models_dir: Path, episodes: int = 20000) -> str:
    lines = ["| config | optimum (exact) | DQN | DQN / optimum | best memoryless | best threshold (k_th, tie) | "
             "DQN - threshold | round robin low / high |", "|---|---|---|---|---|---|---|---|"]
    notes = []
    for name in SHIPPED:
        path = models_dir / f"{name}.pt"
        if not path.exists():
            lines.append(f"| {name} | checkpoint missing: train it with `cw-marl train --config "
                         f"train/{name}.toml` | | | | | | |")
            continue
        c = compare_model(path, episodes)
        r = c["rows"]
        if "optimal" in r:
            ratio, ci = paired_ratio(r["dqn"], r["optimal"])
            v, K, err = c["exact"]
            opt = f"{v:.4f} (K={K}, cap error {err:.0e}; MC {_fmt(r['optimal'])})"
            rat = f"{100 * ratio:.2f}% +- {100 * ci:.2f}"
        else:
            opt, rat = "not computable (16 users)", "-"
        diff, dci = paired_diff(r["dqn"], r["threshold"])
        thr = c["threshold"]
        lines.append(f"| {name} | {opt} | {_fmt(r['dqn'])} | {rat} | {_fmt(r['memoryless'])} | "
                     f"{_fmt(r['threshold'])} ({thr.k_th}, {thr.tie_break}) | {diff:+.4f} +- {dci:.4f} | "
                     f"{r['round_robin_low'].mean_return:.4f} / {r['round_robin_high'].mean_return:.4f} |")
        meta = c["meta"]
        rule = c["memoryless"][:, 0].tolist()
        notes.append(f"- `{name}`: trained {meta.get('frames', 0):,} decisions ({meta.get('slots', 0):,} slots); "
                     f"best memoryless rule (target over idle user z, stay over active): {rule}")
    abl = ["| variant (ring5_hotcold) | observations | network | mean return | vs local GRU |", "|---|---|---|---|---|"]
    base = None
    for name in ABLATION:
        path = models_dir / f"{name}.pt"
        if not path.exists():
            abl.append(f"| {name} | missing: `cw-marl train --config train/{name}.toml` | | | |")
            continue
        pol = load_policy(path)
        ev = evaluate(pol.world, pol.batched, pol.config.gamma, episodes=episodes, seed=0)
        if base is None:
            base = ev
        d, dci = paired_diff(ev, base)
        abl.append(f"| {name} | {pol.world.obs_mode} | {pol.config.network} | {_fmt(ev)} | {d:+.4f} +- {dci:.4f} |")
    return f"""## Recurrent DQN: shipped checkpoints (issue: recurrent DQN)

Made by `cw-marl figures --only dqn`: every policy evaluated on the batched core from the standard start
with the same {episodes:,} episodes (common random numbers, seed 0; horizon 132 slots so gamma^T < 1e-6).
"best memoryless" (action from position and covered state only) and "best threshold" (stay over an
active user, from an idle one move toward the neighbour seen longest ago once its k >= k_th; the tabular
issue's rule) were each searched on another seed (8,000 episodes) and then evaluated here. CIs are 95%;
ratios and differences are paired.

{chr(10).join(lines)}

{chr(10).join(notes)}

### Ablation: what the recurrent memory and the observations add (ring5_hotcold)

{chr(10).join(abl)}
"""
