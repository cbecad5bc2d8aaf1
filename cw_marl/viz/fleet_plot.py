"""The fleet-size plot ("how many UAVs?"): mean return per policy against the number of UAVs M, and the same
per UAV. Draws numbers that ``cw-marl compare --n-uavs 1,2,3,4`` computed; runs nothing.

Each policy is one curve: at M = 1 a fleet rule's point is its single-UAV rule's evaluation
(:data:`cw_marl.registry.SINGLE_UAV_VERSION`), so a rule and its fleet versions line up.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np


class FleetPoint(NamedTuple):
    n_users: int
    n_uavs: int
    policy: str
    mean_return: float      # NaN (or None) where the policy has no number
    ci95: float


def _num(v) -> float:
    return math.nan if v is None else float(v)


def plot_fleet_points(points: Iterable[FleetPoint], policies: Sequence[str], gamma: float, path: Path,
                      title: str) -> Path:
    """One column of two panels per user count N: top, the mean discounted team return against M per policy
    (in ``policies`` order, ± 95% CI); bottom, the return per UAV (return / M: what each added UAV is worth on
    average). Policies without a number at some M are drawn where they have one."""
    import matplotlib.pyplot as plt

    pts = [FleetPoint(int(p.n_users), int(p.n_uavs), p.policy, _num(p.mean_return), _num(p.ci95)) for p in points]
    Ns = sorted({p.n_users for p in pts})
    Ms = sorted({p.n_uavs for p in pts})
    fig, axes = plt.subplots(2, len(Ns), figsize=(6.5 * len(Ns), 7.5), squeeze=False, sharex=True)
    cmap = plt.get_cmap("tab20")
    for col, N in enumerate(Ns):
        ax, ax2 = axes[0, col], axes[1, col]
        for i, name in enumerate(policies):
            mine = sorted((p.n_uavs, p.mean_return, p.ci95) for p in pts
                          if p.policy == name and p.n_users == N and not math.isnan(p.mean_return))
            if not mine:
                continue
            x, y, e = (np.array(v, dtype=float) for v in zip(*mine, strict=True))
            style = {"marker": "o", "ms": 4, "capsize": 2, "label": name, "color": cmap(i % 20),
                     "linestyle": "--" if name == "optimal" else "-"}
            ax.errorbar(x, y, yerr=np.nan_to_num(e), **style)
            ax2.errorbar(x, y / x, yerr=np.nan_to_num(e) / x, **style)
        ax.set_title(f"N = {N} users")
        ax.set_ylabel(f"mean discounted team return (gamma = {gamma})")
        ax2.set_ylabel("return per UAV")
        ax2.set_xlabel("number of UAVs M")
        for a in (ax, ax2):
            a.set_xticks(Ms)
            a.grid(alpha=0.3)
    axes[0, -1].legend(fontsize=7, ncol=2, loc="best")
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_fleet_result(result, path: Path, title: str) -> Path:
    """The fleet-size plot of a :class:`cw_marl.compare.CompareResult` (rows carry ``n_uavs``)."""
    return plot_fleet_points((FleetPoint(r.n_users, r.n_uavs, r.policy, r.mean_return, r.ci95) for r in result.rows),
                             result.settings.policies, result.gamma, path, title)
