"""The service's fast paths compute what the plain ones do: the list checks of an observation, the traced
greedy step, and the act-span tracer's arithmetic."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import cw_marl
from cw_marl.learners.dqn_policy import ObservationChecker, RecurrentMemory, compiled_step, greedy_step
from cw_marl.model import make_world

WORLD = make_world("ring", n_users=5)
CHECK = ObservationChecker(WORLD)


def _observation(position: int, flight: float, extra: list[float]) -> list[float]:
    onehot = [0.0] * WORLD.n_users
    onehot[position] = 1.0
    return onehot + [flight] + extra


values = st.sampled_from([0.0, 1.0, 0.5, -1.0, 2.0, 1.0000001, float("nan"), float("inf"), True, 0])


@settings(max_examples=400, deadline=None)
@given(position=st.integers(0, 4), flight=values, extra=st.lists(values, min_size=2, max_size=2),
       mask=st.lists(st.sampled_from([0, 1, 2, True, 0.5]), min_size=4, max_size=6),
       flip=st.integers(-1, 7))
def test_the_list_checks_accept_and_refuse_what_the_array_checks_do(position, flight, extra, mask, flip):
    obs = _observation(position, flight, extra)
    if 0 <= flip < len(obs):  # break the one-hot (or any entry) sometimes
        obs[flip] = 1.0 - obs[flip] if isinstance(obs[flip], float) else obs[flip]
    try:
        want = CHECK._arrays(obs, mask)
    except ValueError:
        with pytest.raises(ValueError):
            CHECK._lists(obs, mask)
        with pytest.raises(ValueError):  # and the public call says what the array checks say
            CHECK(obs, mask)
        return
    got = CHECK._lists(obs, mask)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    assert got[0].dtype == want[0].dtype and got[1].dtype == want[1].dtype and got[2:] == want[2:]


def test_a_refused_list_gets_the_array_checks_message():
    obs = _observation(2, 0.0, [0.0, 1.0])
    with pytest.raises(ValueError, match="action_mask allows a target user 2 cannot reach"):
        CHECK(obs, [1, 0, 0, 0, 1])  # 0 is not a neighbour of 2 on the ring of 5
    with pytest.raises(ValueError, match="one-hot position"):
        CHECK([1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [1, 1, 0, 0, 1])
    with pytest.raises(ValueError, match="arrays of numbers"):
        CHECK(["a"] * 8, [1, 1, 0, 0, 1])


@pytest.mark.parametrize("name", ["ring4_hetero", "ring5_hotcold_memory_mlp"])
def test_the_traced_greedy_step_equals_the_eager_one(name):
    """Random observations of every batch size the service sees, half of the copies in flight, memories
    from earlier steps: the same actions, Q-values and memories, bit for bit."""
    policy = cw_marl.load_policy(name)
    pol = policy.batched
    traced = compiled_step(pol)
    assert traced is not None
    env = cw_marl.ChaseOrWaitEnv(**policy.env_config, passive_users=False)
    rng = np.random.default_rng(0)
    for B in (1, 3, 17, 64):
        rows = []
        obs, _ = env.reset(seed=B)
        while len(rows) < B:
            rows.append((obs["uav_0"]["observation"], obs["uav_0"]["action_mask"]))
            legal = np.flatnonzero(obs["uav_0"]["action_mask"])
            obs, *_ = env.step({"uav_0": int(rng.choice(legal))})
            if not env.agents:
                obs, _ = env.reset(seed=B + 1000)
        o = np.stack([r[0] for r in rows])
        m = np.stack([r[1] for r in rows])
        position = o[:, : pol.net.n_users].argmax(axis=1)
        deciding = o[:, pol.net.n_users] == 0
        memory = RecurrentMemory.fresh(B, pol.hidden_size, pol.net.n_users, pol.state_shape)
        memory.state = torch.randn(memory.state.shape)
        memory.first = torch.from_numpy(rng.random((B, 1)) < 0.3)
        memory.elapsed = torch.from_numpy(rng.integers(1, 4, B))
        a1, q1, m1 = greedy_step(pol.step, o, m, position, deciding, memory)
        a2, q2, m2 = greedy_step(traced, o, m, position, deciding, memory)
        np.testing.assert_array_equal(a1, a2)
        np.testing.assert_array_equal(q1, q2)
        for f in ("state", "elapsed", "previous", "first"):
            assert torch.equal(getattr(m1, f), getattr(m2, f)), (B, f)


def test_the_tracer_reports_the_spans_of_the_slowest_acts(tmp_path):
    from cw_marl.serve.trace import SPANS, tail_shares

    # 100 acts of 1 ms in each of the 6 spans; the 2 slowest spend 20 ms more in the queue, and a GC
    # of 5 ms overlaps exactly those two
    spans = np.ones((100, len(SPANS)))
    spans[[10, 60], 1] += 20.0
    starts = np.arange(100) * 100.0
    marks = np.concatenate([starts[:, None], starts[:, None] + np.cumsum(spans, axis=1)], axis=1) / 1e3
    gc = np.array([[marks[10, 0] + 0.001, marks[10, 0] + 0.006, 2], [marks[60, 0], marks[60, 0] + 0.005, 0]])
    path = tmp_path / "t.npz"
    np.savez(path, marks=marks, gc=gc)
    out = tail_shares(path, tail=0.02)
    slow = out["slowest"]
    assert slow["acts"] == 2 and slow["total_ms"] == pytest.approx(26.0)
    assert slow["spans_ms"]["queue"] == pytest.approx(21.0) and slow["shares"]["queue"] == pytest.approx(21 / 26,
                                                                                                       abs=1e-3)
    assert out["all"]["total_ms"] == pytest.approx(6.4)
    assert out["slowest_overlapping_gc"] == 1.0 and out["all_overlapping_gc"] == pytest.approx(0.02)
    assert out["gc_generations_in_slowest"] == [0, 2]


def test_bench_refuses_the_serve_options_elsewhere(capsys):
    from helpers import run

    rc, _, err = run(capsys, "bench", "env", "--repeat", "3")
    assert rc == 2 and "--repeat, --profile and --source are options of bench serve" in err
    from cw_marl.serve.loadgen import bench_serve

    with pytest.raises(ValueError, match=r"repeat must be an integer in \[1, 100\]"):
        bench_serve(repeat=0)
    rc, _, err = run(capsys, "bench", "serve", "--source", "/nonexistent")
    assert rc == 2 and "source: /nonexistent is not a cw-marl source tree" in err
