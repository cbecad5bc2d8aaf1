"""The comparison table of docs/RESULTS.md: every policy on rings of 3-32 users (``cw-marl figures --only
compare``), homogeneous users and the hot/cold pattern of ``ring5_hotcold`` repeated."""

from __future__ import annotations

import math
from pathlib import Path

from cw_marl import compare as cmp
from cw_marl.model.worlds import RING_PATTERNS as PATTERNS
from cw_marl.model.worlds import RING_USERS as USERS
from cw_marl.viz.compare_plot import plot_result


def _checks(result: cmp.CompareResult) -> list[str]:
    """The issue's claims, checked on the numbers: DQN vs the optimum, vs every baseline, vs threshold."""
    out = []
    for w in result.worlds:
        rows = {r.policy: r for r in result.rows if r.n_users == w.n_users}
        dqn = rows.get("dqn")
        if dqn is None or math.isnan(dqn.mean_return):
            out.append(f"N = {w.n_users}: no DQN checkpoint")
            continue
        notes = []
        if not math.isnan(dqn.fraction_of_optimal):
            notes.append(f"DQN at {100 * dqn.fraction_of_optimal:.2f}% +- {100 * dqn.fraction_ci95:.2f} of the optimum")
        worse = [p for p, r in rows.items() if p not in ("dqn", "optimal") and not math.isnan(r.mean_return)
                 and r.mean_return - dqn.mean_return > r.ci95 + dqn.ci95]
        notes.append("no baseline above the DQN beyond the CIs" if not worse else f"ABOVE the DQN: {worse}")
        thr = rows.get("threshold")
        if thr is not None and not math.isnan(thr.mean_return):
            notes.append(f"DQN - threshold = {dqn.mean_return - thr.mean_return:+.3f}")
        out.append(f"N = {w.n_users}: " + "; ".join(notes))
    return out


def compare_section(figures: Path, models_dir: Path, episodes: int = 20000, seed: int = 0) -> str:
    parts = ["## Every policy on rings of 3 to 32 users (`cw-marl compare`)", "",
             "Commands (the same numbers: `cw-marl figures --only compare`, or `cw-marl sweep --config "
             "sweeps/compare_rings.toml`):", "", "```"]
    for p, q in PATTERNS.values():
        ps = ",".join(map(str, p)) if isinstance(p, list) else p
        qs = ",".join(map(str, q)) if isinstance(q, list) else q
        parts.append(f"cw-marl compare --topology ring --n-users {','.join(map(str, USERS))} --travel-slots 2 "
                     f"--p {ps} --q {qs}{' --repeat' if isinstance(p, list) else ''} --gamma 0.9 "
                     f"--episodes {episodes} --seed {seed}")
    parts += ["```", "",
              f"Mean discounted return +- 95% CI over {episodes:,} episodes from the standard start, common random "
              "numbers across policies (one seed), gamma = 0.9, travel slots 2; in brackets the paired fraction of "
              "the exact optimum where it is solved (N <= 5). DQN checkpoints: `models/` (`ring5_hotcold.pt`, "
              "`ring16_hetero.pt` and `compare_*.pt`, the latter trained by `cw-marl compare --train` with the "
              "default learner settings of their day, which each file records: the hot/cold ones 7 minutes with "
              "the smooth-L1 TD loss and no opening slices, the homogeneous ones with today's defaults (squared "
              "error, episode openings in every batch, the previous position as an input: docs/dqn.md) for 10M "
              "decisions (`--train --train-minutes 15`: they stop at `total_frames` after about 11 minutes, two "
              "trainings side by side)). Definitions: `docs/baselines.md`.", ""]
    figures.mkdir(parents=True, exist_ok=True)
    settings = cmp.CompareSettings(episodes=episodes, seed=seed, models_dir=models_dir)
    for ring in cmp.compare_rings(settings):
        label, p, q, result = ring.label, ring.p, ring.q, ring.result
        png = figures / f"compare_rings_{label}.png"
        plot_result(result, png, ring.title)
        parts += [f"### {label} users (p = {p}, q = {q}{', repeated around the ring' if isinstance(p, list) else ''})",
                  "", cmp.wide_table(result), f"![{label}](figures/{png.name})", "", "Checks on these numbers:", ""]
        parts += [f"- {c}" for c in _checks(result)]
        details = sorted({f"`{r.policy}` N={r.n_users}: {r.detail}" for r in result.rows
                          if r.policy in ("threshold", "tabular_q") and r.detail})
        parts += ["", "<details><summary>threshold k_th and tabular settings per N</summary>", "",
                  *[f"- {d}" for d in details], "", "</details>", ""]
    return "\n".join(parts)
