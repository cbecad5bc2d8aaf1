"""Myopic and Whittle-index baselines, and the always-move rule."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cw_marl.core import BatchedCore
from cw_marl.evaluate import evaluate
from cw_marl.model.activity import forward
from cw_marl.model.config import make_world
from cw_marl.policies.base import belief
from cw_marl.policies.baselines import AlwaysMove, AlwaysStay
from cw_marl.policies.index import (
    Myopic,
    Whittle,
    _whittle_positive,
    _whittle_threshold_policy,
    index_memory,
    whittle_index_numerical,
    whittle_index_table,
)


def _w_vs_belief(p, q, gamma):
    W = whittle_index_table(p, q, gamma)
    k = np.arange(W.shape[1])
    omega = np.concatenate([forward(0.0, p, q, k), forward(1.0, p, q, k)])
    return omega, W.reshape(-1)


def _oracle_points(n: int, seed: int, gamma_high: float) -> list[tuple[float, float, float]]:
    """Random channels of both correlation signs (q up to 0.99), gamma in [0.5, gamma_high]."""
    rng = np.random.default_rng(seed)
    return [(float(rng.uniform(0.01, 0.9)), float(rng.uniform(0.01, 0.99)), float(rng.uniform(0.5, gamma_high)))
            for _ in range(n)]


def _oracle_memory(p: float, q: float) -> int:
    """The default memory where it is short (the last column then sits within 1e-9 of b_H); else 12, which
    makes the truncated last column matter (a sticky chain is far from b_H after 12 slots)."""
    K = index_memory(p, q)
    return K if K <= 16 else 12


def _assert_matches_oracle(points):
    for p, q, gamma in points:
        K = _oracle_memory(p, q)
        W = whittle_index_table(p, q, gamma, K)
        oracle = whittle_index_numerical(p, q, gamma, K)
        assert W.shape == oracle.shape == (2, K + 1)
        assert np.max(np.abs(W - oracle)) < 1e-6, (p, q, gamma, K)


def test_closed_form_matches_the_numerical_oracle():
    """The closed form equals the definition (bisection on the subsidy with value iteration) on the
    table's chain, last column included; a few channels here, 100+ in the slow test below."""
    _assert_matches_oracle(_oracle_points(8, 7, 0.9) + [(0.02, 0.99, 0.9), (0.8, 0.1, 0.9), (0.2, 0.8, 0.95)])


@pytest.mark.slow
def test_closed_form_matches_the_numerical_oracle_on_many_channels():
    """105 channels: 100 random ones of both signs of q - p (q up to 0.99, gamma up to 0.99) and sticky
    users at gamma = 0.99 (each of these alone takes the oracle ~5 s)."""
    extremes = [(0.01, 0.99, 0.99), (0.3, 0.99, 0.99), (0.042, 0.978, 0.99), (0.9, 0.2, 0.99), (0.5, 0.99, 0.97)]
    _assert_matches_oracle(_oracle_points(100, 2026, 0.99) + extremes)


def test_sticky_closed_form_equals_the_threshold_policy_value_at_full_memory():
    """Where the oracle is too slow (K = 400: minutes), the printed-formula form (:func:`_whittle_positive`)
    still equals the direct value of the threshold policy on the same chain."""
    for p, q, gamma in [(0.029, 0.985, 0.99), (0.042, 0.978, 0.95), (0.01, 0.99, 0.99), (0.2, 0.8, 0.95)]:
        K = index_memory(p, q)
        assert np.max(np.abs(_whittle_positive(p, q, gamma, K) - _whittle_threshold_policy(p, q, gamma, K))) < 1e-9


def test_whittle_index_on_the_decreasing_branch_is_liu_and_zhaos_formula():
    """Liu and Zhao (2010), discounted, q > p: W(omega) = omega / (1 - beta (q - omega)) for
    b_H <= omega <= q, checked against the oracle (not the closed form) on T^k(1), k >= 1."""
    p, q, gamma = 0.1, 0.7, 0.9
    W = whittle_index_numerical(p, q, gamma)
    omega = forward(1.0, p, q, np.arange(1, W.shape[1]))
    assert np.allclose(W[1, 1:], omega / (1 - gamma * (q - omega)), atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(p=st.floats(0.01, 0.6), gap=st.floats(0.02, 0.9), gamma=st.floats(0.5, 0.99))
def test_whittle_index_positive_correlation(p, gap, gamma):
    """Liu & Zhao (2010) for q > p: W(0) = 0, W(1) = 1, W(p) = p, W(q) = q, W increasing in the belief
    and at least the belief (sensing has information value); sticky users (q up to 0.99) included."""
    q = min(p + gap, 0.99)
    omega, W = _w_vs_belief(p, q, gamma)
    Wt = whittle_index_table(p, q, gamma)
    assert Wt[0, 0] == pytest.approx(0.0, abs=1e-9) and Wt[1, 0] == pytest.approx(1.0, abs=1e-9)
    assert Wt[0, 1] == pytest.approx(p, abs=1e-8) and Wt[1, 1] == pytest.approx(q, abs=1e-8)
    order = np.argsort(omega, kind="stable")
    w_sorted, o_sorted = W[order], omega[order]
    distinct = np.diff(o_sorted) > 1e-9
    assert np.all(np.diff(w_sorted)[distinct] > -1e-8)
    assert np.all(W >= omega - 1e-8)


@pytest.mark.parametrize(("p", "q", "gamma", "memory", "field"), [
    (1.0, 0.0, 0.9, None, "q - p"), (0.0, 1.0, 0.9, None, "q - p"), (0.2, 0.8, 1.0, None, "gamma"),
    (0.2, 1.3, 0.9, None, "q"), (0.2, 0.8, 0.9, 0, "memory")])
def test_whittle_index_refuses_bad_channels(p, q, gamma, memory, field):
    for f in (whittle_index_table, whittle_index_numerical):
        with pytest.raises(ValueError, match=field):
            f(p, q, gamma, memory)


def test_whittle_index_is_the_indifference_subsidy():
    """At a subsidy just below W(omega) sensing is strictly better, just above it passivity is: the
    definition, checked by a separate value iteration on the single channel."""
    p, q, gamma = 0.15, 0.7, 0.9
    W = whittle_index_table(p, q, gamma)
    K = W.shape[1] - 1
    k = np.arange(K + 1)
    w = np.concatenate([forward(0.0, p, q, k), forward(1.0, p, q, k)])
    nxt = np.concatenate([np.minimum(k + 1, K), K + 1 + np.minimum(k + 1, K)])

    def gap(m, s):
        V = np.zeros(w.size)
        for _ in range(600):
            V = np.maximum(w + gamma * (w * V[K + 2] + (1 - w) * V[1]), m + gamma * V[nxt])
        return (w[s] + gamma * (w[s] * V[K + 2] + (1 - w[s]) * V[1])) - (m + gamma * V[nxt[s]])

    for s in (2, 3, 5, K + 3, K + 4):
        m = W.reshape(-1)[s]
        assert gap(m - 1e-3, s) > 0 > gap(m + 1e-3, s)


def test_whittle_equals_myopic_for_identical_users():
    """For identical positively correlated users the index is increasing in the belief, so the two
    policies rank actions alike (Liu & Zhao's equivalence), on every slot of many copies: Whittle's
    choice is myopic's best up to beliefs within the index table's tail (1e-9 of b_H)."""
    world = make_world("ring", 6, 1, 0.2, 0.8)
    core = BatchedCore(world, 512, np.random.default_rng(3))
    my, wh = Myopic(0.9), Whittle(0.9)
    my.reset(core)
    wh.reset(core)
    for _ in range(200):
        a, aw = my.act(core), wh.act(core)
        s = my.scores(core)
        chosen = np.take_along_axis(s, aw[..., None], axis=-1)[..., 0]
        assert np.all(chosen >= s.max(axis=-1) - 1e-8)
        core.step(a)


def test_index_policies_are_legal_and_stay_over_active_users():
    world = make_world("line", 5, [1, 2, 3, 1], [0.3, 0.05, 0.2, 0.1, 0.4], [0.9, 0.6, 0.7, 0.5, 0.95])
    core = BatchedCore(world, 256, np.random.default_rng(0))
    for pol in (Myopic(0.9), Whittle(0.9)):
        core.reset()
        pol.reset(core)
        for _ in range(150):
            a = pol.act(core)
            mask = core.action_mask()
            assert np.all(np.take_along_axis(mask, a[..., None], axis=-1) == 1)
            hovering_active = (core.remaining == 0) & (core.covered == 1)
            assert np.all(a[hovering_active] == core.position[hovering_active])
            core.step(a)


def test_belief_from_memory():
    world = make_world("ring", 4, 2, [0.1, 0.2, 0.3, 0.4], [0.9, 0.8, 0.7, 0.6])
    core = BatchedCore(world, 8, np.random.default_rng(1))
    b = belief(core)
    b_h = world.activity.b_H
    assert np.allclose(b[:, 0, 1:], b_h[1:])            # never seen: stationary
    assert np.array_equal(b[:, 0, 0], core.covered[:, 0].astype(float))  # seen now: its state
    core.step(core.position.copy())
    x0 = core.covered[:, 0].copy()
    assert np.allclose(belief(core)[:, 0, 0], x0)
    core.step(np.full((8, 1), 1))  # fly to user 1: user 0 was seen 1 slot ago
    assert np.allclose(belief(core)[:, 0, 0], forward(x0.astype(float), 0.1, 0.9, 1))


def test_always_move_never_waits_and_bounces_on_a_line():
    world = make_world("line", 4, 1, 0.2, 0.8)
    core = BatchedCore(world, 64, np.random.default_rng(0))
    pol = AlwaysMove()
    pol.reset(core)
    visits = np.zeros((64, 4), dtype=int)
    for _ in range(300):
        a = pol.act(core)
        idle = (core.remaining == 0) & (core.covered == 0)
        assert np.all(a[idle] != core.position[idle])
        core.step(a)
        visits[np.arange(64), core.position[:, 0]] += 1
    assert np.all(visits[:, 3] > 0)  # it sweeps the whole line, not just 0 <-> 1


def test_always_move_beats_always_stay_on_a_homogeneous_ring():
    world = make_world("ring", 5, 1, 0.2, 0.8)
    move = evaluate(world, AlwaysMove(), 0.9, episodes=2000, seed=0)
    stay = evaluate(world, AlwaysStay(), 0.9, episodes=2000, seed=0)
    assert move.mean_return - stay.mean_return > move.ci95 + stay.ci95


@pytest.mark.parametrize("world", [
    make_world("line", 5, [1, 2, 3, 1], [0.3, 0.05, 0.2, 0.1, 0.4], [0.9, 0.6, 0.7, 0.5, 0.95]),
    make_world("ring", 9, 2, [0.3, 0.05, 0.1] * 3, [0.9, 0.6, 0.97] * 3, n_uavs=2),
    make_world("ring", 6, 1, 0.2, 0.8),
], ids=["line", "ring9_two_uavs", "ring6_homogeneous"])
def test_compiled_act_is_the_scores_rule(world):
    """``act`` (compiled, legal targets only) chooses exactly what the ``[B, M, N]`` scores choose, slot
    after slot, ties included (identical users tie exactly)."""
    core = BatchedCore(world, 256, np.random.default_rng(11))
    for pol in (Myopic(0.9), Whittle(0.95)):
        core.reset()
        pol.reset(core)
        for _ in range(250):
            a = pol.act(core)
            assert np.array_equal(a, pol.act_from_scores(core))
            core.step(a)


def test_myopic_act_grows_its_power_table_past_long_memories():
    """Beliefs of users last seen long ago (more slots than the prepared lambda^k table holds) are
    still scored as the readable form scores them."""
    world = make_world("ring", 4, 2, [0.1, 0.05, 0.3, 0.2], [0.97, 0.9, 0.8, 0.99])
    core = BatchedCore(world, 8, np.random.default_rng(0))
    pol = Myopic(0.9)
    pol.reset(core)
    core.k_since_seen[:, 0, 1:] = 5000
    core.last_seen[:, 0, 1:] = 1
    assert np.array_equal(pol.act(core), pol.act_from_scores(core))


def test_whittle_policy_needs_a_discount_below_one():
    with pytest.raises(ValueError, match="gamma"):
        Whittle(1.0)
