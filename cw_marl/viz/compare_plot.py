"""The comparison plot: mean return per policy over the number of users, and the same as a fraction of the
best policy at each N. Draws numbers that ``cw-marl compare`` or a sweep computed; runs nothing."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np


class Point(NamedTuple):
    n_users: int
    policy: str
    mean_return: float      # NaN (or None) where the policy has no number
    ci95: float


def _num(v) -> float:
    return math.nan if v is None else float(v)


def plot_points(points: Iterable[Point], policies: Sequence[str], gamma: float, path: Path, title: str):
    """Left: mean return vs N per policy (in ``policies`` order). Right: the same as a fraction of the best
    policy at each N (the optimum where solved), zoomed on the top 25% so close policies stay apart. With a
    single N, one bar per policy on each side instead (a line over one N is a column of points). Returns
    the (closed) figure."""
    import matplotlib.pyplot as plt

    pts = [Point(int(p.n_users), p.policy, _num(p.mean_return), _num(p.ci95)) for p in points]
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.4))
    Ns = sorted({p.n_users for p in pts})
    if len(Ns) == 1:
        return _bars(fig, ax, ax2, pts, policies, gamma, path, title, Ns[0])
    best = {N: max((p.mean_return for p in pts if p.n_users == N and not math.isnan(p.mean_return)),
                   default=math.nan) for N in Ns}
    for name in policies:
        mine = [(p.n_users, p.mean_return, p.ci95) for p in pts if p.policy == name and not math.isnan(p.mean_return)]
        if not mine:
            continue
        x, y, e = (np.array(v) for v in zip(*sorted(mine), strict=True))
        style = {"marker": "o", "ms": 4, "capsize": 2, "label": name, "linestyle": "--" if name == "optimal" else "-"}
        ax.errorbar(x, y, yerr=e, **style)
        ref = np.array([best[n] for n in x])
        ax2.errorbar(x, y / ref, yerr=e / ref, **style)
    for a in (ax, ax2):
        a.set_xscale("log", base=2)
        a.set_xticks(Ns)
        a.set_xticklabels([str(n) for n in Ns])
        a.set_xlabel("number of users N")
        a.grid(alpha=0.3)
    ax.set_ylabel(f"mean discounted return (gamma = {gamma})")
    ax2.set_ylabel("fraction of the best policy at this N")
    ax2.set_ylim(0.75, 1.01)
    ax2.legend(fontsize=7, ncol=2, loc="lower left")
    return _finish(fig, path, title)


def _bars(fig, ax, ax2, pts: list[Point], policies: Sequence[str], gamma: float, path: Path, title: str, N: int):
    """One world: a horizontal bar per policy with its CI, its return and its fraction of the best."""
    rows = [next((p for p in pts if p.policy == name and not math.isnan(p.mean_return)), None) for name in policies]
    rows = [r for r in rows if r is not None]
    best = max(r.mean_return for r in rows)
    y = np.arange(len(rows))[::-1]
    colors = [f"C{i % 10}" for i in range(len(rows))]
    ax.barh(y, [r.mean_return for r in rows], xerr=[r.ci95 for r in rows], color=colors, capsize=2)
    ax2.barh(y, [r.mean_return / best for r in rows], xerr=[r.ci95 / best for r in rows], color=colors, capsize=2)
    for a in (ax, ax2):
        a.set_yticks(y)
        a.set_yticklabels([r.policy for r in rows])
        a.grid(alpha=0.3, axis="x")
    ax.set_xlabel(f"mean discounted return (gamma = {gamma}), N = {N}")
    ax2.set_xlabel("fraction of the best policy")
    ax2.set_xlim(0, 1.15)  # bars start at 0; the percentages carry the small differences
    for yy, r in zip(y, rows, strict=True):
        ax2.text(r.mean_return / best + 0.01, yy, f"{100 * r.mean_return / best:.1f}%", va="center", fontsize=8)
    return _finish(fig, path, title)


def _finish(fig, path: Path, title: str):
    import matplotlib.pyplot as plt

    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return fig


def plot_result(result, path: Path, title: str):
    """The plot of a :class:`cw_marl.compare.CompareResult` (:func:`plot_points`)."""
    points = (Point(r.n_users, r.policy, r.mean_return, r.ci95) for r in result.rows)
    return plot_points(points, result.settings.policies, result.gamma, path, title)
