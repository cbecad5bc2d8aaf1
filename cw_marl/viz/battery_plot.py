"""The battery plot ("how much battery is worth buying?"): mean return per policy against the battery size B,
and the same as a fraction of the best policy at each B. Draws numbers that ``cw-marl compare
--battery-slots 20,40,80`` computed; runs nothing."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def plot_battery_result(result, path: Path, title: str) -> Path:
    """One column of two panels per user count N of a :class:`cw_marl.compare.CompareResult` whose rows carry
    ``battery_slots``: top, the return against B per policy (± 95% CI); bottom, the fraction of the best
    policy at that B. A world without a battery (``B`` None) is left out of the curves."""
    import matplotlib.pyplot as plt

    rows = [r for r in result.rows if r.battery_slots is not None and not math.isnan(r.mean_return)]
    Ns = sorted({r.n_users for r in rows})
    fig, axes = plt.subplots(2, max(1, len(Ns)), figsize=(6.5 * max(1, len(Ns)), 7.5), squeeze=False, sharex=True)
    cmap = plt.get_cmap("tab20")
    for col, N in enumerate(Ns):
        ax, ax2 = axes[0, col], axes[1, col]
        mine_n = [r for r in rows if r.n_users == N]
        Bs = sorted({r.battery_slots for r in mine_n})
        best = {B: max(r.mean_return for r in mine_n if r.battery_slots == B) for B in Bs}
        for i, name in enumerate(result.settings.policies):
            pts = sorted((r.battery_slots, r.mean_return, r.ci95) for r in mine_n if r.policy == name)
            if not pts:
                continue
            x, y, e = (np.array(v, dtype=float) for v in zip(*pts, strict=True))
            ref = np.array([best[int(b)] for b in x])
            style = {"marker": "o", "ms": 4, "capsize": 2, "label": name, "color": cmap(i % 20),
                     "linestyle": "--" if name == "optimal" else "-"}
            ax.errorbar(x, y, yerr=np.nan_to_num(e), **style)
            ax2.errorbar(x, y / ref, yerr=np.nan_to_num(e) / ref, **style)
        ax.set_title(f"N = {N} users")
        ax.set_ylabel(f"mean discounted return (gamma = {result.gamma})")
        ax2.set_ylabel("fraction of the best policy at this B")
        ax2.set_xlabel("battery B (slots in the air)")
        for a in (ax, ax2):
            a.set_xscale("log", base=2)
            a.set_xticks(Bs)
            a.set_xticklabels([str(b) for b in Bs])
            a.grid(alpha=0.3)
    axes[0, -1].legend(fontsize=7, ncol=2, loc="best")
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
