"""`cw-marl compare` and `cw-marl inspect`: the table, its files, and Rerun recordings read back."""

import csv
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from helpers import rerun_binary, run

from cw_marl import checkpoints, registry
from cw_marl import compare as cmp
from cw_marl.model.config import make_world
from cw_marl.solvers.closed_form import solve_two_user
from cw_marl.viz.episode_recording import record

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def small_compare():
    worlds = cmp.worlds_for("ring", [3, 4], 2, [0.3, 0.05], [0.9, 0.6], repeat=True)
    s = cmp.CompareSettings(episodes=1500, search_episodes=500, tabular_updates=20_000_000,
                            models_dir=ROOT / "models", progress=False)
    return cmp.compare(worlds, 0.9, s)


@pytest.mark.slow
def test_compare_rows_and_the_optimum_bounds_everyone(small_compare):
    res = small_compare
    assert [(r.n_users, r.policy) for r in res.rows] == [(N, p) for N in (3, 4) for p in registry.compare_defaults()]
    for N in (3, 4):
        rows = {r.policy: r for r in res.rows if r.n_users == N}
        # the optimum's Monte Carlo return agrees with its exact value (value iteration, in its detail)
        opt = rows["optimal"]
        exact = float(re.search(r"V=([0-9.]+)", opt.detail).group(1))
        assert abs(opt.mean_return - exact) <= 2 * opt.ci95, (opt.mean_return, opt.ci95, exact)  # ~4 sigma
        for name, r in rows.items():
            if np.isnan(r.mean_return):
                assert r.detail  # says why
                continue
            # the exact optimum is at least every policy on the same (paired) episodes, within the CI
            assert r.fraction_of_optimal <= 1.0 + r.fraction_ci95 + 1e-9, name
            assert 0.0 <= r.hit_rate <= 1.0
        assert rows["random"].fraction_of_optimal < 0.5


@pytest.mark.slow
def test_compare_files(small_compare, tmp_path):
    paths = cmp.write_outputs(small_compare, tmp_path, "t")
    for p in paths.values():
        assert Path(p).stat().st_size > 0
    with open(paths["csv"]) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * len(registry.compare_defaults()) and {"mean_return", "ci95", "hit_rate"} <= set(rows[0])
    d = json.loads(Path(paths["json"]).read_text())
    assert len(d["rows"]) == len(rows) and d["gamma"] == 0.9
    md = Path(paths["markdown"]).read_text()
    assert "| 3 |" in md and "whittle" in md
    assert Path(paths["plot"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_compare_on_two_users_matches_the_closed_form():
    """On two users every number has an independent value: the optimum and the best threshold rule are the
    closed form's (Section 4, k_th = 4 here), always-stay from the stationary start earns b_H / (1 - gamma)."""
    p, q, n = 0.1, 0.9, 3
    exact = solve_two_user(p, q, n, 0.9)
    settings = cmp.CompareSettings(episodes=4000, policies=("optimal", "threshold", "always_stay"), progress=False)
    res = cmp.compare([make_world("two_user", travel_slots=n, p=p, q=q)], 0.9, settings)
    rows = {r.policy: r for r in res.rows}
    assert rows["threshold"].detail.startswith(f"k_th={exact.k_th[0]},") and exact.k_th[0] == exact.k_th[1] == 4
    for name in ("optimal", "threshold"):
        assert abs(rows[name].mean_return - exact.value_stationary()) < 2 * rows[name].ci95, name
    b_H = p / (1 - q + p)
    assert abs(rows["always_stay"].mean_return - b_H / (1 - 0.9)) < 2 * rows["always_stay"].ci95


@pytest.mark.slow
def test_compare_model_json(capsys, tmp_path):
    rc, out, _ = run(capsys, "compare", "--model", str(ROOT / "models/ring5_hotcold.pt"), "--episodes", "300",
                     "--policies", "optimal,dqn,always_stay,myopic", "--out", str(tmp_path), "--json")
    assert rc == 0
    d = json.loads(out)
    rows = {r["policy"]: r for r in d["rows"]}
    assert rows["dqn"]["detail"].endswith("ring5_hotcold.pt")
    assert rows["dqn"]["fraction_of_optimal"] > 0.95
    assert set(d["files"]) == {"markdown", "csv", "json", "plot"}


def test_compare_model_uses_that_checkpoint_even_beside_others_of_the_same_world(capsys, tmp_path):

    for name in ("a_other.pt", "z_mine.pt"):  # the search of the folder would pick a_other.pt
        shutil.copy(ROOT / "models/ring5_hotcold.pt", tmp_path / name)
    rc, out, _ = run(capsys, "compare", "--model", str(tmp_path / "z_mine.pt"), "--episodes", "50",
                     "--policies", "dqn", "--out", str(tmp_path / "out"), "--json")
    assert rc == 0
    assert json.loads(out)["rows"][0]["detail"] == str(tmp_path / "z_mine.pt")


def test_compare_finds_checkpoints_by_world():
    w = make_world("ring", 16, 2, [0.3, 0.05] * 8, [0.9, 0.6] * 8)
    assert checkpoints.find(w, 0.9, ROOT / "models").name == "ring16_hetero.pt"
    assert checkpoints.find(w, 0.8, ROOT / "models") is None
    assert checkpoints.find(make_world("ring", 7), 0.9, ROOT / "models") is None


@pytest.mark.parametrize("argv, field", [
    (["--n-users", "3,4", "--p", "0.1,0.2"], "p"),                     # list shorter than N, no --repeat
    (["--n-users", "3", "--policies", "optimal,bogus"], "policies"),
    (["--n-users", "3", "--episodes", "1"], "episodes"),
    (["--n-users", "3", "--gamma", "1.0"], "gamma"),
    (["--n-users", "1"], "n_users"),
    (["--topology", "ring"], "--n-users"),
])
def test_compare_bad_input(capsys, tmp_path, argv, field):
    rc, out, err = run(capsys, "compare", *argv, "--out", str(tmp_path))
    assert rc == 2 and field in err and len(err.strip().splitlines()) == 1


def test_compare_config_file(capsys, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[compare]\ntopology = "line"\nn_users = [3]\npolicies = ["always_stay", "random"]\n'
                   'episodes = 200\n')
    rc, out, _ = run(capsys, "compare", "--config", str(cfg), "--out", str(tmp_path), "--json")
    assert rc == 0 and [r["policy"] for r in json.loads(out)["rows"]] == ["always_stay", "random"]
    cfg.write_text("[compare]\nn_userz = [3]\n")
    rc, _, err = run(capsys, "compare", "--config", str(cfg), "--out", str(tmp_path))
    assert rc == 2 and "n_userz" in err


def test_compare_flags_beat_the_config_file_and_the_file_beats_the_defaults(capsys, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[compare]\nn_users = [3, 4]\npolicies = "always_stay,round_robin"\nepisodes = 300\nseed = 5\n'
                   'gamma = 0.8\n')
    rc, out, _ = run(capsys, "compare", "--config", str(cfg), "--n-users", "3", "--episodes", "200", "--seed", "0",
                     "--out", str(tmp_path), "--json")
    d = json.loads(out)
    assert rc == 0
    assert d["episodes"] == 200 and d["seed"] == 0 and [w["n_users"] for w in d["worlds"]] == [3]  # the flags
    assert d["gamma"] == 0.8 and [r["policy"] for r in d["rows"]] == ["always_stay", "round_robin"]  # the file
    assert d["worlds"][0]["p"] == [0.2] * 3 and d["rows"][0]["episodes"] == 200  # the defaults, the flag
    s = cmp.resolve_settings({"episodes": None, "seed": 3}, {"episodes": 50, "seed": 9})
    assert (s.episodes, s.seed, s.search_episodes) == (50, 3, cmp.CompareSettings().search_episodes)


# ----------------------------------------------------------------------------------------- inspect
def _read(path: Path):
    from rerun.chunk import RrdReader

    return RrdReader(str(path))


def _scalars(reader, entity: str) -> tuple[np.ndarray, np.ndarray]:
    slots, values = [], []
    for chunk in reader.stream().filter(content=entity, has_timeline="slot", components="Scalars:scalars"):
        batch = chunk.to_record_batch()
        slots.extend(batch.column("slot").to_pylist())
        values.extend(batch.column("Scalars:scalars").to_pylist())
    return np.asarray(slots), np.asarray(values, dtype=float)


@pytest.mark.slow
def test_inspect_recording_read_back(tmp_path):
    """1,000 slots, 32 users: entity paths, one row per slot, beliefs in [0, 1], `rerun rrd verify` passes."""
    world = make_world("ring", 32, 2, [0.3, 0.05] * 16, [0.9, 0.6] * 16)
    pol, _ = registry.make_policy("threshold", world, 0.9, registry.PolicySettings(search_episodes=200, progress=False))
    out = tmp_path / "t.rrd"
    files = record(world, pol, 0.9, out, episodes=1, slots=1000, seed=3)
    assert files[0]["path"] == str(out) and files[0]["slots"] == 1000
    r = _read(out)
    paths = set(r.store().schema().entity_paths())
    assert {"/world/users", "/world/uav", "/world/edges", "/belief", "/reward", "/return", "/decisions"} <= paths
    slots, b = _scalars(r, "/belief")
    assert np.array_equal(np.sort(slots), np.arange(1000))
    assert b.shape == (1000, 32) and np.all((b >= 0) & (b <= 1))
    slots_r, rew = _scalars(r, "/reward")
    assert len(slots_r) == 1000 and set(np.unique(rew)) <= {0.0, 1.0}
    assert [s.recording_id for s in r.recordings()] == ["episode-episode-0"]
    verify = subprocess.run([rerun_binary(), "rrd", "verify", str(out)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr


def test_inspect_cli_with_model_has_q_values_and_decisions(capsys, tmp_path):
    out = tmp_path / "m.rrd"
    rc, stdout, _ = run(capsys, "inspect", "--model", str(ROOT / "models/ring4_hetero.pt"), "--episodes", "2",
                        "--out", str(out), "--json")
    assert rc == 0
    files = json.loads(stdout)["files"]
    assert [Path(f["path"]).name for f in files] == ["m_ep0.rrd", "m_ep1.rrd"]
    r = _read(Path(files[0]["path"]))
    slots, q = _scalars(r, "/q_values")
    assert len(slots) == files[0]["decisions"] and q.shape[1] == 3 and np.all(np.isfinite(q))
    texts = []
    for chunk in r.stream().filter(content="/decisions", has_timeline="slot"):
        texts += [t[0] for t in chunk.to_record_batch().column("TextLog:text").to_pylist()]
    assert len(texts) == files[0]["decisions"]
    assert all(t.startswith(("stay: user", "move to user")) for t in texts)


def test_inspect_bad_input(capsys, tmp_path):
    rc, _, err = run(capsys, "inspect", "--policy", "dqn", "--out", str(tmp_path / "x.rrd"))
    assert rc == 2 and "--model" in err
    rc, _, err = run(capsys, "inspect", "--policy", "always_stay", "--out", str(tmp_path / "x.txt"))
    assert rc == 2 and ".rrd" in err
    rc, _, err = run(capsys, "inspect", "--policy", "optimal", "--n-users", "12", "--out", str(tmp_path / "x.rrd"))
    assert rc == 2 and "max-exact-users" in err


# ------------------------------------------------------------------ every command takes every world

#: the subcommands that take a world; each must define every flag of cli.WORLD_FLAGS
WORLD_COMMANDS = ("solve", "bound", "tabular", "train", "evaluate", "compare", "inspect", "render")


def test_every_command_that_takes_a_world_accepts_the_same_world_flags():
    import argparse

    from cw_marl.cli import WORLD_FLAGS, build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for name in WORLD_COMMANDS:
        flags = {s for a in sub.choices[name]._actions for s in a.option_strings}
        missing = [f for f in WORLD_FLAGS if f not in flags]
        assert not missing, f"cw-marl {name} lacks {missing}"
    # and no other command defines a world flag of its own spelling
    for name, parser in sub.choices.items():
        if name not in WORLD_COMMANDS:
            flags = {s for a in parser._actions for s in a.option_strings}
            assert not flags & {"--edges", "--grid", "--graph-seed"}, name


def test_compare_and_inspect_on_a_graph_from_an_edge_file(capsys, tmp_path):
    from cw_marl.model import make_world
    from cw_marl.solvers.value_iteration import solve

    edges = tmp_path / "my_graph.csv"
    edges.write_text("0,1,1\n1,2,2\n2,3,1\n0,3,2\n0,2,3\n")
    world_flags = ["--topology", "graph", "--edges", str(edges), "--p", "0.3", "--q", "0.7"]
    rc, out, _ = run(capsys, "compare", *world_flags, "--policies", "optimal,myopic,round_robin",
                     "--episodes", "2000", "--out", str(tmp_path / "cmp"), "--json")
    assert rc == 0
    rows = {r["policy"]: r for r in json.loads(out)["rows"]}
    assert {r["n_users"] for r in rows.values()} == {4}
    # the optimum row is the value iteration of that graph (an independent solve of the same edges)
    world = make_world("graph", edges=[(0, 1, 1), (1, 2, 2), (2, 3, 1), (0, 3, 2), (0, 2, 3)], p=0.3, q=0.7)
    v = solve(world, 0.9, 40, tolerance=1e-9).value_stationary()
    opt = rows["optimal"]
    assert abs(opt["mean_return"] - v) <= opt["ci95"] + 1e-6
    assert rows["myopic"]["mean_return"] <= v + rows["myopic"]["ci95"]
    rc, out, _ = run(capsys, "inspect", "--policy", "myopic", *world_flags, "--out", str(tmp_path / "g.rrd"),
                     "--json")
    assert rc == 0 and Path(json.loads(out)["files"][0]["path"]).stat().st_size > 0


def test_compare_takes_a_grid_and_a_geometric_graph_from_a_config_file(capsys, tmp_path):
    cfg = tmp_path / "cmp.toml"
    cfg.write_text('[compare]\ntopology = "grid"\ngrid = "2x3"\npolicies = ["myopic"]\nepisodes = 200\n')
    rc, out, _ = run(capsys, "compare", "--config", str(cfg), "--out", str(tmp_path / "a"), "--json")
    assert rc == 0 and [r["n_users"] for r in json.loads(out)["rows"]] == [6]
    rc, out, _ = run(capsys, "compare", "--topology", "geometric", "--n-users", "5,7", "--graph-seed", "2",
                     "--policies", "myopic", "--episodes", "200", "--out", str(tmp_path / "b"), "--json")
    assert rc == 0 and [r["n_users"] for r in json.loads(out)["rows"]] == [5, 7]
    rc, _, err = run(capsys, "compare", "--topology", "ring", "--n-users", "4", "--grid", "2x2")
    assert rc == 2 and "grid applies to topology 'grid' only" in err
