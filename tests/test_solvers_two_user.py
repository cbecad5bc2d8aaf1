"""The closed form (Sections 3-4, 4.5) against value iteration on the belief MDP: the oracle."""

import math

import numpy as np
import pytest

from cw_marl.model import make_world
from cw_marl.solvers import closed_form as cf
from cw_marl.solvers.belief_mdp import digit_of, memory_cap_for
from cw_marl.solvers.value_iteration import solve, two_user_thresholds


def _vi(p, q, n, gamma, reward=1.0):
    world = make_world("two_user", travel_slots=n, p=p, q=q, reward=reward)
    K = memory_cap_for(world, 1e-13)
    return solve(world, gamma, K, tolerance=1e-10)


def _draws(count, seed):
    rng = np.random.default_rng(seed)
    for i in range(count):
        n = int(rng.integers(1, 7))
        gamma = float(rng.uniform(0.5, 0.97))
        if i % 2 == 0:  # identical users
            p = float(rng.uniform(0.02, 0.48))
            q = float(rng.uniform(0.52, 0.98))
            yield [p, p], [q, q], n, gamma
        else:
            yield (rng.uniform(0.02, 0.48, 2).tolist(), rng.uniform(0.52, 0.98, 2).tolist(), n, gamma)


def test_closed_form_agrees_with_value_iteration_on_500_random_draws():
    mismatches = []
    regimes = {"always_move": 0, "wait_to_move": 0, "always_stay": 0}
    for p, q, n, gamma in _draws(500, seed=2026):
        vi = _vi(p, q, n, gamma)
        k_vi, reg_vi = two_user_thresholds(vi)
        sol = cf.solve_two_user(p, q, n, gamma)
        k_cf = [None if k == math.inf else int(k) for k in sol.k_th]
        reg_cf = [sol.regime(0), sol.regime(1)]
        for r in reg_cf:
            regimes[r] += 1
        K = vi.space.K
        vals_vi = np.array([[vi.V[c, digit_of(0, n, K), x] for x in (0, 1)] for c in (0, 1)])
        err = max(abs(vi.value_stationary() - sol.value_stationary()),
                  float(np.abs(vals_vi - sol.arrival_values).max()))
        if k_vi != k_cf or reg_vi != reg_cf or err > 1e-6:
            mismatches.append((p, q, n, gamma, k_vi, k_cf, reg_vi, reg_cf, err))
    assert not mismatches, mismatches[:5]
    assert min(regimes.values()) >= 30, regimes  # the draws exercise every regime


def test_closed_form_values_agree_along_k():
    p, q, n, gamma = 0.1, 0.9, 3, 0.9
    vi = _vi(p, q, n, gamma)
    sol = cf.solve_two_user(p, q, n, gamma)
    K = vi.space.K
    for k in range(n, 40):
        for x in (0, 1):
            assert sol.value(0, x, k) == pytest.approx(vi.V[0, digit_of(0, k, K), x], abs=1e-8)


def test_fig7_setting_numbers():
    """Fig. 7 setting (n=3, p=0.1, q=0.9, gamma=0.9): value iteration's Q-values over an idle user agree with
    the closed form of Section 4 (eqs. 6-11): the value at k = 3 and 4 slots since the other user was seen
    idle is the larger Q-value, staying is better at k = 3 and moving at k = 4 (the closed form's k_th = 4),
    and the optimum from the standard start is the same (5.46422 by both)."""
    vi = _vi(0.1, 0.9, 3, 0.9)
    sol = cf.solve_two_user(0.1, 0.9, 3, 0.9)
    K = vi.space.K
    q3 = vi.q_values(0, 0, digit_of(0, 3, K))[0]  # [stay, move]
    q4 = vi.q_values(0, 0, digit_of(0, 4, K))[0]
    assert max(q3) == pytest.approx(sol.value(0, 0, 3), abs=1e-8)
    assert max(q4) == pytest.approx(sol.value(0, 0, 4), abs=1e-8)
    assert q3[0] > q3[1] and q4[1] > q4[0] and sol.k_th == (4, 4)
    assert vi.value_stationary() == pytest.approx(sol.value_stationary(), abs=1e-8)


def test_fig4_regimes_by_travel_time():
    regimes = [cf.solve_two_user(0.1, 0.9, n, 0.9).regime(0) for n in range(1, 8)]
    assert regimes == ["always_move"] * 2 + ["wait_to_move"] * 2 + ["always_stay"] * 3


def test_printed_eq30_matches_the_always_stay_condition():
    rng = np.random.default_rng(1)
    for _ in range(300):
        p, q, n, g = rng.uniform(0.02, 0.48), rng.uniform(0.52, 0.98), int(rng.integers(1, 8)), rng.uniform(0.5, 0.97)
        bh = p / (1 - q + p)
        stay = cf.solve_two_user(p, q, n, g).regime(0) == "always_stay"
        assert stay == (bh < cf.b_hat_H_printed(p, g, n))


def test_printed_eqs_36_37_give_case_ii_values():
    rng = np.random.default_rng(2)
    for _ in range(200):
        p, q, n, g = rng.uniform(0.02, 0.48), rng.uniform(0.52, 0.98), int(rng.integers(1, 8)), rng.uniform(0.5, 0.97)
        pr = cf.TwoUserProblem.make(p, q, n, g)
        A, B = cf.threshold_values(pr, (n, n))[0]  # always move: Case II values
        assert A == pytest.approx(cf.v0_bL_printed(p, q, g, n), rel=1e-9)
        assert B == pytest.approx(cf.rho_printed(p, q, g, n) * A, rel=1e-9)


def _random_problem(rng, identical):
    n, g = int(rng.integers(1, 8)), float(rng.uniform(0.5, 0.97))
    if identical:
        p, q = float(rng.uniform(0.02, 0.48)), float(rng.uniform(0.52, 0.98))
        return [p, p], [q, q], n, g
    return rng.uniform(0.02, 0.48, 2).tolist(), rng.uniform(0.52, 0.98, 2).tolist(), n, g


def test_case_boundaries_b_hat_H_and_b_hat_L_classify_every_regime():
    rng = np.random.default_rng(3)
    for i in range(400):
        p, q, n, g = _random_problem(rng, identical=i % 2 == 0)
        sol = cf.solve_two_user(p, q, n, g)
        pr = sol.problem
        for c in (0, 1):
            u = 1 - c
            assert (sol.regime(c) == "always_stay") == (pr.b_H(u) < cf.b_hat_H(sol, c))
            if sol.regime(c) != "always_stay":
                assert (sol.regime(c) == "always_move") == (pr.b_L(u) > cf.b_hat_L(sol, c))
        if p[0] == p[1] and q[0] == q[1] and sol.regime(0) == "always_stay":  # eq. (30) assumes Case I values
            assert cf.b_hat_H(sol, 0) == pytest.approx(cf.b_hat_H_printed(p[0], g, n), rel=1e-9)


def test_printed_eq40_equals_the_derived_belief_threshold():
    rng = np.random.default_rng(4)
    checked = 0
    for _ in range(600):
        p, q, n, g = _random_problem(rng, identical=True)
        sol = cf.solve_two_user(p, q, n, g)
        if sol.regime(0) != "wait_to_move":
            continue
        A, B = sol.arrival_values[1]
        assert cf.b_th_printed(p[0], q[0], g, n, A, B) == pytest.approx(sol.b_th_raw[1], abs=1e-12)
        checked += 1
    assert checked >= 30


def test_printed_eq38_is_not_the_indifference_belief_but_classifies_case_ii_alike():
    """Documented in docs/theory.md: eq. (38) as typeset in our copy gives another number than the
    derived b-hat_L, yet the test ``b_L > b-hat_L`` it implies agreed with the exact regime on every draw."""
    rng = np.random.default_rng(5)
    diffs = []
    for _ in range(600):
        p, q, n, g = _random_problem(rng, identical=True)
        sol = cf.solve_two_user(p, q, n, g)
        printed = cf.b_hat_L_printed(p[0], q[0], g, n)
        if sol.regime(0) != "always_stay":
            assert (sol.regime(0) == "always_move") == (sol.problem.b_L(1) > printed)
        diffs.append(abs(printed - cf.b_hat_L(sol, 0)))
    print(f"eq. 38 as printed vs derived b-hat_L over {len(diffs)} draws: median gap {np.median(diffs):.3g}, "
          f"largest {np.max(diffs):.3g}")
    assert np.median(diffs) > 1e-3
