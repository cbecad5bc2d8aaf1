"""The command line: stable JSON, one-line errors with exit code 2."""

import json
from pathlib import Path

import pytest
from helpers import run


def test_solve_two_user_json(capsys):
    rc, out, _ = run(capsys, "solve", "--topology", "two_user", "--travel-slots", "3", "--p", "0.1", "--q", "0.9",
                     "--gamma", "0.9", "--reward", "1", "--json")
    assert rc == 0
    d = json.loads(out)
    assert d["method"] == "closed_form"
    assert d["regime"] == ["wait_to_move", "wait_to_move"] and d["k_th"] == [4, 4]
    assert set(d) >= {"b_th", "b_L", "b_H", "value_stationary"}
    # the closed form against value iteration, an independent algorithm, on the same world
    from cw_marl.model import make_world
    from cw_marl.solvers.belief_mdp import memory_cap_for
    from cw_marl.solvers.value_iteration import solve

    world = make_world("two_user", travel_slots=3, p=0.1, q=0.9)
    vi = solve(world, 0.9, memory_cap_for(world, 1e-13), tolerance=1e-10)
    assert d["value_stationary"] == pytest.approx(vi.value_stationary(), abs=1e-8)


def test_solve_two_user_value_iteration_agrees(capsys):
    rc, out, _ = run(capsys, "solve", "--p", "0.2,0.15", "--q", "0.8,0.85", "--travel-slots", "2",
                     "--method", "value_iteration", "--json")
    vi = json.loads(out)
    rc2, out2, _ = run(capsys, "solve", "--p", "0.2,0.15", "--q", "0.8,0.85", "--travel-slots", "2", "--json")
    cf = json.loads(out2)
    assert rc == rc2 == 0
    assert vi["regime"] == cf["regime"] and vi["k_th"] == cf["k_th"]
    assert vi["value_stationary"] == pytest.approx(cf["value_stationary"], abs=1e-6)


@pytest.mark.slow
def test_solve_ring_json(capsys):
    rc, out, _ = run(capsys, "solve", "--topology", "ring", "--n-users", "4", "--memory-cap", "8", "--json")
    d = json.loads(out)
    assert rc == 0 and d["method"] == "value_iteration" and d["memory_cap"] == 8
    assert set(d) >= {"value_stationary", "cap_error", "solve_seconds"}
    assert d["cap_error"] == pytest.approx(0.6**8)


@pytest.mark.parametrize("argv, field", [
    (["solve", "--p", "1.5"], "p must lie in"),
    (["solve", "--p", "0.5", "--q", "0.4"], "q must be greater than p"),
    (["solve", "--topology", "ring", "--n-users", "1"], "n_users"),
    (["solve", "--travel-slots", "0"], "travel_slots"),
    (["solve", "--topology", "hexagon"], "topology"),
    (["solve", "--topology", "ring", "--n-users", "3", "--p", "0.1,0.2"], "p has 2 values"),
    (["solve", "--gamma", "1.0"], "gamma must lie in"),
    (["solve", "--topology", "ring", "--n-users", "6", "--memory-cap", "50"], "GiB"),
    (["solve", "--topology", "ring", "--n-users", "12"], "too large for exact solution"),
])
def test_bad_input_is_one_line_exit_2(capsys, argv, field):
    rc, out, err = run(capsys, *argv)
    assert rc == 2
    assert field in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_demo_runs_and_writes_what_it_names(capsys, tmp_path):
    from pathlib import Path

    rc, out, _ = run(capsys, "demo", "--episodes", "200", "--out", str(tmp_path / "demo"))
    assert rc == 0 and "round_robin" in out and "whittle" in out
    named = [line.strip() for line in out.splitlines() if line.startswith("  ")]
    assert len(named) == 9  # 2 x (md, csv, json, png) + episode.rrd
    assert all(Path(p).exists() and Path(p).stat().st_size > 0 for p in named)
    assert (tmp_path / "demo" / "episode.rrd").exists()


# ------------------------------------------------------------------------- bad input versus bugs
@pytest.mark.parametrize("argv, field", [
    (["train", "--topology", "ring", "--n-users", "3", "--minutes", "-1"], "minutes"),
    (["train", "--topology", "ring", "--n-users", "3", "--n-uavs", "4"], "n_uavs"),
    (["train", "--config", "no/such/file.toml"], "no such config file"),
    (["promote", "no_such_run_anywhere"], "no such run"),
    (["plot", "no_such_run_anywhere"], "no such run"),
    (["evaluate", "--model", "no/such.pt"], "no such checkpoint"),
    (["bench", "train", "--set", "no_such_key=1"], "unknown learner key(s) ['no_such_key']"),
    (["bench", "train", "--set", "updates_per_collect=0"], "updates_per_collect"),
    (["bench", "env", "--set", "updates_per_collect=4"], "options of bench train"),
])
def test_bad_flags_are_one_line_exit_2(capsys, argv, field):
    rc, out, err = run(capsys, *argv)
    assert rc == 2
    assert field in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_validation_raises_config_error_which_is_a_value_error():
    from cw_marl.model import make_world
    from cw_marl.model.validation import ConfigError, check_int

    with pytest.raises(ConfigError, match="episodes must be an integer"):
        check_int("episodes", 0, 2)
    with pytest.raises(ConfigError, match="q must be greater than p"):
        make_world("ring", 3, 2, 0.5, 0.4)
    assert issubclass(ConfigError, ValueError)


def test_an_internal_value_error_is_a_bug_exit_1_with_the_traceback(capsys, monkeypatch):
    """Only ConfigError means "your input": a plain ValueError from inside the library is a bug."""
    import cw_marl.solvers.api as api

    def broken(*a, **k):
        raise ValueError("an internal invariant broke")

    monkeypatch.setattr(api, "solve_world", broken)
    rc, out, err = run(capsys, "solve", "--p", "0.2", "--q", "0.8", "--json")
    assert rc == 1
    assert "Traceback (most recent call last)" in err and "an internal invariant broke" in err
    assert "internal error" in err and "please report it" in err


def test_a_reader_that_goes_away_ends_the_command_quietly():
    """``cw-marl ... | head``: when the reader closes the pipe, the command exits with 141 (128 + SIGPIPE)
    and prints no traceback."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "cw_marl.cli", "solve", "--topology", "ring", "--n-users", "3",
                             "--travel-slots", "2", "--p", "0.2", "--q", "0.8", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the command writes
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=300) == 141
    assert "Traceback" not in err and "internal error" not in err


def test_bench_train_set_reaches_the_learner_and_regamma_re_resolves_the_update_count(monkeypatch):
    """``cw-marl bench train --set K=V`` trains with the changed settings (here captured, not run)."""
    from cw_marl import bench
    from cw_marl.learners import dqn_train
    from cw_marl.learners.dqn import updates_for_gamma

    seen = []

    class CapturedError(Exception):
        pass

    def capture(world, cfg, *args, **kwargs):
        seen.append(cfg)
        raise CapturedError

    monkeypatch.setattr(dqn_train, "train", capture)
    with pytest.raises(CapturedError):
        bench.bench_train(frames=1000, draw=13, changes={"updates_per_collect": 3, "hidden": 32})
    assert (seen[-1].updates_per_collect, seen[-1].hidden, seen[-1].gamma) == (3, 32, 0.99)
    with pytest.raises(CapturedError):
        bench.bench_train(frames=1000, draw=12, changes={"gamma": 0.99})  # draw 12 is gamma 0.95: 2 updates
    assert seen[-1].updates_per_collect == updates_for_gamma(0.99)


def test_steady_training_rate_counts_only_collections_with_gradient_steps(tmp_path):
    """The steady rate spans the first to the last row with updates: the warm-up rows (no updates yet,
    numba compiling) are left out, so the rate is the loop's as it runs for the rest of a run."""
    from cw_marl.bench import steady_training_rate

    path = tmp_path / "metrics.csv"
    path.write_text("frames,slots,updates,seconds\n"
                    "2048,3000,0,9.0\n"       # the first collection: 9 s of compiling
                    "4096,6000,8,10.0\n"      # first row with updates
                    "6144,9000,16,10.5\n"
                    "8192,12000,24,11.0\n")
    out = steady_training_rate(path)
    assert out == {"steady_frames_per_s": 4096, "steady_env_slots_per_s": 6000, "steady_updates_per_s": 16.0,
                   "steady_seconds": 1.0}
    path.write_text("frames,slots,updates,seconds\n2048,3000,0,9.0\n4096,6000,8,10.0\n")
    assert steady_training_rate(path) == {}


def test_evaluate_vs_optimal_names_the_state_budget(capsys):
    """A world over the solver's state budget is refused in one line that says how to raise it; a budget
    that is no number of states is refused naming the field."""
    model = str(Path(__file__).resolve().parents[1] / "models" / "ring4_hetero.pt")
    rc, _, err = run(capsys, "evaluate", "--model", model, "--episodes", "50", "--vs-optimal", "--state-budget", "10")
    assert rc == 2 and "over the budget of 10" in err and "--state-budget" in err and len(err.strip().splitlines()) == 1
    rc, _, err = run(capsys, "evaluate", "--model", model, "--episodes", "50", "--vs-optimal", "--state-budget", "0")
    assert rc == 2 and "state_budget" in err
