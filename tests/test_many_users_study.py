"""train/many_users.py: the planner's own episode set is paired with every other policy's (same seed,
batch size and episodes), and its size follows the CPU budget."""

import argparse
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "train"))

import many_users  # noqa: E402

from cw_marl.evaluate import paired_ratio  # noqa: E402
from cw_marl.model import make_world  # noqa: E402
from cw_marl.registry import make_policy  # noqa: E402


def _args(seconds: float, chunk: int = 4, most: int = 16) -> argparse.Namespace:
    return argparse.Namespace(planner_chunk=chunk, eval_seed=0, planner_seconds=seconds, planner_max_episodes=most)


@pytest.mark.parametrize("seconds, episodes", [(1e-9, 4), (1e9, 16)])
def test_the_planner_set_is_paired_and_sized_by_the_budget(seconds, episodes):
    world = make_world("ring", 4, 2, 0.2, 0.8, max_slots=60)
    # the "planner" here is round robin itself: on truly common episodes the two are identical
    built = {name: make_policy(rule, world, 0.9)[0]
             for name, rule in (("planner", "round_robin"), ("round_robin", "round_robin"),
                                ("always_stay", "always_stay"))}
    small = many_users.planner_set(world, 0.9, built, _args(seconds))
    assert small.pop("_seconds") > 0
    assert {k: v.episodes for k, v in small.items()} == dict.fromkeys(built, episodes)
    assert paired_ratio(small["planner"], small["round_robin"]) == (1.0, 0.0)
    assert (small["planner"].returns == small["round_robin"].returns).all()
    assert not (small["always_stay"].returns == small["round_robin"].returns).all()



def test_the_draw_pilot_trains_a_draw_with_changed_settings_and_pairs_it_with_the_baselines(tmp_path, capsys):
    """train/draw_pilot.py: the --set changes reach the run's config, the baselines are on the DQN's
    episodes (a baseline identical to another gives a ratio of exactly 1 to the DQN's of both), and a bad
    key or value is refused in one line, exit 2, before any training."""
    import json

    import draw_pilot

    for argv, field in ((["--set", "n_stepp=3"], "n_stepp"), (["--set", "n_step=0"], "n_step"),
                        (["--minutes", "0"], "--minutes"), (["--set", "n_step"], "KEY=VALUE"),
                        (["--set", "gamma=0.95"], "gamma"), (["--search-episodes", "1"], "search_episodes")):
        assert draw_pilot.main(["--draw", "0", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and field in err[0], err
    rc = draw_pilot.main(["--draw", "0", "--minutes", "0.05", "--episodes", "16", "--search-episodes", "8",
                          "--set", "n_step=2", "--set", "learning_starts=512", "--out", str(tmp_path), "--quiet",
                          "--json"])
    assert rc == 0
    text = capsys.readouterr().out
    out = json.loads(text[text.index("{\n"):])  # (torchrl, imported by other tests first, may log above it)
    assert out["changes"] == {"n_step": 2, "learning_starts": 512}
    assert out["learner"]["n_step"] == 2 and out["draw"]["id"] == 0 and Path(out["model"]).is_file()
    assert set(out["dqn_over"]) == set(draw_pilot.BASELINES)
    # always_move and round_robin are the same rule on a ring: the same episodes give the same ratio
    assert out["dqn_over"]["always_move"] == out["dqn_over"]["round_robin"]
    assert all(r["mean"] > 0 for r in out["returns"].values())
    assert out["value_check"]["copies"] == 256 and out["value_check"]["greedy_return_one_episode"] > 0
    # the users decided over: the standard start (user 0) first, every one a user of the world (N = 8)
    visited = out["value_check"]["users_visited"]
    assert visited == sorted(set(visited)) and visited[0] == 0 and visited[-1] <= 7
    # --model: the same checkpoint evaluated again, nothing trained: the same numbers
    assert draw_pilot.main(["--draw", "0", "--model", out["model"], "--episodes", "16", "--search-episodes", "8",
                            "--quiet", "--json"]) == 0
    text = capsys.readouterr().out
    again = json.loads(text[text.index("{\n"):])
    assert again["returns"] == out["returns"] and again["frames"] is None
    assert again["learner"] == out["learner"] and again["value_check"] == out["value_check"]
    for argv, field in ((["--draw", "3"], "not trained on draw 3"), (["--draw", "0", "--set", "tau=0.1"], "--set")):
        assert draw_pilot.main([*argv, "--model", out["model"]]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and field in err[0], err
