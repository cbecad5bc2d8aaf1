"""Figs. 4-6 of the paper from the exact two-user solution (closed form, checked against value iteration)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from cw_marl.model import make_world
from cw_marl.solvers.api import default_memory_cap
from cw_marl.solvers.closed_form import solve_two_user
from cw_marl.solvers.value_iteration import solve, two_user_thresholds
from cw_marl.viz.plotting import finish, new_figure

GAMMA = 0.9


def _k(k) -> str:
    return "never" if k == math.inf or k is None else str(int(k))


def fig4(out_dir: Path) -> str:
    """b_th vs n for q = 1 - p = 0.9, gamma = 0.9, R = 1."""
    ns = list(range(1, 9))
    rows = []
    for n in ns:
        s = solve_two_user(0.1, 0.9, n, GAMMA)
        vi = solve(make_world("two_user", travel_slots=n, p=0.1, q=0.9), GAMMA,
                   default_memory_cap(make_world("two_user", travel_slots=n, p=0.1, q=0.9)), tolerance=1e-10)
        k_vi, reg_vi = two_user_thresholds(vi)
        rows.append((n, s.regime(0), s.b_th[1], s.b_th_raw[1], s.problem.b_L(1), s.problem.b_H(1), s.k_th[0],
                     reg_vi[0], k_vi[0], s.value_stationary(), vi.value_stationary()))
    fig, ax = new_figure()
    ax.plot(ns, [r[4] for r in rows], "k--", label="$b_L = T^n(0)$")
    ax.plot(ns, [r[5] for r in rows], "k:", label="$b_H$")
    colors = {"always_move": "tab:green", "wait_to_move": "tab:orange", "always_stay": "tab:red"}
    for r in rows:
        ax.scatter(r[0], r[2], color=colors[r[1]], zorder=3, s=40)
    for reg, col in colors.items():
        ax.scatter([], [], color=col, label=reg.replace("_", " "))
    ax.plot(ns, [r[2] for r in rows], color="tab:blue", alpha=0.5)
    finish(fig, ax, out_dir / "fig4_b_th_vs_n.png",
           "travel slots n",
           "belief threshold $b_{th}$ (clipped to $[b_L, b_H]$)",
           "Fig. 4: $b_{th}$ vs n ($q = 1-p = 0.9$, $\\gamma = 0.9$)", legend_size=8)
    lines = ["| n | regime (closed form) | b_th | b_L | b_H | k_th | regime, k_th (value iteration) "
             "| V stationary (closed form / VI) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r[0]} | {r[1]} | {r[2]:.4f} | {r[4]:.4f} | {r[5]:.4f} | {_k(r[6])} | {r[7]}, {_k(r[8])} | "
                     f"{r[9]:.6f} / {r[10]:.6f} |")
    return "\n".join(lines)


def fig5(out_dir: Path) -> str:
    """k_th over n and q = 1 - p (gamma = 0.9)."""
    qs = [0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95]
    ns = list(range(1, 9))
    table = {q: [solve_two_user(1 - q, q, n, GAMMA).k_th[0] for n in ns] for q in qs}
    fig, ax = new_figure()
    for q in qs:
        ks = [k if k != math.inf else np.nan for k in table[q]]
        ax.plot(ns, ks, "o-", label=f"q = 1-p = {q}")
    ax.set_yscale("log")
    finish(fig, ax, out_dir / "fig5_k_th.png",
           "travel slots n",
           "$k_{th}$ (slots since the other user was seen idle)",
           "Fig. 5: $k_{th}$ vs n and q (missing point: never move)", legend_size=7, ncol=2)
    lines = ["| q = 1-p | " + " | ".join(f"n={n}" for n in ns) + " |", "|---|" + "---|" * len(ns)]
    for q in qs:
        lines.append(f"| {q} | " + " | ".join(_k(k) for k in table[q]) + " |")
    return "\n".join(lines)


def fig6(out_dir: Path) -> str:
    """Two thresholds for non-identical users: q^A = 0.8, p^A = 0.2, p^B = 1 - q^B, n = 2."""
    qbs = np.round(np.arange(0.6, 0.951, 0.025), 3)
    rows = []
    for qb in qbs:
        s = solve_two_user([0.2, 1 - qb], [0.8, qb], 2, GAMMA)
        rows.append((qb, s.k_th[0], s.k_th[1]))
    fig, ax = new_figure()
    ax.plot(qbs, [r[1] if r[1] != math.inf else np.nan for r in rows], "o-",
            label="over idle A, before moving to B (paper: $k^B_{th}$)")
    ax.plot(qbs, [r[2] if r[2] != math.inf else np.nan for r in rows], "s-",
            label="over idle B, before moving to A (paper: $k^A_{th}$)")
    finish(fig, ax, out_dir / "fig6_two_thresholds.png",
           "$q^B$ ($p^B = 1 - q^B$)",
           "$k_{th}$",
           "Fig. 6: two thresholds ($q^A = 0.8$, $n = 2$, $\\gamma = 0.9$)", legend_size=8)
    lines = ["| q^B | k_th over idle A (paper k^B_th) | k_th over idle B (paper k^A_th) |", "|---|---|---|"]
    for r in rows:
        lines.append(f"| {r[0]} | {_k(r[1])} | {_k(r[2])} |")
    return "\n".join(lines)


def two_user_section(out_dir: Path) -> str:
    out_dir.mkdir(parents=True, exist_ok=True)
    t4, t5, t6 = fig4(out_dir), fig5(out_dir), fig6(out_dir)
    return f"""## Two users: Figs. 4-6 (exact)

Made by `cw-marl figures` (closed form of `cw_marl/solvers/closed_form.py`; Fig. 4 also by value iteration
with the memory cap at cap error <= 1e-12). `k_th` counts slots since the uncovered user was last seen
idle (eq. 46); "never" is Case I.

### Fig. 4: belief threshold vs travel slots (q = 1 - p = 0.9, gamma = 0.9, R = 1)

![Fig. 4](figures/fig4_b_th_vs_n.png)

{t4}

As in the paper: always move for n <= 2, wait-to-move for n = 3, 4, always stay for n >= 5.

### Fig. 5: k_th over n and q = 1 - p (gamma = 0.9)

![Fig. 5](figures/fig5_k_th.png)

{t5}

### Fig. 6: two thresholds for non-identical users (q^A = 0.8, p^A = 0.2, p^B = 1 - q^B, n = 2)

![Fig. 6](figures/fig6_two_thresholds.png)

{t6}

At q^B = 0.8 (identical users) both thresholds are 3, as in the paper. Raising q^B (B recovers from idle
more slowly) makes the UAV wait longer over idle A before moving to B and leave idle B sooner, as the
paper says. The paper's Fig. 6 caption lists epsilon = 0.5 and K = 12 (learning settings); these are the
exact thresholds.
"""
