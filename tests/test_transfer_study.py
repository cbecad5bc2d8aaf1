"""train/transfer.py's worlds: the targets are the study's N = 64 / 128 draws, and every N = 16 training world
is of the target's family with the target's discount, deterministic (issue 14, transfer)."""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

import pytest

from cw_marl.model import draws as world_draws

ROOT = Path(__file__).resolve().parent.parent


def _transfer():
    spec = importlib.util.spec_from_file_location("transfer_study", ROOT / "train" / "transfer.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


transfer = _transfer()

#: the design's discounts (draws.py: gamma index (a + b) mod 3 of DRAW_GAMMAS = 0.9, 0.95, 0.99), by hand
EXPECTED_GAMMA = {("ring", 64): 0.9, ("line", 64): 0.95, ("geometric", 64): 0.99,
                  ("ring", 128): 0.95, ("line", 128): 0.99, ("geometric", 128): 0.9}


def test_targets_are_the_study_draws_9_to_14():
    ts = transfer.targets()
    assert [t["id"] for t in ts] == [9, 10, 11, 12, 13, 14]
    assert {(t["topology"], t["n_users"]): t["gamma"] for t in ts} == EXPECTED_GAMMA
    assert all(t == world_draws.draw(t["id"]) for t in ts)


def test_training_worlds_match_the_targets_family_and_gamma():
    for t in transfer.targets():
        w = transfer.training_draw(t)
        assert (w["n_users"], w["topology"], w["gamma"]) == (16, t["topology"], t["gamma"])
        assert w == transfer.training_draw(t)  # deterministic
        study16 = world_draws.draw(3 + world_draws.DRAW_TOPOLOGIES.index(t["topology"]))
        if t["n_users"] == 128:  # the study's N = 16 draw of the family has the N = 128 draw's gamma
            assert {k: v for k, v in w.items() if k != "source"} == study16
        else:  # a fresh world of the family, not the study's
            assert study16["gamma"] != t["gamma"] and w["p"] != study16["p"]
            assert sorted(w["kinds"]) == sorted(study16["kinds"])  # the same mixture counts at N = 16
            assert ("graph_seed" in w) == (t["topology"] == "geometric")
            assert w.get("travel_slots", 1) in world_draws.RING_TRAVEL_SLOTS
        assert world_draws.world(w).n_users == 16


def test_only_parses_family_and_size():
    ap = argparse.ArgumentParser()
    assert transfer.parse_only("ring:128,line", ap) == {"ring-128", "line-64", "line-128"}
    for bad in ("ring:32", "torus", ","):
        with pytest.raises(SystemExit):
            transfer.parse_only(bad, ap)


def test_a_training_marker_is_reused_only_for_the_same_learner_settings(tmp_path):
    """A run trained with other learner settings than today's defaults (here: from before exploring starts,
    random_start 0.0) is not reused as a per_user run or a reference; the same settings are, also where the
    marker does not record them (read from its checkpoint)."""
    import json

    from cw_marl.learners.dqn import DQNConfig, QNetwork
    from cw_marl.learners.dqn_policy import save_checkpoint
    from cw_marl.model import make_world

    world = make_world(topology="ring", n_users=4, travel_slots=1, p=0.2, q=0.8)
    d = {"id": 99, "n_users": 4}
    for random_start, reused in ((0.0, False), (DQNConfig().random_start, True)):
        cfg = DQNConfig(gamma=0.9, random_start=random_start)
        run_dir = tmp_path / f"runs/r{random_start}"
        run_dir.mkdir(parents=True)
        model = save_checkpoint(run_dir / "best.pt", world, cfg, QNetwork(4, cfg))
        marker = tmp_path / f"m{random_start}.train.json"
        marker.write_text(json.dumps({"draw": d, "minutes": 10.0, "clock": "cpu", "model": str(model),
                                      "run_dir": str(run_dir)}))
        got = transfer._marker_ok(marker, d, 10.0, DQNConfig(gamma=0.9).for_world(world).to_dict())
        assert (got is not None) == reused
        own = cfg.for_world(world).to_dict()  # as a run records it: the network and sizes resolved
        assert transfer._marker_ok(marker, d, 10.0, own) is not None  # its own settings: reused
        assert transfer._marker_ok(marker, d, 5.0, own) is None  # other minutes: not


def test_set_changes_the_per_user_settings_only_and_checks_them_at_once():
    from cw_marl.model.validation import ConfigError

    # the script's per_user settings, then --set on top; a key set back to DQNConfig's default drops out
    assert transfer.per_user_changes([]) == transfer.PER_USER
    assert transfer.per_user_changes(["random_start=0.25"]) == {**transfer.PER_USER, "random_start": 0.25}
    assert "user_model" not in transfer.per_user_changes(["user_model=false"])
    assert transfer.per_user_changes(["user_model=false", "encoder=64", "hidden=64", "head=64"]) == {}
    # an explicit update count stays: DQNConfig resolves its default (None) by gamma, 8 at gamma 0.99
    assert transfer.per_user_changes(["updates_per_collect=2"])["updates_per_collect"] == 2
    for bad, field in ((["gamma=0.9"], "gamma"), (["network=gru"], "network"), (["random_start=2"], "random_start"),
                       (["no_such_key=1"], "no_such_key")):
        with pytest.raises(ConfigError, match=field):
            transfer.per_user_changes(bad)
    base = argparse.Namespace(minutes=10.0, episodes=4000, eval_seed=0, seed=2026, per_user_changes={})
    changed = argparse.Namespace(**{**vars(base), "per_user_changes": transfer.per_user_changes([])})
    # a finished target of other per_user settings is not taken for this run's
    assert transfer.settings_key(base) != transfer.settings_key(changed)
    assert "per_user" not in transfer.settings_key(base)  # DQNConfig's defaults: as runs before these settings
