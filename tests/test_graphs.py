"""General graphs: edge lists, the seeded random geometric graph, the street grid, their round trips, the
command line's errors, the exact solver on them, and the world draws of the many-users study."""

from __future__ import annotations

import json
import math
import pickle

import networkx as nx
import numpy as np
import pytest

from cw_marl.cli import main
from cw_marl.model.config import make_world
from cw_marl.model.draws import DESIGN_SIZE, DRAW_GAMMAS, DRAW_TOPOLOGIES, DRAW_USERS, MIXTURE, draw, draws, world
from cw_marl.model.topology import GEOMETRIC_TRAVEL_SLOTS, geometric, grid, make_topology, read_edges
from cw_marl.model.validation import ConfigError


def _nx(topo) -> nx.Graph:
    g = nx.Graph()
    g.add_nodes_from(range(topo.n_users))
    g.add_weighted_edges_from(topo.edges, weight="slots")
    return g


# ------------------------------------------------------------------------------- the geometric graph
@pytest.mark.parametrize("n_users", [2, 3, 8, 32, 128])
def test_geometric_is_deterministic_connected_and_minimal_for_many_seeds(n_users):
    for seed in range(60):
        t = geometric(n_users, seed)
        again = geometric(n_users, seed)
        assert t.edges == again.edges and np.array_equal(t.positions, again.positions)
        pos = t.positions
        assert pos.shape == (n_users, 2) and (pos >= 0).all() and (pos <= 1).all()
        assert nx.is_connected(_nx(t))  # networkx, not the module's own check
        # the radius is the smallest that connects: the users' complete graph, pairs closer than the
        # longest edge only, is disconnected (the radius is the bottleneck of the minimum spanning tree)
        d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
        r = max(d[i, j] for i, j, _ in t.edges)
        close = nx.Graph()
        close.add_nodes_from(range(n_users))
        close.add_edges_from((i, j) for i in range(n_users) for j in range(i + 1, n_users) if d[i, j] < r - 1e-12)
        assert not nx.is_connected(close)
        # every pair within the radius is an edge, and its slots are ceil(4 d / r), in 1..4
        want = {(i, j) for i in range(n_users) for j in range(i + 1, n_users) if d[i, j] <= r + 1e-12}
        assert {(i, j) for i, j, _ in t.edges} == want
        for i, j, n in t.edges:
            assert 1 <= n <= GEOMETRIC_TRAVEL_SLOTS
            assert n == max(1, math.ceil(GEOMETRIC_TRAVEL_SLOTS * d[i, j] / r - 1e-9))
        assert max(n for *_, n in t.edges) == GEOMETRIC_TRAVEL_SLOTS  # the radius edge itself
    assert geometric(n_users, 0).positions.tolist() != geometric(n_users, 1).positions.tolist()


def test_geometric_travel_slots_and_radius():
    t = geometric(16, 5, travel_slots=2)
    assert {n for *_, n in t.edges} <= {1, 2}
    wide = geometric(16, 5, radius=0.9)
    assert len(wide.edges) > len(geometric(16, 5).edges)
    with pytest.raises(ConfigError, match="radius must be >="):
        geometric(16, 5, radius=0.01)
    with pytest.raises(ConfigError, match="graph_seed"):
        geometric(16, -1)


def test_grid_is_a_street_grid():
    t = grid(3, 4)
    assert t.n_users == 12 and len(t.edges) == 3 * 3 + 2 * 4
    assert nx.is_isomorphic(_nx(t), nx.grid_2d_graph(3, 4))
    assert {n for *_, n in t.edges} == {2}
    assert make_topology("grid", grid="3x4").edges == t.edges == make_topology("grid", 12, grid=[3, 4]).edges
    with pytest.raises(ConfigError, match="n_users=10 does not match grid 3x4"):
        make_topology("grid", 10, grid="3x4")


# ------------------------------------------------------------------------------------- edge lists
def test_edge_files_csv_json_toml_give_the_same_graph(tmp_path):
    edges = [[0, 1, 2], [1, 2, 1], [2, 3, 3], [0, 3, 1]]
    (tmp_path / "g.csv").write_text("# a square\ni,j,travel_slots\n" + "\n".join(",".join(map(str, e)) for e in edges))
    (tmp_path / "g.json").write_text(json.dumps({"edges": edges}))
    (tmp_path / "g.toml").write_text(f"edges = {edges}\n")
    worlds = [make_world("graph", edges=str(tmp_path / f"g.{ext}")) for ext in ("csv", "json", "toml")]
    worlds.append(make_world("graph", edges=edges))
    assert all(w.topology.edges == ((0, 1, 2), (0, 3, 1), (1, 2, 1), (2, 3, 3)) for w in worlds)
    assert all(w.n_users == 4 for w in worlds)
    assert read_edges(tmp_path / "g.csv") == {"edges": edges}
    # two-entry edges take travel_slots; n_users may add users only if they are connected
    assert make_world("graph", edges=[[0, 1], [1, 2]], travel_slots=3).topology.edges == ((0, 1, 3), (1, 2, 3))
    with pytest.raises(ConfigError, match="connected"):
        make_world("graph", 5, edges=[[0, 1], [1, 2]])


def test_graph_errors_name_the_field(tmp_path):
    cases = [
        (dict(topology="graph"), "edges is required"),
        (dict(topology="graph", edges=[[0, 1], [2, 3]]), "edges: the graph must be connected"),
        (dict(topology="graph", n_users=3, edges=[[0, 1], [1, 5]]), r"edges: edge endpoint of \[1, 5\]"),
        (dict(topology="graph", edges=[[0, 1, 2], [1, 0, 3]]), "listed twice"),
        (dict(topology="graph", edges=[[0, 1, 0]]), "travel_slots of edge"),
        (dict(topology="graph", edges=[[0, 1]], travel_slots=[1, 2]), "travel_slots of topology 'graph'"),
        (dict(topology="geometric"), "n_users is required"),
        (dict(topology="geometric", n_users=8, travel_slots=[1, 2]), "travel_slots of topology 'geometric'"),
        (dict(topology="ring", n_users=4, graph_seed=3), "graph_seed applies to topology 'geometric' only"),
        (dict(topology="geometric", n_users=4, edges=[[0, 1]]), "edges applies to topology 'graph' only"),
        (dict(topology="grid"), "grid is required"),
        (dict(topology="grid", grid="4by8"), "grid must be ROWSxCOLS"),
        (dict(topology="hexagon", n_users=4), "topology must be one of"),
        (dict(topology="graph", edges=str(tmp_path / "none.csv")), "no such file"),
    ]
    for kw, msg in cases:
        with pytest.raises(ConfigError, match=msg):
            make_world(**kw)
    (tmp_path / "bad.csv").write_text("0,1,2\n1,x,2\n")
    with pytest.raises(ConfigError, match="line 2"):
        make_world("graph", edges=str(tmp_path / "bad.csv"))


# -------------------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("kw", [dict(topology="geometric", n_users=12, graph_seed=7),
                                dict(topology="grid", grid="3x3", travel_slots=1),
                                dict(topology="graph", edges=[[0, 1, 2], [1, 2, 1], [2, 3, 4]]),
                                dict(topology="ring", n_users=5, travel_slots=[1, 2, 3, 1, 2])])
def test_general_graphs_round_trip_through_env_kwargs_and_a_checkpoint_dict(kw):
    w = make_world(**kw, p=0.1, q=0.9)
    env = w.env_kwargs()
    assert not {"edges", "graph_seed", "grid"} & set(env)  # a general graph is recorded by its edges
    blob = pickle.loads(pickle.dumps({"world": json.loads(json.dumps(env))}))  # as a checkpoint holds it
    back = make_world(**blob["world"])
    assert back.topology == w.topology and back.topology.name == w.topology.name
    assert np.array_equal(back.topology.travel, w.topology.travel)
    assert np.allclose(back.topology.positions, w.topology.positions, atol=1e-6)
    assert back.env_kwargs() == env


def test_a_geometric_world_runs_in_the_env_and_through_a_saved_checkpoint(tmp_path):
    from cw_marl import load_policy
    from cw_marl.learners.dqn import DQNConfig, QNetwork, n_max_of
    from cw_marl.learners.dqn_policy import save_checkpoint

    w = make_world("geometric", 6, graph_seed=11)
    from cw_marl.envs.pettingzoo_env import ChaseOrWaitEnv

    env = ChaseOrWaitEnv(**w.env_kwargs())
    env.reset(seed=0)
    assert env.world.topology == w.topology
    cfg = DQNConfig(encoder=8, hidden=8, head=8)
    path = save_checkpoint(tmp_path / "g.pt", w, cfg, QNetwork(w.n_users, cfg))
    pol = load_policy(path)
    assert pol.world.topology == w.topology and n_max_of(pol.world) == n_max_of(w)


# ------------------------------------------------------------------------------------------ the CLI
@pytest.mark.parametrize("argv, field", [
    (["solve", "--topology", "hexagon", "--n-users", "4"], "topology must be one of"),
    (["solve", "--topology", "graph", "--edges", "EDGES_DISCONNECTED"], "edges: the graph must be connected"),
    (["solve", "--topology", "graph", "--edges", "EDGES_OUT_OF_RANGE", "--n-users", "3"], "edges: edge endpoint"),
    (["solve", "--topology", "graph"], "edges is required"),
    (["bound", "--topology", "ring", "--n-users", "4", "--graph-seed", "3"], "graph_seed applies"),
    (["train", "--topology", "grid", "--grid", "3x", "--json"], "grid must be ROWSxCOLS"),
])
def test_cli_bad_graphs_exit_2_with_one_line(argv, field, tmp_path, capsys):
    (tmp_path / "disc.csv").write_text("0,1,2\n2,3,2\n")
    (tmp_path / "far.csv").write_text("0,1,2\n1,7,2\n")
    argv = [a.replace("EDGES_DISCONNECTED", str(tmp_path / "disc.csv")).replace("EDGES_OUT_OF_RANGE",
                                                                                  str(tmp_path / "far.csv"))
            for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and field in err and "Traceback" not in err


def test_cli_solve_on_a_geometric_graph_equals_the_same_graph_as_an_edge_list(tmp_path, capsys):
    """The exact solver on a general graph, named two ways: by generator and seed, and by an edge file."""
    flags = ["--n-users", "4", "--memory-cap", "6", "--tolerance", "1e-8", "--json"]
    assert main(["solve", "--topology", "geometric", "--graph-seed", "3", *flags]) == 0
    a = json.loads(capsys.readouterr().out)
    t = geometric(4, 3)
    (tmp_path / "g.csv").write_text("\n".join(f"{i},{j},{n}" for i, j, n in t.edges))
    assert main(["solve", "--topology", "graph", "--edges", str(tmp_path / "g.csv"), *flags]) == 0
    b = json.loads(capsys.readouterr().out)
    assert a["method"] == "value_iteration" and a["memory_cap"] == 6
    assert 0 < a["value_stationary"] < 1 / (1 - a["gamma"])  # at most R per slot
    assert a["value_stationary"] == pytest.approx(b["value_stationary"], abs=1e-12)


@pytest.mark.slow
def test_cli_solve_geometric_as_the_issue_names_it(capsys):
    assert main(["solve", "--topology", "geometric", "--n-users", "4", "--graph-seed", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["method"] == "value_iteration" and 0 < out["value_stationary"] < 1 / (1 - out["gamma"])


def test_train_toml_names_a_graph(tmp_path):
    from cw_marl.learners.dqn_train import resolve_options

    cfg = tmp_path / "g.toml"
    cfg.write_text('name = "g"\n[env]\ntopology = "graph"\nedges = [[0, 1, 2], [1, 2, 1], [0, 2, 3]]\n'
                   'p = 0.1\nq = 0.9\n[learner]\ngamma = 0.95\n')
    name, w, learner = resolve_options(cfg, {})
    assert (name, w.n_users, w.topology.edges, learner.gamma) == ("g", 3, ((0, 1, 2), (0, 2, 3), (1, 2, 1)), 0.95)
    cfg.write_text('[env]\ntopology = "geometric"\nn_users = 9\ngraph_seed = 4\n')
    _, w, _ = resolve_options(cfg, {})
    assert w.topology.edges == geometric(9, 4).edges
    _, w, _ = resolve_options(None, {"topology": "geometric", "n_users": 9, "graph_seed": 4, "travel_slots": None})
    assert w.topology.edges == geometric(9, 4).edges


def test_an_edge_file_named_in_a_toml_is_read_beside_the_toml_not_from_the_working_directory(tmp_path,
                                                                                           monkeypatch):
    from cw_marl.learners.dqn_train import resolve_options
    from cw_marl.model.validation import ConfigError

    (tmp_path / "exp").mkdir()
    (tmp_path / "exp" / "street.csv").write_text("i,j,travel_slots\n0,1,2\n1,2,1\n2,3,4\n")
    cfg = tmp_path / "exp" / "g.toml"
    cfg.write_text('[env]\ntopology = "graph"\nedges = "street.csv"\n')
    monkeypatch.chdir(tmp_path)  # not the config's folder
    _, w, _ = resolve_options(cfg, {})
    assert (w.n_users, w.topology.edges) == (4, ((0, 1, 2), (1, 2, 1), (2, 3, 4)))
    cfg.write_text('[env]\ntopology = "graph"\nedges = "missing.csv"\n')
    with pytest.raises(ConfigError, match="^edges: .*exp/missing.csv: no such file"):
        resolve_options(cfg, {})


# ----------------------------------------------------------------------------------- the study draws
def test_draws_cover_the_design_and_give_the_stated_mixture():
    ds = draws()
    assert len(ds) == DESIGN_SIZE >= 12
    assert {d["n_users"] for d in ds} == set(DRAW_USERS) and {d["topology"] for d in ds} == set(DRAW_TOPOLOGIES)
    for key in ("n_users", "topology"):  # every user count and every topology meets every discount
        for v in {d[key] for d in ds}:
            assert {d["gamma"] for d in ds if d[key] == v} == set(DRAW_GAMMAS)
    assert draws(3) == ds[:3] and draw(4) == ds[4] and draw(4, seed=1) != ds[4]
    kinds = {k.name: k for k in MIXTURE}
    for d in ds:
        n = d["n_users"]
        counts = {k: d["kinds"].count(k) for k in kinds}
        assert counts["hot"] == max(1, int(0.15 * n)) and counts["hot"] < n / 2  # a minority
        assert counts["sticky"] == (n - counts["hot"]) // 2 and sum(counts.values()) == n
        for kind, p, q in zip(d["kinds"], d["p"], d["q"], strict=True):
            k = kinds[kind]
            assert k.p_range[0] <= p <= k.p_range[1] and q > p
            if kind == "sticky":
                assert q >= 0.95
            if kind == "hot":
                assert 0.80 <= q <= 0.90
            if kind == "fast":
                assert 0.02 - 1e-4 <= q - p <= 0.12 + 1e-4
        w = world(d)
        assert w.n_users == n and np.allclose(w.activity.q, d["q"])
        if d["topology"] == "geometric":
            assert w.topology.edges == geometric(n, d["graph_seed"]).edges
        else:
            assert set(w.topology.travel[w.topology.travel > 0].tolist()) == {d["travel_slots"]}
