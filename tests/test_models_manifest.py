"""models/ explains itself: every file has a manifest entry and the README is its rendering; and every
shipped checkpoint evaluates to the same return as before the learners shared one loop (the manifest's
``check``, made at commit 2fcee2b with that commit's code), to the last printed digit."""

import pytest

from cw_marl import checkpoints, models_manifest
from cw_marl.evaluate import evaluate

ENTRIES = models_manifest.read()


def test_every_file_in_models_has_an_entry_and_the_readme_is_current():
    assert models_manifest.problems(ENTRIES) == []


def test_a_file_missing_from_the_manifest_is_reported():
    found = models_manifest.problems(ENTRIES[1:])
    assert any(ENTRIES[0]["file"] in line and "not in models/manifest.json" in line for line in found)


@pytest.mark.parametrize("entry", ENTRIES, ids=[e["file"] for e in ENTRIES])
def test_every_checkpoint_evaluates_as_before_the_move(entry):
    check = entry["check"]
    pol = checkpoints.load(models_manifest.MODELS / entry["file"])
    ev = evaluate(pol.world, pol.batched, pol.gamma, episodes=check["episodes"], seed=check["seed"])
    assert repr(ev.mean_return) == repr(check["mean_return"])
    assert ev.ci95 == pytest.approx(check["ci95"], rel=1e-12)
