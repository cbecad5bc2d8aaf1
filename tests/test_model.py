"""Activity model (eqs. 2-5) and topologies."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cw_marl.model import activity as act
from cw_marl.model import graph, line, make_world, ring, two_user

pq = st.tuples(st.floats(0.0, 0.99), st.floats(0.0, 1.0)).filter(lambda t: t[0] + 1e-6 < t[1] < t[0] + 1.0 - 1e-9)


@given(pq, st.floats(0.0, 1.0), st.integers(0, 60))
@settings(max_examples=300, deadline=None)
def test_beliefs_stay_in_unit_interval_and_move_toward_b_h(params, b, k):
    p, q = params
    b_h = act.stationary_belief(p, q)
    bk = act.forward(b, p, q, k)
    bk1 = act.forward(b, p, q, k + 1)
    assert -1e-12 <= bk <= 1 + 1e-12
    # monotone toward b_H: distance never grows, and the side of b_H never changes (q > p)
    assert abs(bk1 - b_h) <= abs(bk - b_h) + 1e-12
    assert (bk - b_h) * (b - b_h) >= -1e-12


@given(pq, st.floats(0.0, 1.0), st.integers(0, 20))
@settings(max_examples=200, deadline=None)
def test_backward_inverts_forward(params, b, k):
    p, q = params
    lam = q - p
    if lam**k < 1e-6:
        return
    assert act.backward(act.forward(b, p, q, k), p, q, k) == pytest.approx(b, abs=1e-7)


def test_forward_one_step_is_eq_2_and_closed_form_matches_iteration():
    p, q = 0.15, 0.85
    b = 0.3
    assert act.forward(b, p, q) == pytest.approx(p * (1 - b) + q * b)
    it = b
    for k in range(1, 30):
        it = p + (q - p) * it
        assert act.forward(b, p, q, k) == pytest.approx(it, abs=1e-14)
    assert act.stationary_belief(0.1, 0.9) == pytest.approx(0.5)
    assert act.lowest_belief(0.1, 0.9, 3) == pytest.approx(act.forward(0.0, 0.1, 0.9, 3))


def test_vectorised_over_users_and_k():
    a = act.Activity.from_values([0.1, 0.2], [0.9, 0.7], 2)
    out = a.forward(0.0, np.arange(5)[:, None])
    assert out.shape == (5, 2)
    assert np.all(np.diff(out, axis=0) > 0)


def test_topologies():
    assert two_user(3).travel[0, 1] == 3
    r = ring(5, 2)
    assert sorted(r.neighbours(0).tolist()) == [1, 4]
    assert r.stay_or_neighbour[0].tolist() == [1, 1, 0, 0, 1]
    ln = line(4, [1, 2, 3])
    assert ln.neighbours(0).tolist() == [1] and ln.travel[2, 3] == 3
    g = graph(4, [(0, 1), (1, 2, 5), (2, 3)], travel_slots=2)
    assert g.travel[1, 2] == 5 and g.travel[0, 1] == 2


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(p=-0.1), "p"),
        (dict(p=1.5, q=0.9), "p"),
        (dict(q=1.2), "q"),
        (dict(p=0.5, q=0.5), "q must be greater than p"),
        (dict(p=0.6, q=0.4), "positive correlation"),
        (dict(topology="ring", n_users=1), "n_users"),
        (dict(topology="line", n_users=0), "n_users"),
        (dict(travel_slots=0), "travel_slots"),
        (dict(travel_slots=1.5), "travel_slots"),
        (dict(travel_slots=-2), "travel_slots"),
        (dict(topology="star"), "topology"),
        (dict(topology="ring", n_users=3, p=[0.1, 0.2]), "p has 2 values but there are 3 users"),
        (dict(topology="ring", n_users=3, q=[0.9] * 4), "q has 4 values"),
        (dict(n_uavs=0), "n_uavs"),
        (dict(obs_mode="global"), "obs_mode"),
        (dict(max_slots=0), "max_slots"),
        (dict(reward=0.0), "reward"),
        (dict(p=float("nan")), "p"),
    ],
)
def test_bad_world_input_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        make_world(**kwargs)


def test_disconnected_graph_is_refused():
    with pytest.raises(ValueError, match="connected"):
        graph(4, [(0, 1), (2, 3)])


def test_bad_edges():
    with pytest.raises(ValueError, match="self-loop"):
        graph(3, [(0, 0), (0, 1), (1, 2)])
    with pytest.raises(ValueError, match="edge endpoint"):
        graph(3, [(0, 5)])
