"""The shipped checkpoints travel with the package: found by name, and inside the built wheel."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import cw_marl
from cw_marl import checkpoints
from cw_marl.model.validation import ConfigError

ROOT = Path(__file__).resolve().parent.parent


def test_a_shipped_checkpoint_loads_by_name_and_a_path_still_works():
    by_name = cw_marl.load_policy("ring4_hetero")
    by_path = cw_marl.load_policy(ROOT / "models" / "ring4_hetero.pt")
    assert by_name.world.env_kwargs() == by_path.world.env_kwargs() and by_name.gamma == by_path.gamma
    assert checkpoints.resolve("ring4_hetero.pt") == checkpoints.shipped_models() / "ring4_hetero.pt"
    assert checkpoints.shipped_models().resolve() == (ROOT / "models").resolve()  # in a clone: models/


def test_an_unknown_name_lists_the_shipped_ones(tmp_path):
    with pytest.raises(ConfigError, match=r"nor a shipped checkpoint \(shipped: .*ring4_hetero"):
        cw_marl.load_policy("ring4_hetero_typo")
    with pytest.raises(ConfigError, match="no such checkpoint"):  # a path with a folder is never a name
        cw_marl.load_policy(tmp_path / "ring4_hetero.pt")


@pytest.mark.slow
def test_the_wheel_carries_the_models_and_runs_outside_the_repository(tmp_path):
    """Build the wheel (not editable), install it into a folder of its own, and from outside the repository
    find the shipped checkpoints by name and as compare's dqn row."""
    dist = tmp_path / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(dist),
                    str(ROOT)], check=True, cwd=tmp_path, timeout=300)
    (wheel,) = dist.glob("*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = {f"cw_marl/models/{p.name}" for p in (ROOT / "models").glob("*.pt")}
    assert shipped and shipped <= names and "cw_marl/models/manifest.json" in names
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)],
                   check=True, timeout=300)
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "TQDM_DISABLE": "1"}
    code = ("import cw_marl, json\n"
            "p = cw_marl.load_policy('ring4_hetero')\n"
            "print(json.dumps({'file': cw_marl.__file__, 'n_users': p.world.n_users}))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=work, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert Path(got["file"]).is_relative_to(site) and got["n_users"] == 4  # the wheel's copy, not the clone
    cmd = [sys.executable, "-m", "cw_marl.cli", "compare", "--n-users", "4", "--policies", "dqn,myopic",
           "--episodes", "200", "--out", str(work / "cmp"), "--json"]
    out = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    rows = {r["policy"]: r for r in json.loads(out.stdout)["rows"]}
    assert rows["dqn"]["mean_return"] is not None, rows["dqn"]
    assert "compare_ring4_homogeneous" in json.dumps(rows["dqn"])
