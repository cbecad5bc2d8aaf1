"""Section 5 of the paper from our learner, beside the exact answer: Figs. 7-9, Tables 2-3, and the
10-seed study of the two learning-rate schedules. Every return is exact (policy evaluation of the learned
greedy table on the belief MDP), not a Monte Carlo estimate."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cw_marl.learners import thresholds as th
from cw_marl.learners.tabular import TabularConfig, TabularQLearner, train_independent
from cw_marl.learners.tabular_policy import TabularPolicy, exact_return
from cw_marl.model import make_world
from cw_marl.policies.optimal import TablePolicy
from cw_marl.solvers.api import default_memory_cap
from cw_marl.solvers.belief_mdp import BeliefStateSpace, digit_of
from cw_marl.solvers.closed_form import solve_two_user
from cw_marl.solvers.value_iteration import solve
from cw_marl.viz.plotting import finish, new_figure

GAMMA = 0.9


def _train(world, configs, updates, workers=2):
    learners = [TabularQLearner(world, c) for c in configs]
    train_independent(learners, updates, workers=workers)
    return learners


def _k(k):
    return "never" if k is None or k == math.inf else str(int(k))


# ----------------------------------------------------------------------------- Fig. 7
def fig7(out: Path, updates: int) -> str:
    world = make_world("two_user", travel_slots=3, p=0.1, q=0.9)
    K_vi = default_memory_cap(world)
    opt = solve(world, GAMMA, K_vi, tolerance=1e-10)
    n = 3
    ks = list(range(n, 40))
    beliefs = [float(world.activity.forward(0.0, k, user=1)) for k in ks] + [0.5]
    digits = [int(digit_of(0, k, K_vi)) for k in ks] + [BeliefStateSpace(world, K_vi).stationary]
    v_opt = [opt.V[0, d, 0] for d in digits]
    caps = [4, 8, 12, 16]
    fig, ax = new_figure()
    ax.plot(beliefs, v_opt, "k-", lw=2, label="optimal (value iteration)")
    rows = []
    for sched, style in (("paper", "--"), ("robust", ":")):
        learners = _train(world, [TabularConfig(memory_cap=K, lr_schedule=sched, seed=0) for K in caps], updates)
        for K, learner in zip(caps, learners, strict=True):
            ev = exact_return(world, GAMMA, learner.greedy(), K, solver_cap=K_vi)
            v = [ev.V[0, d, 0] for d in digits]
            ax.plot(beliefs, v, style, label=f"Q-learning K={K} ({sched})")
            k_th = th.two_user_k_th(th.table_decider(world, learner.greedy(), K), n, K)
            rows.append((sched, K, k_th, ev.value_stationary(), float(np.max(np.array(v_opt) - np.array(v)))))
    finish(fig, ax, out / "fig7_return_vs_belief.png",
           "initial belief b of the uncovered user (covered user idle)",
           "expected discounted return",
           "Fig. 7: n=3, p=0.1, q=0.9, $\\gamma$=0.9, $\\epsilon$=0.5", legend_size=7)
    v_star = opt.value_stationary()
    lines = [f"Optimum from the standard start: {v_star:.4f}; exact `k_th` = 4 for both users.", "",
             "| schedule | K | learned k_th | return from the standard start (exact) | % of optimum | "
             "largest gap over b |", "|---|---|---|---|---|---|"]
    for sched, K, k_th, v, gap in rows:
        lines.append(f"| {sched} | {K} | {k_th} | {v:.4f} | {100 * v / v_star:.2f} | {gap:.4f} |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- Fig. 8
def fig8(out: Path, updates: int) -> str:
    world = make_world("two_user", travel_slots=2, p=0.1, q=0.9)
    K_vi = default_memory_cap(world)
    v_star = solve(world, GAMMA, K_vi, tolerance=1e-10).value_stationary()
    caps = [4, 8, 12]
    checkpoints = np.unique(np.geomspace(1e4, updates, 14).astype(np.int64))
    fig, ax = new_figure()
    ax.axhline(v_star, color="k", lw=2, label="optimal")
    table = {}
    for sched, style in (("paper", "-"), ("robust", "--")):
        learners = [TabularQLearner(world, TabularConfig(memory_cap=K, lr_schedule=sched, seed=0)) for K in caps]
        curves = {K: [] for K in caps}
        done = 0
        for c in checkpoints:
            train_independent(learners, int(c - done))
            done = int(c)
            for K, learner in zip(caps, learners, strict=True):
                curves[K].append(exact_return(world, GAMMA, learner.greedy(), K, solver_cap=K_vi).value_stationary())
        for K in caps:
            ax.semilogx(checkpoints, curves[K], style, marker=".", label=f"K={K} ({sched})")
            table[(sched, K)] = curves[K]
    finish(fig, ax, out / "fig8_convergence.png",
           "Q-updates (all streams)",
           "greedy policy's expected discounted return (exact)",
           "Fig. 8: convergence, n=2, p=0.1, q=0.9, $\\gamma$=0.9", legend_size=7, ncol=2)
    picks = [i for i, c in enumerate(checkpoints) if c in (checkpoints[0], checkpoints[len(checkpoints) // 3],
                                                         checkpoints[2 * len(checkpoints) // 3], checkpoints[-1])]
    head = " | ".join(f"{int(checkpoints[i]):,}" for i in picks)
    lines = [f"Optimum {v_star:.4f}.", "", f"| schedule | K | {head} |", "|---|---|" + "---|" * len(picks)]
    for (sched, K), curve in table.items():
        lines.append(f"| {sched} | {K} | " + " | ".join(f"{curve[i]:.4f}" for i in picks) + " |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- 10 seeds
def seeds_study(out: Path, paper_updates: int, robust_updates: int, seeds: int = 10) -> str:
    world = make_world("two_user", travel_slots=3, p=0.1, q=0.9)
    K = 12
    K_vi = default_memory_cap(world)
    v_star = solve(world, GAMMA, K_vi, tolerance=1e-10).value_stationary()
    rows = []
    for sched, updates in (("paper", paper_updates), ("robust", robust_updates)):
        learners = _train(world, [TabularConfig(memory_cap=K, lr_schedule=sched, seed=s) for s in range(seeds)],
                          updates)
        for s, learner in enumerate(learners):
            g = learner.greedy()
            k_th = th.two_user_k_th(th.table_decider(world, g, K), 3, K)
            v = exact_return(world, GAMMA, g, K, solver_cap=K_vi).value_stationary()
            # "never leaves the start user": over idle A with B never seen (table state (0, K)) it stays
            never_leaves = bool(g[0, 2 * (K - 1), 0] == 0)
            rows.append((sched, updates, s, k_th, v, never_leaves))
    lines = [f"Fig. 7 setting, K = 12, optimum {v_star:.4f}, exact k_th = [4, 4]. Returns by exact policy "
             "evaluation.", "", "| schedule | updates | seed | learned k_th | return | % of optimum | never leaves "
             "the start user |", "|---|---|---|---|---|---|---|"]
    for sched, updates, s, k_th, v, nl in rows:
        lines.append(f"| {sched} | {updates:.0e} | {s} | {k_th} | {v:.4f} | {100 * v / v_star:.2f} | {nl} |")
    for sched in ("paper", "robust"):
        r = [x for x in rows if x[0] == sched]
        exact4 = sum(x[3] == [4, 4] for x in r)
        within1 = sum(all(k is not None and abs(k - 4) <= 1 for k in x[3]) for x in r)
        worst = min(x[4] for x in r) / v_star
        lines.append("")
        lines.append(f"**{sched}**: k_th = [4, 4] in {exact4}/{len(r)} seeds; every k_th within one of 4 in "
                     f"{within1}/{len(r)}; {sum(x[5] for x in r)} never leave the start user; worst return "
                     f"{100 * worst:.2f}% of the optimum.")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- Section 4.5, learned
def non_identical_grid(updates: int) -> str:
    """The two thresholds of Section 4.5 learned on a grid of q^B (q^A = 0.8, p = 1 - q, n = 2)."""
    qbs = [0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95]
    worlds = [make_world("two_user", travel_slots=2, p=[0.2, 1 - qb], q=[0.8, qb]) for qb in qbs]
    learners = [TabularQLearner(w, TabularConfig(memory_cap=12, lr_schedule="robust", seed=0)) for w in worlds]
    train_independent(learners, updates)
    lines = ["| q^B | learned k_th over idle A, idle B (robust, K = 12) | exact (closed form) | return % of optimum |",
             "|---|---|---|---|"]
    agree = 0
    for qb, w, learner in zip(qbs, worlds, learners, strict=True):
        g = learner.greedy()
        learned = th.two_user_k_th(th.table_decider(w, g, 12), 2, 12)
        exact = [None if k == math.inf else int(k) for k in solve_two_user([0.2, 1 - qb], [0.8, qb], 2, GAMMA).k_th]
        # the exact k_th may exceed the table's cap K = 12: then the table can only say "never (within K)"
        exact_in_cap = [k if (k is not None and k <= 12) else None for k in exact]
        agree += learned == exact_in_cap
        v = exact_return(w, GAMMA, g, 12).value_stationary()
        v_star = solve(w, GAMMA, default_memory_cap(w), tolerance=1e-10).value_stationary()
        lines.append(f"| {qb} | {learned} | {exact} | {100 * v / v_star:.2f} |")
    lines.append("")
    lines.append(f"Learned thresholds equal the exact ones (within the cap) at {agree} of {len(qbs)} grid points.")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- Tables 2-3
TABLES_NOTE = """**Learned vs exact.** Compare the columns: our learner lands close to the paper's *learned*
numbers, while the exact optimum (value iteration, memory cap 40, cap error below 1e-9) differs. Over
idle A the optimal rule depends on k_B alone (its k_B threshold is the two-user k_th whatever k_C is: the
exact staircase is flat, and its "k_C^th" is just the smallest reachable k_C, 2n = 4); over idle B the
optimal rule moves toward C soon after arrival. The dependence on k_C in the learned tables most likely
sits in states the epsilon-greedy streams rarely visit (over A with C seen recently; over B with C only a
little older than A), where Q-values keep their early bias; the last column of Table 2 shows what it
costs in return."""


def tables23(updates: int) -> str:
    qs = [0.78, 0.79, 0.80, 0.81]
    K = 12
    lines2 = ["| q | learned {k_B^th, k_C^th} (robust) | exact {k_B^th, k_C^th} (value iteration) | paper | "
              "two users: exact k_th | paper | learned return, % of optimum |", "|---|---|---|---|---|---|---|"]
    lines3 = ["| q | learned k_C^th (robust) | exact k_C^th | moves toward the older neighbour (exact) | paper | "
              "two users: exact k_th |", "|---|---|---|---|---|---|"]
    paper2 = {0.78: "{3, 9}", 0.79: "{3, 5}", 0.80: "{2, 8}", 0.81: "{2, 4}"}
    paper_two = {0.78: 4, 0.79: 4, 0.80: 3, 0.81: 3}
    worlds = [make_world("line", 3, 2, 1 - q, q) for q in qs]
    learners = []
    for w in worlds:
        learners.append(TabularQLearner(w, TabularConfig(memory_cap=K, lr_schedule="robust", seed=0)))
    train_independent(learners, updates)
    for q, w, learner in zip(qs, worlds, learners, strict=True):
        exact = solve(w, GAMMA, 40, tolerance=1e-9)
        dl = th.table_decider(w, learner.greedy(), K)
        de = th.solution_decider(exact)
        la, ea = th.line3_above_a(dl, 2, K), th.line3_above_a(de, 2, 30)
        lb, eb = th.line3_above_b(dl, 2, K), th.line3_above_b(de, 2, 30)
        two = solve_two_user(1 - q, q, 2, GAMMA).k_th[0]
        ratio = exact_return(w, GAMMA, learner.greedy(), K, solver_cap=40).value_stationary() / exact.value_stationary()
        lines2.append(f"| {q} | {{{_k(la['k_B_th'])}, {_k(la['k_C_th'])}}} | {{{_k(ea['k_B_th'])}, "
                      f"{_k(ea['k_C_th'])}}} | {paper2[q]} | {_k(two)} | {paper_two[q]} | {100 * ratio:.2f} |")
        lines3.append(f"| {q} | {_k(lb['k_C_th'])} | {_k(eb['k_C_th'])} | {eb['moves_toward_older']:.2f} | 6 | "
                      f"{_k(two)} |")
    return ("### Table 2: line A-B-C, UAV over idle A (n = 2, gamma = 0.9, p = 1 - q, K = 12)\n\n"
            "Moves to B once k_B >= k_B^th and k_C >= k_C^th (the corner of the staircase; exact with cap 40).\n\n"
            + "\n".join(lines2) + "\n\n### Table 3: UAV over idle B, C seen longer ago than A\n\n"
            "k_C^th: the smallest k_C (> k_A) at which it moves to C.\n\n" + "\n".join(lines3)
            + "\n\n" + TABLES_NOTE)


# ----------------------------------------------------------------------------- Fig. 9
def _waits(world, policy, episodes=512, slots=300):
    """Fig. 9's k-hat from simulation: for each departure from an idle user, the consecutive idle slots the
    UAV stayed over it first (0 = left at once). Returns (all departures, departures from a user that was
    already idle on arrival): the second is the waiting threshold the paper describes."""
    from cw_marl.core import BatchedCore

    core = BatchedCore(world, episodes, np.random.default_rng(0))
    policy.reset(core)
    waiting = np.zeros(episodes, dtype=np.int64)
    since_arrival = np.ones(episodes, dtype=bool)  # the current idle stretch began on arrival
    all_waits: list[int] = []
    arrival_waits: list[int] = []
    for _ in range(slots):
        a = policy.act(core)
        hovering = core.remaining[:, 0] == 0
        idle = core.covered[:, 0] == 0
        leave = hovering & (a[:, 0] != core.position[:, 0])
        all_waits.extend(waiting[leave & idle].tolist())
        arrival_waits.extend(waiting[leave & idle & since_arrival].tolist())
        since_arrival = np.where(hovering & ~idle, False, since_arrival)
        since_arrival = np.where(~hovering | leave, True, since_arrival)
        waiting = np.where(hovering & idle & ~leave, waiting + 1, 0)
        core.step(a)
    return np.array(all_waits), np.array(arrival_waits)


def fig9(out: Path, updates: int) -> str:
    K = 12
    qs = [0.8, 0.9]
    Ns_exact = [2, 3, 4, 5, 6]
    Ns_learn = [3, 4]
    fig, ax = new_figure()
    lines = ["| q | N | exact: median wait, user idle on arrival (slots) | learned | exact: median wait, all "
             "departures | exact: moves toward older neighbour | learned |", "|---|---|---|---|---|---|---|"]
    for q in qs:
        med_exact, med_learn = [], []
        for N in Ns_exact:
            w = make_world("ring", N, 2, 1 - q, q)
            K_vi = default_memory_cap(w) if N == 2 else (K if N <= 5 else 8)
            sol = solve(w, GAMMA, K_vi, tolerance=1e-7)
            we_all, we = _waits(w, TablePolicy(sol))
            med_exact.append(float(np.median(we)) if we.size else np.nan)
            older = "-" if N == 2 else f"{th.ring_rule(th.solution_decider(sol), w, K_vi)['moves_toward_older']:.2f}"
            row = [f"{med_exact[-1]:.0f}", "-", f"{np.median(we_all):.0f}" if we_all.size else "-", older, "-"]
            if N in Ns_learn:
                learner = _train(w, [TabularConfig(memory_cap=K, lr_schedule="robust", seed=0)], updates)[0]
                _, wl = _waits(w, TabularPolicy(w, learner.greedy(), K))
                med_learn.append(float(np.median(wl)) if wl.size else np.nan)
                rule_l = th.ring_rule(th.table_decider(w, learner.greedy(), K), w, K)
                row[1] = f"{med_learn[-1]:.0f}"
                row[4] = f"{rule_l['moves_toward_older']:.2f}" if rule_l["moves_toward_older"] is not None else "-"
            lines.append(f"| {q} | {N} | " + " | ".join(row) + " |")
        ax.plot(Ns_exact, med_exact, "o-", label=f"exact, q = 1-p = {q}")
        ax.plot(Ns_learn, med_learn, "x--", label=f"Q-learning K=12, q = {q}")
    finish(fig, ax, out / "fig9_ring_wait.png",
           "number of users on the ring",
           "median wait before moving, user idle on arrival (slots)",
           "Fig. 9: ring, n=2, $\\gamma$=0.9, p=1-q", legend_size=7)
    return "\n".join(lines)


def tabular_section(out: Path, quick: bool = False) -> str:
    out.mkdir(parents=True, exist_ok=True)
    scale = 0.05 if quick else 1.0
    parts = {
        "f7": lambda: fig7(out, int(2e8 * scale)),
        "f8": lambda: fig8(out, int(1e8 * scale)),
        "seeds": lambda: seeds_study(out, int(1e8 * scale), int(1e9 * scale)),
        "grid": lambda: non_identical_grid(int(2e8 * scale)),
        "t23": lambda: tables23(int(5e8 * scale)),
        "f9": lambda: fig9(out, int(5e8 * scale)),
    }
    done = {}
    for name, make in tqdm(parts.items(), desc="tabular figures", unit="part", disable=None):
        done[name] = make()
    f7, f8, seeds, grid, t23, f9 = (done[k] for k in parts)
    return f"""## Refined tabular Q-learning (Section 5)

Made by `cw-marl figures` ({'quick mode: 1/20 of the updates' if quick else 'full run'}). The learner is
Algorithm 1 on 4,096 parallel streams of the batched core (`cw_marl/learners/tabular.py`); every return
below is the exact expected discounted return of the learned greedy table (policy evaluation on the belief
MDP), not a Monte Carlo estimate.

### Fig. 7: return vs the initial belief of the uncovered user

![Fig. 7](figures/fig7_return_vs_belief.png)

{f7}

### Fig. 8: convergence (n = 2)

![Fig. 8](figures/fig8_convergence.png)

{f8}

### The two learning-rate schedules on 10 seeds (Fig. 7 setting)

{seeds}

### Non-identical users (Section 4.5): the two thresholds learned on a grid of q^B

q^A = 0.8, p^A = 0.2, p^B = 1 - q^B, n = 2, gamma = 0.9; 2e8 updates per point (1e7 in quick mode).

{grid}

{t23}

### Fig. 9: ring, waiting time over an idle user vs number of users

Fig. 9's quantity is the wait over an idle user (`k-hat`), not the `k` of the thresholds above; we measure
it by simulating the policy from the standard start (512 copies, 300 slots): the median wait before
leaving a user that was idle when the UAV arrived (the paper's threshold), and over all departures from
idle users (after a user that was served turns idle the UAV usually leaves at once).

![Fig. 9](figures/fig9_ring_wait.png)

{f9}
"""
