"""Two users with a finite mission (Remark 2): backward induction against an independent recursion, its
limit against the closed form, and the direction of the thresholds."""

from functools import cache

import numpy as np
import pytest

from cw_marl.solvers.closed_form import INF, solve_two_user
from cw_marl.solvers.finite_horizon import horizon_for, solve_finite_horizon


def brute_force(p, q, n, gamma, reward=1.0):
    """The finite-horizon optimum by plain recursion on float beliefs (no memory table, no ageing index):
    ``V(t, c, x, b)``, ``b`` the belief about the other user, moved one slot at a time by ``p + lam b``."""
    p = (p, p) if np.isscalar(p) else tuple(p)
    q = (q, q) if np.isscalar(q) else tuple(q)

    def step(c, b):
        return p[c] + (q[c] - p[c]) * b

    @cache
    def V(t, c, x, b):
        return 0.0 if t <= 0 else max(stay(t, c, x, b), move(t, c, x, b))

    def stay(t, c, x, b):
        a = q[c] if x else p[c]
        nb = step(1 - c, b)
        return reward * x + gamma * ((1 - a) * V(t - 1, c, 0, nb) + a * V(t - 1, c, 1, nb))

    def move(t, c, x, b):
        if t <= n:
            return 0.0
        there, left = b, float(x)
        for _ in range(n):
            there, left = step(1 - c, there), step(c, left)
        return gamma**n * ((1 - there) * V(t - n, 1 - c, 0, left) + there * V(t - n, 1 - c, 1, left))

    return V, stay, move


WORLDS = [(0.2, 0.8, 2, 0.9), (0.1, 0.9, 3, 0.95), ((0.3, 0.1), (0.8, 0.95), 1, 0.9),
          (0.0937755, 0.8974286, 3, 0.954951)]


@pytest.mark.parametrize("p, q, n, gamma", WORLDS)
def test_backward_induction_equals_the_plain_recursion(p, q, n, gamma):
    T = 14
    fh = solve_finite_horizon(p, q, n, gamma, T)
    V, stay, move = brute_force(p, q, n, gamma)
    bh = [fh.problem.b_H(c) for c in (0, 1)]
    for t in range(T + 1):
        for c in (0, 1):
            for x in (0, 1):
                # never seen (b_H) and seen idle / active k slots ago
                assert fh.value(t, c, x) == pytest.approx(V(t, c, x, bh[1 - c]), abs=1e-12)
                for seen in (0, 1):
                    for k in range(n, n + T + 1):
                        lam = fh.problem.lam(1 - c)
                        b = bh[1 - c] + lam**k * (seen - bh[1 - c])
                        assert fh.value(t, c, x, k, seen) == pytest.approx(V(t, c, x, b), abs=1e-10)
                        if seen == 0 and x == 0:
                            assert bool(fh.move[t, c, 0, 0, k]) == (move(t, c, 0, b) > stay(t, c, 0, b))


@pytest.mark.parametrize("p, q, n, gamma", WORLDS)
def test_the_finite_horizon_value_converges_to_the_closed_form(p, q, n, gamma):
    """``0 <= V - V^T <= gamma^T R / (1 - gamma)``; at the horizon of ``horizon_for(gamma, 1e-7)`` the start
    value is the closed form's (eqs. 23-47) to 1e-6, and so are the thresholds."""
    exact = solve_two_user(p, q, n, gamma)
    T = horizon_for(gamma, 1e-7)
    fh = solve_finite_horizon(p, q, n, gamma, T)
    v = exact.value_stationary()
    for t in (1, 5, 20, T // 2, T):
        gap = v - fh.value_stationary(t)
        assert -1e-9 <= gap <= gamma**t / (1 - gamma) + 1e-9
    assert abs(fh.value_stationary() - v) <= 1e-6
    assert tuple(fh.k_th(T, c) for c in (0, 1)) == exact.k_th
    # and every memory state, not only the start
    for c in (0, 1):
        for x in (0, 1):
            for k in (n, n + 1, n + 5, INF):
                assert fh.value(T, c, x, k) == pytest.approx(exact.value(c, x, k), abs=1e-6)


def test_remark_2_less_time_left_never_makes_the_uav_leave_sooner_except_near_the_end():
    """Remark 2: with less time left the UAV is less likely to move (k_th(t) rises as t falls). It holds for
    the paper's Fig. 4 users at every t; and with t <= n it never moves (the flight would land after the end).
    It does not hold everywhere: for sticky users 3 slots apart the UAV leaves at once (k_th = n = 3) with
    6 or 7 slots left, but waits to k_th = 4 with 8 or more (the recursion of brute_force agrees). Near the
    end a flight must start early enough to be worth its landing. docs/theory.md section 7 has the sweep."""
    fig4 = solve_finite_horizon(0.2, 0.8, 2, 0.9, 200)
    ks = [fig4.k_th(t, 0) for t in range(1, 201)]
    assert all(a >= b for a, b in zip(ks, ks[1:], strict=False))          # non-increasing in the time left
    assert ks[:2] == [INF, INF] and ks[-1] == solve_two_user(0.2, 0.8, 2, 0.9).k_th[0]
    n = 3
    odd = solve_finite_horizon(0.0937755, 0.8974286, n, 0.954951, 40)
    assert [odd.k_th(t, 0) for t in range(1, 11)] == [INF, INF, INF, INF, 5, 3, 3, 4, 4, 4]
    V, stay, move = brute_force(0.0937755, 0.8974286, n, 0.954951)
    b3 = odd.problem.beta(1, 3)
    assert move(6, 0, 0, b3) > stay(6, 0, 0, b3) and move(8, 0, 0, b3) < stay(8, 0, 0, b3)


def test_remark_2_the_belief_threshold_rises_as_gamma_falls_for_identical_users():
    """The remark's second reading: b_th of eq. (40) rises as gamma falls. On 200 random identical-user
    worlds, 40 discounts each, the closed form's b_th never falls as gamma falls (beyond 1e-12). With
    non-identical users it can, by a little (docs/theory.md section 7)."""
    rng = np.random.default_rng(11)
    gammas = np.linspace(0.5, 0.97, 40)
    for _ in range(200):
        p, q, n = float(rng.uniform(0.02, 0.45)), float(rng.uniform(0.55, 0.98)), int(rng.integers(1, 6))
        sols = [solve_two_user(p, q, n, float(g)) for g in gammas]
        for b in ([s.b_th_raw[1] for s in sols], [s.b_th[1] for s in sols]):  # eq. (40) and footnote 2's clip
            assert all(hi <= lo + 1e-12 for lo, hi in zip(b, b[1:], strict=False)), (p, q, n)


def test_bad_horizon_and_state_are_refused_by_name():
    with pytest.raises(ValueError, match="horizon"):
        solve_finite_horizon(0.2, 0.8, 2, 0.9, 0)
    fh = solve_finite_horizon(0.2, 0.8, 2, 0.9, 5)
    with pytest.raises(ValueError, match="t must be"):
        fh.value(6, 0, 0)
    with pytest.raises(ValueError, match="k must be"):
        fh.value(3, 0, 0, k=0)
    with pytest.raises(ValueError, match="k \\+ t must be <= n \\+ 2T = 12"):
        fh.value(3, 0, 0, k=10)
    for call, field in ((lambda: fh.value(3, 2, 0), "c must be"), (lambda: fh.value(3, 0, 0, k=3, seen=2), "seen"),
                        (lambda: fh.k_th(3, -1), "c must be"),
                        (lambda: solve_finite_horizon(0.2, 0.8, 2, 1.5, 5), "gamma"),
                        (lambda: horizon_for(0.9, 0.0), "tolerance"), (lambda: horizon_for(1.0, 1e-6), "gamma")):
        with pytest.raises(ValueError, match=field):
            call()


def test_cli_solve_horizon_gives_the_backward_induction_and_refuses_bad_flags(capsys):
    import json

    from cw_marl.cli import main

    assert main(["solve", "--p", "0.1", "--q", "0.9", "--travel-slots", "3", "--gamma", "0.95",
                 "--horizon", "12", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    V, _, _ = brute_force(0.1, 0.9, 3, 0.95)
    bh = 0.5
    assert out["value_stationary"] == pytest.approx((1 - bh) * V(12, 0, 0, bh) + bh * V(12, 0, 1, bh), abs=1e-12)
    fh = solve_finite_horizon(0.1, 0.9, 3, 0.95, 12)
    assert out["k_th_by_slots_left"][0] == [None if fh.k_th(t, 0) == INF else fh.k_th(t, 0) for t in range(1, 13)]
    for argv, field in ((["--method", "closed_form"], "--method"),
                        (["--horizon", "0"], "horizon must be an integer >= 1"),
                        (["--memory-cap", "5"], "--memory-cap")):
        rc = main(["solve", *(["--horizon", "5"] if "--horizon" not in argv else []), *argv])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and len(err.splitlines()) == 1 and field in err, err


# ------------------------------------------------------------------ any small graph: the capped belief MDP
def test_mission_on_the_belief_mdp_is_the_exact_two_user_induction_and_tends_to_value_iteration():
    from cw_marl.model import make_world
    from cw_marl.solvers.finite_horizon import solve_mission
    from cw_marl.solvers.value_iteration import solve

    # two users with a cap no memory reaches within the mission: the same numbers as the exact induction
    T = 16
    two = make_world("two_user", travel_slots=3, p=0.1, q=0.9)
    m = solve_mission(two, 0.95, T, memory_cap=3 + T + 1)
    fh = solve_finite_horizon(0.1, 0.9, 3, 0.95, T)
    for t in range(T + 1):
        assert m.value_stationary(t) == pytest.approx(fh.value_stationary(t), abs=1e-12)
    # a ring of 4 users with uneven travel: V^T rises to value iteration's optimum of the same capped MDP
    ring = make_world("ring", 4, [1, 2, 1, 2], [0.1, 0.2, 0.15, 0.3], [0.9, 0.8, 0.85, 0.75])
    K, g = 12, 0.9
    v = solve(ring, g, K, tolerance=1e-10).value_stationary()
    for T in (5, 40, 200):
        vt = solve_mission(ring, g, T, memory_cap=K).value_stationary()
        assert -1e-9 <= v - vt <= g**T / (1 - g) + 1e-9, T
    assert abs(v - vt) <= 1e-8


def test_cli_solve_horizon_on_a_ring_and_its_refusals(capsys):
    import json

    from cw_marl.cli import main

    assert main(["solve", "--topology", "ring", "--n-users", "3", "--horizon", "6", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["memory_cap"] == 2 + 6 + 1 and out["cap_error"] == 0.0  # exact: no memory reaches the cap
    values = out["value_by_slots_left"]
    assert len(values) == 6 and all(a <= b + 1e-12 for a, b in zip(values, values[1:], strict=False))
    # one slot left: stay and collect R if the covered user is active, i.e. b_H of user 0
    assert values[0] == pytest.approx(0.2 / (1 - 0.8 + 0.2))
    rc = main(["solve", "--topology", "ring", "--n-users", "3", "--n-uavs", "2", "--horizon", "5"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "one UAV" in err
