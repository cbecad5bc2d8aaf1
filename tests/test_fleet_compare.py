"""How many UAVs? ``cw-marl compare --n-uavs 1,2,3,4``, the fleet-size plot, fleet recordings in Rerun and
the refusal of a single-UAV checkpoint asked to fly a fleet (issue 15, deliverables 5 and 6)."""

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from helpers import rerun_binary, run

from cw_marl import compare as cmp
from cw_marl import registry
from cw_marl.evaluate import evaluate
from cw_marl.model.config import make_world
from cw_marl.policies.baselines import RoundRobin
from cw_marl.policies.fleet import CoordinatedRule, Partition, SpacedRoundRobin
from cw_marl.policies.index import Myopic, Whittle
from cw_marl.viz.episode_recording import record
from cw_marl.viz.fleet_plot import FleetPoint, plot_fleet_points

ROOT = Path(__file__).resolve().parent.parent
CHECKPOINT = ROOT / "models" / "ring4_hetero.pt"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------------------------ the n-uavs list
def test_n_uavs_list_expands_to_one_world_per_fleet_size():
    s = cmp.resolve_settings({"n_users": [6, 8], "n_uavs": [1, 2, 3], "progress": False})
    worlds = s.worlds()
    assert [(w.n_users, w.n_uavs) for w in worlds] == [(6, 1), (6, 2), (6, 3), (8, 1), (8, 2), (8, 3)]
    assert s.policies == registry.FLEET_POLICIES  # a fleet, no --policies: the fleet table's policies
    # the UAVs start evenly spaced, floor(m N / M) (docs/model.md)
    assert worlds[5].start_positions().tolist() == [0, 2, 5]
    one = cmp.resolve_settings({"n_users": [6], "n_uavs": [2], "progress": False})
    assert one.n_uavs == 2 and len(one.worlds()) == 1
    with pytest.raises(ValueError, match="n_uavs"):
        cmp.resolve_settings({"n_users": [6], "n_uavs": [], "progress": False})
    with pytest.raises(ValueError, match="n_uavs"):
        cmp.resolve_settings({"n_users": [4], "n_uavs": [1, 5], "progress": False}).worlds()


@pytest.mark.parametrize("fleet,single", [
    (lambda g: Partition(), lambda g: RoundRobin(k_th=0, tie_break="low")),
    (lambda g: SpacedRoundRobin(), lambda g: RoundRobin(k_th=0, tie_break="low")),
    (lambda g: CoordinatedRule("round_robin", coordinated=True), lambda g: RoundRobin(k_th=0, tie_break="low")),
    (lambda g: CoordinatedRule("myopic", g, coordinated=True), lambda g: Myopic(g)),
    (lambda g: CoordinatedRule("whittle", g, coordinated=True), lambda g: Whittle(g)),
])
def test_a_fleet_rule_with_one_uav_is_its_single_uav_rule(fleet, single):
    """The claim behind registry.SINGLE_UAV_VERSION, checked on the fleet classes themselves (not through the
    mapping): on a one-UAV heterogeneous ring they earn exactly the single rule's return on common random
    numbers, episode by episode."""
    world = make_world("ring", 7, 2, [0.3, 0.05, 0.2, 0.1, 0.25, 0.15, 0.05], [0.9, 0.6, 0.8, 0.7, 0.85, 0.5, 0.95])
    a = evaluate(world, fleet(0.9), 0.9, episodes=300, seed=5)
    b = evaluate(world, single(0.9), 0.9, episodes=300, seed=5)
    assert a.mean_return == b.mean_return and a.hit_rate == b.hit_rate
    for name, one in registry.SINGLE_UAV_VERSION.items():
        assert registry.version_for(name, 1) == one and registry.version_for(name, 2) == name


def test_rows_line_up_one_curve_per_rule(tmp_path):
    s = cmp.resolve_settings({"n_users": [6], "n_uavs": [1, 2, 3], "episodes": 200, "progress": False,
                              "policies": "round_robin,round_robin_coordinated,partition,spaced_round_robin,"
                                          "always_stay"})
    res = cmp.compare(s.worlds(), 0.9, s)
    assert [(r.n_uavs, r.policy) for r in res.rows] == [(m, p) for m in (1, 2, 3) for p in s.policies]
    by = {(r.n_uavs, r.policy): r for r in res.rows}
    for p in ("round_robin_coordinated", "partition", "spaced_round_robin"):
        assert by[(1, p)].mean_return == by[(1, "round_robin")].mean_return
        assert by[(1, p)].detail.startswith("= round_robin with one UAV")
        assert not by[(2, p)].detail.startswith("=")
    # always-stay hovers over the start users: team return sum_j E[sum_t gamma^t x_j(t)] from the stationary
    # start (eq. 5: b_H / (1 - gamma) per UAV), so M UAVs on distinct users earn M times one UAV's
    b_h = 0.2 / (1 - 0.8 + 0.2)
    for m in (1, 2, 3):
        r = by[(m, "always_stay")]
        assert abs(r.mean_return - m * b_h / (1 - 0.9)) < r.ci95 + 0.05 * m
    paths = cmp.write_outputs(res, tmp_path, "fleet test")
    wide = cmp.wide_table(res).splitlines()
    assert wide[0].startswith("| N | M | round_robin |") and [ln.split("|")[2].strip() for ln in wide[2:]] == \
        ["1", "2", "3"]
    header = Path(paths["csv"]).read_text().splitlines()[0].split(",")
    assert "n_uavs" in header
    png = Path(paths["plot"]).read_bytes()
    assert png[:8] == PNG_MAGIC and len(png) > 10_000
    assert [w["n_uavs"] for w in json.loads(Path(paths["json"]).read_text())["worlds"]] == [1, 2, 3]


def test_fleet_plot_function_writes_the_file(tmp_path):
    pts = [FleetPoint(32, m, p, v * m, 0.1) for m in (1, 2, 3, 4) for p, v in (("a", 3.0), ("b", 2.5))]
    pts.append(FleetPoint(32, 2, "c", None, None))  # no number: left out, not a crash
    out = plot_fleet_points(pts, ["a", "b", "c"], 0.9, tmp_path / "sub" / "fleet.png", "t")
    assert out.read_bytes()[:8] == PNG_MAGIC


def test_cli_compare_n_uavs_list_json(capsys, tmp_path):
    rc, out, err = run(capsys, "compare", "--topology", "ring", "--n-users", "6", "--n-uavs", "1,2",
                       "--policies", "myopic,myopic_coordinated", "--episodes", "100", "--out", str(tmp_path),
                       "--json")
    assert rc == 0, err
    d = json.loads(out)
    assert [w["n_uavs"] for w in d["worlds"]] == [1, 2]
    assert [(r["n_uavs"], r["policy"]) for r in d["rows"]] == [(1, "myopic"), (1, "myopic_coordinated"),
                                                                 (2, "myopic"), (2, "myopic_coordinated")]
    assert Path(d["files"]["plot"]).exists()
    rc, _, err = run(capsys, "compare", "--n-users", "6", "--n-uavs", "1,0", "--out", str(tmp_path))
    assert rc == 2 and "n_uavs" in err and len(err.strip().splitlines()) == 1


# ---------------------------------------------------------------------------------- fleet recordings
def _reader(path):
    from rerun.chunk import RrdReader

    return RrdReader(str(path))


def _scalars(reader, entity: str) -> tuple[np.ndarray, np.ndarray]:
    slots, values = [], []
    for chunk in reader.stream().filter(content=entity, has_timeline="slot", components="Scalars:scalars"):
        batch = chunk.to_record_batch()
        slots.extend(batch.column("slot").to_pylist())
        values.extend(batch.column("Scalars:scalars").to_pylist())
    order = np.argsort(slots, kind="stable")
    return np.asarray(slots)[order], np.asarray(values, dtype=float)[order]


@pytest.mark.parametrize("share", [False, True])
def test_inspect_records_every_uav_its_route_and_its_memory(tmp_path, share):
    M, N, T = 3, 8, 60
    world = make_world("ring", N, 2, 0.2, 0.8, n_uavs=M, share_observations=share)
    pol, _ = registry.make_policy("myopic_coordinated", world, 0.9)
    out = tmp_path / "fleet.rrd"
    files = record(world, pol, 0.9, out, slots=T, seed=1, name="fleet")
    r = _reader(out)
    paths = set(r.store().schema().entity_paths())
    assert {f"/world/uav/{m}" for m in range(M)} | {f"/world/route/{m}" for m in range(M)} <= paths
    assert "/world/uav" not in paths
    memories = ["/belief/team"] if share else [f"/belief/uav_{m}" for m in range(M)]
    assert {p for p in paths if p.startswith("/belief")} == set(memories)
    b_h = 0.2 / (1 - 0.8 + 0.2)   # the stationary belief of a user nobody has seen (eq. 3, k -> infinity)
    start = world.start_positions()
    for k, entity in enumerate(memories):
        slots, b = _scalars(r, entity)
        assert np.array_equal(slots, np.arange(T)) and b.shape == (T, N) and np.all((b >= 0) & (b <= 1))
        seen = set(start.tolist()) if share else {int(start[k])}
        # slot 0: a user under a UAV is known exactly (0 or 1), every other one is at b_H
        assert all(b[0, j] in (0.0, 1.0) for j in seen)
        assert np.allclose(b[0, [j for j in range(N) if j not in seen]], b_h)
    for m in range(M):
        n_pos = sum(len(c.to_record_batch()) for c in r.stream().filter(content=f"/world/uav/{m}",
                                                                          has_timeline="slot"))
        assert n_pos == T
    texts = []
    for chunk in r.stream().filter(content="/decisions", has_timeline="slot"):
        texts += [t[0] for t in chunk.to_record_batch().column("TextLog:text").to_pylist()]
    assert len(texts) == files[0]["decisions"] >= M  # every UAV decides at slot 0
    assert {t.split(":")[0] for t in texts} == {f"UAV {m}" for m in range(M)}
    verify = subprocess.run([rerun_binary(), "rrd", "verify", str(out)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr


def test_inspect_cli_flies_a_fleet_policy(capsys, tmp_path):
    rc, out, err = run(capsys, "inspect", "--policy", "partition", "--n-users", "6", "--n-uavs", "2", "--slots", "30",
                       "--out", str(tmp_path / "p.rrd"), "--json")
    assert rc == 0, err
    paths = set(_reader(tmp_path / "p.rrd").store().schema().entity_paths())
    assert {"/world/uav/0", "/world/uav/1", "/belief/uav_0", "/belief/uav_1"} <= paths


# --------------------------------------------------------------------------------------- the refusal
@pytest.mark.parametrize("argv", [
    ("evaluate", "--model", str(CHECKPOINT), "--n-uavs", "2", "--episodes", "10"),
    ("compare", "--model", str(CHECKPOINT), "--n-uavs", "2"),
    ("compare", "--model", str(CHECKPOINT), "--n-uavs", "1,2"),
    ("inspect", "--model", str(CHECKPOINT), "--n-uavs", "2"),
])
def test_a_single_uav_checkpoint_asked_to_fly_a_fleet_is_refused(capsys, tmp_path, argv):
    rc, out, err = run(capsys, *argv, "--out" if argv[0] != "evaluate" else "--json",
                       *([str(tmp_path / ("x.rrd" if argv[0] == "inspect" else "c"))] if argv[0] != "evaluate"
                         else []))
    assert rc == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "n_uavs" in lines[0] and "1 UAV" in lines[0] and "train --n-uavs" in lines[0]
    assert not (tmp_path / "x.rrd").exists() and not (tmp_path / "c").exists()
