"""Upper bounds (cw_marl/bounds): each bound is at least the exact optimum (value iteration, the oracle) on
random worlds, and each piece agrees with an independent brute-force computation."""

from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from cw_marl.bounds import upper_bounds
from cw_marl.bounds.arm import solve_arms
from cw_marl.bounds.fully_observed import fully_observed_bound
from cw_marl.bounds.graph import cheapest_edge, distance_from
from cw_marl.bounds.lagrangian import THETAS, dual_values, lagrangian_bound
from cw_marl.evaluate import evaluate
from cw_marl.model import graph, line, make_world, ring
from cw_marl.policies.baselines import RoundRobin
from cw_marl.policies.index import Whittle
from cw_marl.solvers.value_iteration import solve

#: states of the capped belief MDP the random-world oracle may use, per N (keeps the test minutes, not hours)
STATE_BUDGET = {2: 4_000, 3: 60_000, 4: 300_000, 5: 500_000}
#: a draw is kept only if the oracle's cap error is at most this fraction of a lower bound on the optimum
SHARPNESS = 1e-3


# ------------------------------------------------------------------------------------ random worlds
def random_world(rng: np.random.Generator, n_users: int):
    """A line, ring or general connected graph with per-edge travel 1..3 and heterogeneous users."""
    kind = rng.choice(["line", "ring", "graph"]) if n_users >= 3 else rng.choice(["line", "ring"])
    if kind == "line":
        topo = line(n_users, [int(x) for x in rng.integers(1, 4, n_users - 1)])
    elif kind == "ring":
        topo = ring(n_users, [int(x) for x in rng.integers(1, 4, n_users if n_users > 2 else 1)])
    else:  # a random spanning tree plus extra edges, each with its own travel slots
        order = rng.permutation(n_users)
        edges = {(min(a, b), max(a, b)) for a, b in
                 ((int(order[i]), int(order[rng.integers(0, i)])) for i in range(1, n_users))}
        for a, b in itertools.combinations(range(n_users), 2):
            if rng.random() < 0.35:
                edges.add((a, b))
        topo = graph(n_users, [(a, b, int(rng.integers(1, 4))) for a, b in sorted(edges)])
    # fast-mixing users when the state space must stay small (the memory cap grows with |q - p|)
    lam_max = {2: 0.95, 3: 0.9, 4: 0.6, 5: 0.4}[n_users]
    lam = rng.uniform(0.05, lam_max, n_users)
    b_h = rng.uniform(0.05, 0.8, n_users)
    p = b_h * (1.0 - lam)
    q = p + lam
    return make_world(topo, p=[float(x) for x in p], q=[float(x) for x in q], reward=float(rng.uniform(0.5, 2.0)))


def cap_value_error(world, gamma: float, K: int) -> float:
    """Rigorous ``|V_K - V*|`` of the capped belief MDP: at an arrival the capped belief is off by at most
    ``eps = max_j |q_j - p_j|^K`` (eq. 3), times a value span of at most ``R / (1 - gamma)``, discounted
    by at least ``gamma`` and summed over the future: ``gamma eps R / (1 - gamma)^2``."""
    eps = float(np.max(world.activity.correlation)) ** K
    return gamma * eps * world.reward / (1.0 - gamma) ** 2


def oracle_cap(world, gamma: float, n_users: int) -> int:
    """The smallest cap whose value error is below 1e-4 of ``R / (1 - gamma)``, within the state budget."""
    n_min = int(world.topology.travel.max()) + 1
    K = n_min
    while (cap_value_error(world, gamma, K) > 1e-4 * world.reward / (1 - gamma)
           and n_users * 2 * (2 * (K + 1) - 1) ** (n_users - 1) <= STATE_BUDGET[n_users]):
        K += 1
    return K


def world_draws(count: int, seed: int, sizes=(0.4, 0.4, 0.14, 0.06)):
    """``count`` random worlds with N = 2..5 drawn with probabilities ``sizes``; gamma in [0.8, 0.99]
    (at most 0.95 for N = 4 and 0.85 for N = 5, where the oracle's state budget allows only short caps)."""
    rng = np.random.default_rng(seed)
    ns = rng.choice([2, 3, 4, 5], size=count, p=list(sizes))
    for i, n_users in enumerate(ns):
        gamma_max = {2: 0.99, 3: 0.99, 4: 0.95, 5: 0.9}[int(n_users)]
        while True:  # redraw until the oracle is sharp: cap error <= SHARPNESS x (always stay's return)
            world = random_world(rng, int(n_users))
            gamma = float(rng.uniform(0.8, gamma_max))
            stay = world.reward * world.activity.b_H[0] / (1 - gamma)  # <= the optimum
            if cap_value_error(world, gamma, oracle_cap(world, gamma, world.n_users)) <= SHARPNESS * stay:
                break
        yield i, world, gamma


pytestmark = pytest.mark.usefixtures("one_numba_thread")  # tests/conftest.py


def check_bounds_above_optimum(count: int, seed: int, **draws) -> list[dict]:
    rows = []
    for i, world, gamma in world_draws(count, seed, **draws):
        K = oracle_cap(world, gamma, world.n_users)
        sol = solve(world, gamma, K, tolerance=1e-6)
        # value iteration starts at 0 and only increases, so its value is below the capped optimum; the
        # cap moves that optimum by at most cap_value_error: `lower` is a lower bound on the true optimum
        lower = sol.value_stationary() - cap_value_error(world, gamma, K)
        ub = upper_bounds(world, gamma, full_max_users=5)
        row = {"draw": i, "n": world.n_users, "topology": world.topology.name, "gamma": gamma, "K": K,
               "optimum": sol.value_stationary(), "lower": lower, **ub["bounds"], "upper_bound": ub["upper_bound"]}
        rows.append(row)
        for name, value in ub["bounds"].items():
            assert value >= lower - 1e-9, (name, row, world.env_kwargs())
    return rows


def test_every_bound_is_above_the_exact_optimum_on_random_worlds_fast_subset():
    rows = check_bounds_above_optimum(12, seed=1, sizes=(0.5, 0.5, 0.0, 0.0))
    assert len(rows) == 12
    # the travel-aware relaxation is the tighter Lagrangian bound on every draw
    assert all(r["whittle_travel"] <= r["whittle"] + 1e-9 for r in rows)


@pytest.mark.slow
def test_every_bound_is_above_the_exact_optimum_on_200_random_worlds():
    rows = check_bounds_above_optimum(200, seed=2026)
    kinds = {(r["topology"], r["n"]) for r in rows}
    assert {"line", "ring", "graph"} <= {k for k, _ in kinds}
    assert {2, 3, 4, 5} <= {n for _, n in kinds}
    gaps = np.array([(r["upper_bound"] - r["optimum"]) / r["optimum"] for r in rows])
    print(f"\n200 worlds: gap (bound - optimum) / optimum: median {np.median(gaps):.4f}, max {gaps.max():.4f}")


# -------------------------------------------------------------------------- independent brute force
def arm_by_value_iteration(p, q, R, gamma, lam, dep, arr, gap, k_max=800):
    """The arm's Bellman equation with explicit away states (u, k), k < k_max (k_max: gamma^k_max ~ 0)."""
    b_h = p / (1 - (q - p))
    k = np.arange(k_max)
    Tk = np.stack([b_h + (q - p) ** k * (0 - b_h), b_h + (q - p) ** k * (1 - b_h)])  # [u, k]
    H = np.zeros(2)
    A = np.zeros((2, k_max))  # value of being away at (u, k), before deciding to arrive
    for _ in range(20_000):
        arrive = -lam * arr + (1 - Tk) * H[0] + Tk * H[1]
        wait = np.concatenate([gamma * A[:, 1:], np.zeros((2, 1))], axis=1)
        A_new = np.where(k >= gap, np.maximum(arrive, wait), wait)
        stay = np.array([0.0, R]) - lam + gamma * np.array([(1 - p) * H[0] + p * H[1], (1 - q) * H[0] + q * H[1]])
        leave = -lam * dep + gamma * A_new[:, 1]  # the slot after the departure is k = 1
        H_new = np.maximum(stay, leave)
        done = max(np.abs(H_new - H).max(), np.abs(A_new - A).max()) < 1e-13
        H, A = H_new, A_new
        if done:
            break
    return H


@pytest.mark.parametrize("p,q,gamma,gap,n", [(0.2, 0.8, 0.9, 4, 2), (0.05, 0.6, 0.95, 2, 1), (0.3, 0.9, 0.8, 6, 3),
                                             (0.01, 0.97, 0.97, 2, 1), (0.4, 0.5, 0.9, 1, 1)])
def test_arm_values_match_value_iteration_over_explicit_away_states(p, q, gamma, gap, n):
    for lam in (0.0, 0.1, 0.3, 0.45, 0.7, 1.2):
        for theta in (0.0, 0.5, 1.0):
            dep = theta * (1 - gamma ** n) / (1 - gamma)
            arr = (1 - theta) * (gamma ** -n - 1) / (1 - gamma)
            sol = solve_arms(p, q, 1.0, gamma, lam, dep, arr, gap)
            ref = arm_by_value_iteration(p, q, 1.0, gamma, lam, dep, arr, gap)
            np.testing.assert_allclose(sol.H, ref, atol=1e-8, err_msg=f"lam={lam} theta={theta}")
            assert np.all(sol.H >= ref - 1e-12)  # an upper bound on the arm's value, never below it


def fully_observed_brute_force(world, gamma):
    """Value iteration with explicit 2^N x 2^N transition matrices (small N), started from 0."""
    N = world.n_users
    p, q = world.activity.p, world.activity.q
    xs = np.array(list(itertools.product([0, 1], repeat=N)))

    def P(s):
        M = np.ones((len(xs), len(xs)))
        for i in range(N):
            b = p[i] / (1 - (q[i] - p[i]))
            act = b + (q[i] - p[i]) ** s * (xs[:, i] - b)  # T^s(x_i), eq. 3
            M *= np.where(xs[None, :, i] == 1, act[:, None], 1 - act[:, None])
        return M

    travel = world.topology.travel
    Ps = {s: P(s) for s in {1, *travel[travel > 0].tolist()}}
    V = np.zeros((N, len(xs)))
    for _ in range(5000):
        new = np.empty_like(V)
        for z in range(N):
            best = world.reward * xs[:, z] + gamma * Ps[1] @ V[z]
            for j in np.flatnonzero(travel[z] > 0):
                best = np.maximum(best, gamma ** travel[z, j] * Ps[int(travel[z, j])] @ V[j])
            new[z] = best
        if np.abs(new - V).max() < 1e-12:
            V = new
            break
        V = new
    b_h = world.activity.b_H
    pi = np.prod(np.where(xs == 1, b_h, 1 - b_h), axis=1)
    return float(pi @ V[0])


@pytest.mark.parametrize("seed", range(4))
def test_fully_observed_value_matches_explicit_matrices(seed):
    rng = np.random.default_rng(seed)
    world = random_world(rng, 3 + seed % 2)
    gamma = 0.85 + 0.03 * seed
    fo = fully_observed_bound(world, gamma, tolerance=1e-10)
    ref = fully_observed_brute_force(world, gamma)
    assert fo.iterate == pytest.approx(ref, abs=1e-8)
    assert fo.value >= ref - 1e-12


def test_graph_helpers():
    topo = line(4, [1, 3, 2])
    np.testing.assert_array_equal(cheapest_edge(topo), [1, 1, 2, 2])
    np.testing.assert_array_equal(distance_from(topo, [0]), [0, 1, 4, 6])
    np.testing.assert_array_equal(distance_from(ring(6, 2), [0, 3]), [0, 2, 2, 0, 2, 2])


# ------------------------------------------------------------------------------------ properties
def test_dual_is_convex_in_lambda_and_the_bound_is_its_minimum():
    world = make_world("ring", 5, 2, [0.3, 0.05] * 2 + [0.3], [0.9, 0.6] * 2 + [0.9])
    lam = np.linspace(0, 1, 201)
    for theta in THETAS:
        B, _ = dual_values(world, 0.9, lam, np.array([theta]))
        second = B[0, :-2] - 2 * B[0, 1:-1] + B[0, 2:]
        assert np.all(second >= -1e-9)  # convex (a sum of suprema of affine functions of lambda)
        assert lagrangian_bound(world, 0.9).value <= B.min() + 1e-12


def test_bound_of_a_world_the_optimum_is_known_in_closed_form():
    # two hot users 4 slots apart: staying over the start user forever earns b_H / (1 - gamma) = 7.5 and
    # is optimal (value iteration); the bounds must not be below it, and the travel one is exactly there
    world = make_world("ring", 4, 2, [0.3, 0.05, 0.3, 0.05], [0.9, 0.6, 0.9, 0.6])
    out = upper_bounds(world, 0.9)
    assert out["upper_bound"] >= 7.5 - 1e-9
    assert out["bounds"]["fully_observed"] == pytest.approx(7.5, abs=1e-6)


@pytest.mark.slow  # about 30 s here: in make test, not in make test-fast
def test_bounds_above_monte_carlo_returns_at_large_n_and_with_two_uavs():
    # no exact optimum here: every policy's return (Monte Carlo, 3 CIs) must stay below the bound
    for world in (make_world("ring", 32, 2, [0.3, 0.05] * 16, [0.9, 0.6] * 16),
                  make_world("line", 16, [1, 2] * 7 + [1], 0.1, 0.9),
                  make_world("ring", 6, 2, 0.2, 0.8, n_uavs=2)):
        ub = upper_bounds(world, 0.9)["upper_bound"]
        for policy in (RoundRobin(), Whittle(0.9)):
            ev = evaluate(world, policy, 0.9, episodes=512, seed=3)
            assert ev.mean_return - 3 * ev.ci95 <= ub, (policy.name, ev.mean_return, ub)


@pytest.mark.slow  # about 30 s here: in make test, not in make test-fast
def test_bound_at_128_users_has_the_json_keys_and_refuses_bad_flags():
    cmd = [sys.executable, "-m", "cw_marl.cli", "bound", "--topology", "ring", "--n-users", "128", "--p", "0.2",
           "--q", "0.8", "--travel-slots", "2", "--gamma", "0.9", "--json"]
    out = json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout)
    assert {"upper_bound", "bounds", "seconds"} <= set(out)
    assert out["upper_bound"] == min(out["bounds"].values())
    assert math.isfinite(out["upper_bound"]) and out["upper_bound"] > 0
    # two-sided on this world: round robin, whose return is a lower bound on the optimum, is under the bound
    # (valid) and within 3% of it (tight: on homogeneous rings the bound is near round robin's return, at
    # N = 32 it is 5.3362 against 5.328, docs/RESULTS.md)
    from cw_marl.evaluate import evaluate
    from cw_marl.model import make_world
    from cw_marl.policies.baselines import RoundRobin

    rr = evaluate(make_world("ring", 128, 2, 0.2, 0.8), RoundRobin(k_th=0, tie_break="low"), 0.9, episodes=2000,
                  seed=0)
    assert rr.mean_return - 3 * rr.ci95 <= out["upper_bound"] <= 1.03 * (rr.mean_return + rr.ci95), (rr, out)
    for bad, field in ((["--gamma", "1.5"], "gamma"), (["--full-max-users", "40"], "full_max_users")):
        res = subprocess.run(cmd[:-3] + bad, capture_output=True, text=True)
        assert res.returncode == 2 and field in res.stderr and len(res.stderr.strip().splitlines()) == 1
