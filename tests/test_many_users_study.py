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
from cw_marl.policies.registry import make_policy  # noqa: E402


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
