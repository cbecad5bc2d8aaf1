"""The recurrent DQN's shipped checkpoints beside the optimum, the best memoryless rule and the best
threshold rule, on common random numbers (``cw-marl figures --only dqn``): the numbers come from
:func:`cw_marl.compare.checkpoint_comparison`; this module only lays them out."""

from __future__ import annotations

from pathlib import Path

from cw_marl.compare import checkpoint_comparison, evaluate_checkpoint
from cw_marl.evaluate import Evaluation, paired_diff, paired_ratio

SHIPPED = ("ring4_hetero", "ring5_hotcold", "ring4_far", "ring16_hetero")
ABLATION = ("ring5_hotcold", "ring5_hotcold_memory_gru", "ring5_hotcold_memory_mlp")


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
        c = checkpoint_comparison(path, episodes)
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
        pol, ev = evaluate_checkpoint(path, episodes, seed=0)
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
