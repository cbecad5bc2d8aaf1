"""The paper's Remark 2 as a figure: the time threshold against the time left, and b_th against gamma.

Left: ``k_th(t)``, the slots since the other user was seen idle after which the UAV leaves its idle user,
against the slots ``t`` left in the mission, by exact backward induction (:mod:`cw_marl.solvers.finite_horizon`)
for a few two-user worlds; the dotted line is the infinite-horizon ``k_th`` of the closed form. Right: the
belief threshold ``b_th`` of eq. (40) against the discount, from the closed form, for identical users.

    python train/remark2.py --out docs/figures/remark2.png          # the figure of docs/theory.md section 7
    python train/remark2.py --json                                  # the numbers behind it
    python train/remark2.py --sweep 400                             # where each reading fails
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cw_marl.solvers.closed_form import solve_two_user  # noqa: E402
from cw_marl.solvers.finite_horizon import solve_finite_horizon  # noqa: E402

#: (label, p, q, travel slots, gamma) of the left panel; the last is the counterexample of docs/theory.md 7
HORIZON_WORLDS = (
    ("p 0.2, q 0.8, n 2, gamma 0.9 (Fig. 4)", 0.2, 0.8, 2, 0.9),
    ("p 0.1, q 0.9, n 3, gamma 0.95", 0.1, 0.9, 3, 0.95),
    ("p 0.05, q 0.95, n 4, gamma 0.95", 0.05, 0.95, 4, 0.95),
    ("p 0.094, q 0.897, n 3, gamma 0.955", 0.0937755, 0.8974286, 3, 0.954951),
)
#: (p = 1 - q, travel slots) of the right panel
GAMMA_WORLDS = ((0.2, 1), (0.2, 2), (0.2, 3), (0.1, 2), (0.3, 2))
#: the right panel shows the root of eq. (39) before footnote 2's clipping to [b_L, b_H], which is flat
#: wherever the regime is always-move or always-stay
SLOTS_LEFT = 40
GAMMAS = np.round(np.linspace(0.5, 0.97, 48), 4)


def horizon_curves(slots_left: int = SLOTS_LEFT) -> list[dict]:
    out = []
    for label, p, q, n, g in HORIZON_WORLDS:
        fh = solve_finite_horizon(p, q, n, g, slots_left)
        out.append({"world": label, "p": p, "q": q, "travel_slots": n, "gamma": g,
                    "k_th": [fh.k_th(t, 0) for t in range(1, slots_left + 1)],
                    "k_th_infinite": solve_two_user(p, q, n, g).k_th[0]})
    return out


def gamma_curves() -> list[dict]:
    out = []
    for p, n in GAMMA_WORLDS:
        sols = [solve_two_user(p, 1 - p, n, float(g)) for g in GAMMAS]
        out.append({"p": p, "q": 1 - p, "travel_slots": n, "gamma": GAMMAS.tolist(),
                    "b_th": [s.b_th_raw[1] for s in sols], "b_th_clipped": [s.b_th[1] for s in sols],
                    "b_L": sols[0].problem.b_L(1), "b_H": sols[0].problem.b_H(1)})
    return out


def sweep(worlds: int, seed: int = 0, slots_left: int = 120) -> dict:
    """How often each reading of Remark 2 fails on random two-user worlds (half identical users; p in
    [0.02, 0.45], q in [0.55, 0.98], n in 1..5, gamma in [0.5, 0.97]): ``k_th(t)`` rising somewhere as the
    time left grows (t = 1..slots_left), and b_th (clipped, footnote 2) rising with gamma (48 discounts)."""
    rng = np.random.default_rng(seed)
    horizon_fails, gamma_fails, examples, latest_dip = 0, {"identical": 0, "non_identical": 0}, [], 0
    largest_rise = 0.0
    cases = {"identical": 0, "non_identical": 0}
    for _ in range(worlds):
        p, q = rng.uniform(0.02, 0.45, 2), rng.uniform(0.55, 0.98, 2)
        n, g = int(rng.integers(1, 6)), float(rng.uniform(0.5, 0.97))
        kind = "identical" if rng.random() < 0.5 else "non_identical"
        if kind == "identical":
            p, q = p[:1].repeat(2), q[:1].repeat(2)
        p, q = tuple(float(v) for v in p), tuple(float(v) for v in q)
        cases[kind] += 1
        fh = solve_finite_horizon(p, q, n, g, slots_left)
        for c in (0, 1):
            ks = [fh.k_th(t, c) for t in range(1, slots_left + 1)]
            rise = next((t for t in range(1, slots_left) if ks[t] > ks[t - 1]), None)
            if rise is not None:
                horizon_fails += 1
                # the last slot-left count at which the threshold is below its value 60 slots later
                latest_dip = max([latest_dip] + [t for t in range(1, slots_left - 60) if ks[t - 1] < ks[t + 59]])
                if len(examples) < 3:
                    examples.append({"p": p, "q": q, "travel_slots": n, "gamma": g, "covered": c,
                                     "k_th_t1_to_12": ks[:12]})
        b = [[solve_two_user(p, q, n, float(x)).b_th[u] for x in GAMMAS] for u in (0, 1)]
        gamma_fails[kind] += sum(any(hi > lo + 1e-12 for lo, hi in zip(bu, bu[1:], strict=False)) for bu in b)
        largest_rise = max([largest_rise] + [hi - lo for bu in b for lo, hi in zip(bu, bu[1:], strict=False)])
    return {"worlds": worlds, "seed": seed, "cases": cases,
            "horizon_not_monotone (world, covered user)": horizon_fails, "of": 2 * worlds,
            "latest slots left with k_th below its long-run value": latest_dip,
            "b_th_rises_with_gamma (world, uncovered user)": gamma_fails,
            "largest rise of b_th between neighbouring discounts": largest_rise, "examples": examples}


def figure(horizon: list[dict], gammas: list[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    t = np.arange(1, SLOTS_LEFT + 1)
    for i, h in enumerate(horizon):
        k = np.array([np.nan if v == math.inf else v for v in h["k_th"]], dtype=float)
        line, = a.step(t, k, where="mid", label=h["world"], color=f"C{i}")
        if h["k_th_infinite"] != math.inf:
            a.axhline(h["k_th_infinite"], color=line.get_color(), ls=":", lw=1)
    top = 12
    a.set_ylim(0, top)
    for h in horizon:
        for tt, v in enumerate(h["k_th"], start=1):
            if v != math.inf and v > top:
                a.annotate(f"{v}", (tt, top), xytext=(tt + 1, top - 1.2), fontsize=7, arrowprops={"arrowstyle": "->"})
    a.set_xlabel("slots left in the mission, t")
    a.set_ylabel("k_th(t): slots since the other user was seen idle")
    a.set_title("Finite mission: when the UAV leaves an idle user\n(gaps: it never leaves; dotted: T = inf)")
    a.legend(fontsize=7)
    for i, g in enumerate(gammas):
        b.plot(g["gamma"], g["b_th"], label=f"p = 1 - q = {g['p']}, n = {g['travel_slots']}", color=f"C{i}")
    b.axhline(0.5, color="grey", ls="--", lw=1)
    b.text(0.51, 0.52, "b_H = 1/2 (p = 1 - q): above it the UAV never leaves", fontsize=7, color="grey")
    b.set_ylim(0, 1)
    b.set_xlabel("discount gamma")
    b.set_ylabel("b_th, the root of eq. (39) (eq. 40)")
    b.set_title("b_th rises as gamma falls (Remark 2)")
    b.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "logs" / "remark2.png", help="the figure (PNG)")
    ap.add_argument("--json", action="store_true", help="print the curves as JSON instead of a summary")
    ap.add_argument("--sweep", type=int, default=0, metavar="WORLDS",
                    help="also count where either reading fails on this many random worlds")
    args = ap.parse_args()
    if args.sweep < 0:
        ap.error(f"--sweep must be >= 0, got {args.sweep}")
    horizon, gammas = horizon_curves(), gamma_curves()
    path = figure(horizon, gammas, args.out)
    swept = sweep(args.sweep) if args.sweep else None
    if args.json:
        print(json.dumps({"horizon": horizon, "gamma": gammas, "figure": str(path), "sweep": swept}, default=str))
        return
    if swept:
        print(json.dumps(swept, default=str, indent=1))
    for h in horizon:
        ks = ["-" if v == math.inf else str(v) for v in h["k_th"][:16]]
        print(f"{h['world']}: k_th(t = 1..16) = {' '.join(ks)}; T = inf: {h['k_th_infinite']}")
    print(f"figure: {path}")


if __name__ == "__main__":
    main()
