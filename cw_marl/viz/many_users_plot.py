"""The many-users figure (train/many_users.py, issue 14): every policy as a fraction of the upper bound
against the number of users N. Draws numbers the study computed; runs nothing."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import NamedTuple

from cw_marl.viz.plotting import plt

#: marker per series, cycled (one series per policy)
MARKERS = ("o", "s", "^", "v", "D", "P", "X", "*", "<", ">", "h")
#: the right panel's lower edge (close policies stay apart there)
ZOOM_FLOOR = 0.75


class WorldPoint(NamedTuple):
    """One world's number for one policy: ``fraction`` = mean return / upper bound (NaN where absent)."""

    n_users: int
    policy: str
    fraction: float


def series_means(points: Iterable[WorldPoint], policy: str) -> list[tuple[int, float, int]]:
    """``(N, mean fraction over that N's worlds, worlds)`` for ``policy``, N ascending (NaNs left out)."""
    by_n: dict[int, list[float]] = {}
    for p in points:
        if p.policy == policy and p.fraction is not None and not math.isnan(p.fraction):
            by_n.setdefault(int(p.n_users), []).append(float(p.fraction))
    return [(n, sum(v) / len(v), len(v)) for n, v in sorted(by_n.items())]


def plot_fraction_of_bound(points: Sequence[WorldPoint], policies: Sequence[str], path: Path, title: str,
                           line: float = 0.98) -> Path:
    """Fraction of the bound against N (log2 axis): per policy (in ``policies`` order) the mean over the
    worlds of each N as a marker series joined by a line, each world as a faint point of the same colour,
    and a dashed horizontal line at ``line``; left all of it, right zoomed on [ZOOM_FLOOR, 1].
    Writes a PNG to ``path`` and returns it."""
    if not 0 < line <= 1:
        raise ValueError(f"line must be in (0, 1], got {line}")
    pts = [p for p in points if p.fraction is not None and not math.isnan(p.fraction)]
    if not pts:
        raise ValueError("no finite fraction of the bound to plot (no world has a bound and a policy return)")
    fig, (ax, zoom) = plt.subplots(1, 2, figsize=(12.0, 4.8))
    Ns = sorted({int(p.n_users) for p in pts})
    for i, name in enumerate(policies):
        means = series_means(pts, name)
        if not means:
            continue
        colour = f"C{i % 10}"
        marker = MARKERS[i % len(MARKERS)]
        worlds = [p for p in pts if p.policy == name]
        lw = 2.0 if name in ("dqn", "planner") else 1.0
        for a in (ax, zoom):
            a.scatter([p.n_users for p in worlds], [p.fraction for p in worlds], color=colour, marker=marker,
                      s=14, alpha=0.25, linewidths=0)
            a.plot([m[0] for m in means], [m[1] for m in means], color=colour, marker=marker, ms=6, lw=lw,
                   label=name)
    for a in (ax, zoom):
        a.axhline(line, color="black", ls="--", lw=1, label=f"{100 * line:g}% of the bound")
        a.set_xscale("log", base=2)
        a.set_xticks(Ns)
        a.set_xticklabels([str(n) for n in Ns])
        a.set_xlabel("number of users N (log2)")
        a.grid(alpha=0.3)
    top = max(1.02, max(p.fraction for p in pts) + 0.02)
    ax.set_ylim(min(0.0, min(p.fraction for p in pts) - 0.02), top)
    ax.set_ylabel("mean return / upper bound")
    ax.set_title("all policies", fontsize=9)
    zoom.set_ylim(ZOOM_FLOOR, top)
    zoom.set_title(f"the same, from {ZOOM_FLOOR:g} up", fontsize=9)
    zoom.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
