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
from cw_marl.policies.index import Myopic, Whittle, whittle_index_table


def _w_vs_belief(p, q, gamma):
    W = whittle_index_table(p, q, gamma)
    k = np.arange(W.shape[1])
    omega = np.concatenate([forward(0.0, p, q, k), forward(1.0, p, q, k)])
    return omega, W.reshape(-1)


@settings(max_examples=25, deadline=None)
@given(p=st.floats(0.02, 0.45), gap=st.floats(0.05, 0.5), gamma=st.floats(0.5, 0.95))
def test_whittle_index_positive_correlation(p, gap, gamma):
    """Liu & Zhao (2010) for q > p: W(0) = 0, W(1) = 1, W(p) = p, W(q) = q, W increasing in the belief
    and at least the belief (sensing has information value)."""
    q = min(p + gap, 0.98)
    omega, W = _w_vs_belief(p, q, gamma)
    Wt = whittle_index_table(p, q, gamma)
    assert Wt[0, 0] == pytest.approx(0.0, abs=1e-9) and Wt[1, 0] == pytest.approx(1.0, abs=1e-9)
    assert Wt[0, 1] == pytest.approx(p, abs=1e-8) and Wt[1, 1] == pytest.approx(q, abs=1e-8)
    order = np.argsort(omega, kind="stable")
    w_sorted, o_sorted = W[order], omega[order]
    distinct = np.diff(o_sorted) > 1e-9
    assert np.all(np.diff(w_sorted)[distinct] > -1e-8)
    assert np.all(W >= omega - 1e-8)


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
