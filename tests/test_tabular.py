"""Refined tabular Q-learning (Algorithm 1): determinism, learning, exact evaluation, persistence."""

import json

import numpy as np
import pytest

from cw_marl.cli import main
from cw_marl.evaluate import evaluate
from cw_marl.learners import thresholds as th
from cw_marl.learners.tabular import TabularConfig, TabularQLearner, load_table, table_entries, train_independent
from cw_marl.learners.tabular_policy import TabularPolicy, exact_return
from cw_marl.model import make_world
from cw_marl.solvers.api import default_memory_cap
from cw_marl.solvers.closed_form import solve_two_user
from cw_marl.solvers.value_iteration import solve

FIG7 = make_world("two_user", travel_slots=3, p=0.1, q=0.9)


def test_same_seed_same_table_bit_for_bit_and_threads_change_nothing():
    a = TabularQLearner(FIG7, TabularConfig(seed=7, streams=256)).train(2_000_000)
    b = TabularQLearner(FIG7, TabularConfig(seed=7, streams=256)).train(2_000_000)
    assert np.array_equal(a.Q, b.Q) and np.array_equal(a.counts, b.counts)
    c, d = (TabularQLearner(FIG7, TabularConfig(seed=s, streams=256)) for s in (7, 8))
    train_independent([c, d], 2_000_000, workers=2)
    assert np.array_equal(c.Q, a.Q)
    assert not np.array_equal(d.Q, a.Q)


def test_table_size_is_16k_for_two_users_and_refused_past_the_limit():
    assert table_entries(FIG7, 12) == 2 * 8 * 12
    assert TabularQLearner(FIG7, TabularConfig(memory_cap=12, streams=8)).table_size == 192
    with pytest.raises(ValueError, match=r"grows as \(2K\)\^\(N-1\).*recurrent DQN"):
        TabularQLearner(make_world("ring", 7, 2), TabularConfig(memory_cap=12, streams=8))


@pytest.mark.slow
def test_robust_schedule_recovers_k_th_4_in_the_fig7_setting():
    learner = TabularQLearner(FIG7, TabularConfig(lr_schedule="robust", seed=0)).train(100_000_000)
    decide = th.table_decider(FIG7, learner.greedy(), 12)
    assert th.two_user_k_th(decide, 3, 12) == [4, 4]
    exact = exact_return(FIG7, 0.9, learner.greedy(), 12).value_stationary()
    assert exact == pytest.approx(solve_two_user(0.1, 0.9, 3, 0.9).value_stationary(), abs=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("qb, expected", [(0.7, [2, None]), (0.9, [5, 2])])
def test_learning_non_identical_users_recovers_two_thresholds(qb, expected):
    world = make_world("two_user", travel_slots=2, p=[0.2, 1 - qb], q=[0.8, qb])
    exact = solve_two_user([0.2, 1 - qb], [0.8, qb], 2, 0.9)
    assert [None if k == float("inf") else k for k in exact.k_th] == expected
    learner = TabularQLearner(world, TabularConfig(lr_schedule="robust", memory_cap=12, seed=1)).train(60_000_000)
    assert th.two_user_k_th(th.table_decider(world, learner.greedy(), 12), 2, 12) == expected


def test_exact_evaluation_of_a_table_matches_monte_carlo_and_the_optimum():
    sol = solve(FIG7, 0.9, default_memory_cap(FIG7), tolerance=1e-10)
    K = 12
    greedy = np.zeros((2, (2 * K), 2), dtype=np.int8)
    for c in (0, 1):  # the optimal threshold rule written into a table
        for k in range(1, K + 1):
            greedy[c, 2 * (k - 1), 0] = 1 if k >= 4 else 0
            greedy[c, 2 * (k - 1) + 1, 0] = 1
    ex = exact_return(FIG7, 0.9, greedy, K)
    assert ex.value_stationary() == pytest.approx(sol.value_stationary(), abs=1e-8)
    ev = evaluate(FIG7, TabularPolicy(FIG7, greedy, K), 0.9, episodes=20000, seed=3)
    assert abs(ev.mean_return - ex.value_stationary()) < 4 * ev.ci95 / 1.96


def test_tabular_on_a_ring_and_a_line_is_legal_and_bounded_by_the_optimum():
    """The greedy table on a ring and a line: legal actions only; its Monte Carlo return equals its exact
    return on the belief MDP (policy evaluation, an independent computation) and never beats the exact
    optimum (value iteration)."""
    for world in (make_world("ring", 3, 2, 0.2, 0.8), make_world("line", 3, 1, 0.2, 0.8)):
        learner = TabularQLearner(world, TabularConfig(memory_cap=6, streams=512)).train(2_000_000)
        g = learner.greedy()
        assert g.shape == (world.n_users, 12 ** (world.n_users - 1), 2)
        deg = (world.topology.travel > 0).sum(axis=1)
        assert np.all(g <= deg[:, None, None])  # never an illegal action
        K_vi = default_memory_cap(world)
        exact = exact_return(world, 0.9, g, 6, solver_cap=K_vi).value_stationary()
        optimum = solve(world, 0.9, K_vi, tolerance=1e-9).value_stationary()
        assert exact <= optimum + 1e-6
        ev = evaluate(world, TabularPolicy(world, g, 6), 0.9, episodes=4000, seed=5)
        assert abs(ev.mean_return - exact) < 2 * ev.ci95


def test_memory_index_is_one_bijection_for_the_table_and_the_belief_mdp():
    """solvers/memory.py: every digit tuple of the other users gets its own index in 0..D^(N-1)-1, in the
    belief MDP (D = 2K - 1) and the Q-table (D = 2K); the state counts follow."""
    import itertools

    from cw_marl.learners.tabular import table_shape
    from cw_marl.learners.tabular_policy import table_index
    from cw_marl.solvers.belief_mdp import BeliefStateSpace
    from cw_marl.solvers.memory import belief_state_count, memory_index

    world = make_world("ring", 4, 1, 0.2, 0.8)
    K = 3
    space = BeliefStateSpace(world, K)
    assert space.n_states == belief_state_count(4, K) == 4 * 2 * 5**3
    assert table_shape(world, K)[1] == 6**3
    for D, index in ((2 * K - 1, lambda z, d: space.memory_index(z, d)),
                     (2 * K, lambda z, d: table_index(world, K, np.full(len(d), z), d))):
        for z in range(4):
            digits = np.array([t[:z] + (0,) + t[z:] for t in itertools.product(range(D), repeat=3)])
            flat = np.asarray(index(z, digits))
            assert np.array_equal(np.sort(flat), np.arange(D**3))
            assert np.array_equal(flat, memory_index(np.full(len(digits), z), digits, D))
    # staying ages every other user by one slot: the flat belief index never decreases (belief_mdp docstring)
    d = space.digits.astype(np.int64)
    aged = space.succ[1][d]
    assert np.all((aged * space.axis_stride).sum(axis=1) >= np.arange(space.s_mem))


def test_save_load_roundtrip_and_refusals(tmp_path):
    learner = TabularQLearner(FIG7, TabularConfig(streams=64)).train(100_000)
    path = learner.save(tmp_path / "t.npz")
    loaded = load_table(path)
    assert np.array_equal(loaded.greedy(), learner.greedy()) and loaded.config == learner.config
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a cw-marl tabular checkpoint"):
        load_table(bad)
    meta = json.loads(str(np.load(path)["meta"]))
    meta["format_version"] = 99
    np.savez(tmp_path / "v99.npz", meta=np.array(json.dumps(meta)), Q=learner.Q, Qbar=learner.Qbar,
             counts=learner.counts)
    with pytest.raises(ValueError, match="version 99"):
        load_table(tmp_path / "v99.npz")


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="epsilon"):
        TabularQLearner(FIG7, TabularConfig(epsilon=1.5))
    with pytest.raises(ValueError, match="lr_schedule"):
        TabularQLearner(FIG7, TabularConfig(lr_schedule="adam"))
    with pytest.raises(ValueError, match="memory_cap"):
        TabularQLearner(FIG7, TabularConfig(memory_cap=2))


def test_cli_tabular_json(capsys, tmp_path):
    rc = main(["tabular", "--travel-slots", "3", "--p", "0.1", "--q", "0.9", "--iterations", "2000000",
               "--streams", "256", "--episodes", "256", "--json", "--out", str(tmp_path / "t.npz")])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert set(out) >= {"k_th", "eval_return", "eval_ci95", "updates", "updates_per_s", "table_size", "exact_return"}
    assert out["table_size"] == 192 and out["updates"] >= 2_000_000 and (tmp_path / "t.npz").exists()


def test_cli_tabular_writes_its_own_run_folder_and_never_over_a_file_without_force(capsys, tmp_path, monkeypatch):
    """Without --out the table goes to logs/runs/<name>-<time>/ (not models/, where shipped files live); an
    --out that exists is refused before any training, one line, exit 2, and the file is left as it was."""
    from pathlib import Path

    monkeypatch.chdir(tmp_path)
    argv = ["tabular", "--travel-slots", "3", "--p", "0.1", "--q", "0.9", "--iterations", "20000",
            "--streams", "64", "--episodes", "64", "--json"]
    assert main(argv) == 0
    first = Path(json.loads(capsys.readouterr().out)["model"])
    assert first.parent.parent == Path("logs/runs") and first.name == "table.npz" and first.is_file()
    assert not Path("models").exists()
    assert main(argv) == 0  # a second run: a second folder, the first table untouched
    second = Path(json.loads(capsys.readouterr().out)["model"])
    assert second != first and first.is_file()
    (tmp_path / "mine.npz").write_bytes(b"not yours")
    assert main([*argv, "--out", "mine.npz"]) == 2
    err = capsys.readouterr().err
    assert "--out mine.npz: exists; pass --force" in err and len(err.strip().splitlines()) == 1
    assert (tmp_path / "mine.npz").read_bytes() == b"not yours"
    assert main([*argv, "--out", "mine.npz", "--force"]) == 0
    assert (tmp_path / "mine.npz").read_bytes() != b"not yours"
