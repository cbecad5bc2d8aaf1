"""The seeded worlds of the many-users study (cw_marl/model/draws.py): the design's ids keep their worlds,
and the complete-graph family joins every pair of users."""

from __future__ import annotations

import numpy as np
import pytest

from cw_marl.model import draws


def test_design_ids_keep_their_worlds():
    # the N = 128 draws of docs/RESULTS.md ("Many users"): ring n = 3 at 0.95, line n = 2 at 0.99, geometric at 0.9
    got = [(d["topology"], d["n_users"], d["gamma"], d.get("travel_slots")) for d in map(draws.draw, (12, 13, 14))]
    assert got == [("ring", 128, 0.95, 3), ("line", 128, 0.99, 2), ("geometric", 128, 0.9, None)]


def test_complete_graphs_join_every_pair_with_one_to_three_slots():
    ds = draws.complete_draws()
    assert [d["id"] for d in ds] == [100, 101, 102] and [d["n_users"] for d in ds] == [32, 64, 128]
    assert [d["gamma"] for d in ds] == [0.99, 0.9, 0.95]  # the design's discount for a fourth topology
    for d in ds:
        world = draws.world(d)
        N = d["n_users"]
        travel = world.topology.travel
        assert (travel[~np.eye(N, dtype=bool)] >= 1).all() and travel.max() <= 3
        assert len(world.topology.edges) == N * (N - 1) // 2
        counts = draws.kind_counts(N)
        assert {k: d["kinds"].count(k) for k in counts} == counts
        assert all(q > p for p, q in zip(d["p"], d["q"], strict=True))
    assert draws.complete_draws(1) == ds[:1] and draws.draw(100) == ds[0]  # deterministic from the seed
    assert draws.draw(100, seed=1) != ds[0]


def test_complete_graph_refuses_bad_input():
    with pytest.raises(ValueError, match="travel_seed"):
        draws.complete_graph(4, -1)
    with pytest.raises(ValueError, match="n_users"):
        draws.complete_graph(1, 0)


def test_a_complete_graph_round_trips_like_a_checkpoints_world():
    from cw_marl.model import make_world

    world = draws.world(draws.draw(100))
    again = make_world(**world.env_kwargs())  # what a checkpoint records and loads
    assert again.topology.name == "complete"
    np.testing.assert_array_equal(again.topology.travel, world.topology.travel)
    small = make_world("complete", 4, [1, 2, 3, 1, 2, 3], 0.2, 0.8)  # per edge: (0,1), (0,2), ..., (2,3)
    assert small.topology.travel[0, 3] == 3 and small.topology.travel[2, 3] == 3 and small.topology.max_degree == 3
    with pytest.raises(ValueError, match="n_users is required"):
        make_world("complete", None, 2, 0.2, 0.8)
