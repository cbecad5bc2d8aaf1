"""Baselines, policy-family searches against the closed form, the policy registry and the observation layout."""

import numpy as np
import pytest

from cw_marl import registry
from cw_marl.core import BatchedCore
from cw_marl.evaluate import evaluate, horizon_for
from cw_marl.model import make_world
from cw_marl.policies.baselines import AlwaysStay, RandomPolicy, RoundRobin
from cw_marl.policies.search import MemorylessPolicy, best_memoryless, best_round_robin_threshold
from cw_marl.solvers.closed_form import solve_two_user

HOTCOLD = make_world("ring", 5, 2, [0.3, 0.05, 0.3, 0.05, 0.3], [0.9, 0.6, 0.9, 0.6, 0.9])


@pytest.mark.parametrize("policy", [AlwaysStay(), RandomPolicy(0), RoundRobin(), RoundRobin(3, "high")])
def test_baselines_only_take_legal_actions(policy):
    world = make_world("line", 4, [1, 2, 3], 0.2, 0.8)
    core = BatchedCore(world, 64, np.random.default_rng(0))
    policy.reset(core)
    for _ in range(60):
        a = policy.act(core)
        assert np.all(np.take_along_axis(core.action_mask(), a[..., None], axis=-1) == 1)
        core.step(a)


def test_round_robin_goes_to_the_neighbour_seen_longest_ago():
    world = make_world("ring", 4, 1, 0.2, 0.8)
    core = BatchedCore(world, 1, np.random.default_rng(0))
    core.covered[:] = 0
    core.k_since_seen[0, 0] = [0, 5, 9, 2]
    core.last_seen[0, 0] = [0, 0, 0, 0]
    assert RoundRobin().act(core)[0, 0] == 1  # neighbours 1 (k=5) and 3 (k=2)
    core.k_since_seen[0, 0] = [0, -1, 9, -1]  # both never seen: the tie-break decides
    assert RoundRobin(tie_break="low").act(core)[0, 0] == 1
    assert RoundRobin(tie_break="high").act(core)[0, 0] == 3


def test_horizon_makes_the_tail_negligible():
    T = horizon_for(0.9)
    assert 0.9**T < 1e-6 <= 0.9 ** (T - 1)


@pytest.mark.parametrize("p, q, n", [(0.2, 0.8, 2), (0.1, 0.9, 3)])
def test_threshold_search_finds_the_closed_form_k_th_on_two_users(p, q, n):
    """On two users the optimum is a threshold rule on k (wait-to-move regime): the search over k_th must land on
    the closed form's k_th (Section 4), and that rule's return must be the closed-form optimum."""
    world = make_world("two_user", travel_slots=n, p=p, q=q)
    exact = solve_two_user(p, q, n, 0.9)
    assert exact.regime(0) == "wait_to_move"
    thr, _ = best_round_robin_threshold(world, 0.9, episodes=2000, seed=1)
    assert thr.name == "threshold" and thr.k_th == exact.k_th[0] == exact.k_th[1]
    ev = evaluate(world, thr, 0.9, episodes=8000, seed=2)
    assert abs(ev.mean_return - exact.value_stationary()) < 2 * ev.ci95


@pytest.mark.parametrize("p, q, n, regime, idle_target", [(0.2, 0.9, 4, "always_stay", [0, 1]),
                                                          (0.3, 0.9, 1, "always_move", [1, 0])])
def test_memoryless_search_finds_the_closed_form_optimum_where_it_is_memoryless(p, q, n, regime, idle_target):
    """Where the two-user optimum never waits (always stay, always move: Section 4's regimes) it is a memoryless
    rule: the search must find it, at the closed-form value."""
    world = make_world("two_user", travel_slots=n, p=p, q=q)
    exact = solve_two_user(p, q, n, 0.9)
    assert exact.regime(0) == exact.regime(1) == regime
    table, _ = best_memoryless(world, 0.9, episodes=1000, seed=1)
    assert table[:, 0].tolist() == idle_target and table[:, 1].tolist() == [0, 1]  # stay over an active user
    ev = evaluate(world, MemorylessPolicy(table), 0.9, episodes=8000, seed=2)
    assert abs(ev.mean_return - exact.value_stationary()) < 2 * ev.ci95
    with pytest.raises(ValueError, match="no neighbour"):
        MemorylessPolicy(np.array([[2, 0], [1, 1], [2, 2], [3, 3], [4, 4]])).reset(BatchedCore(HOTCOLD, 2))


# ------------------------------------------------------------------------------------------ registry
def test_one_optimum_and_one_cap_rule_for_every_command():
    """optimal_policy is the optimum (closed form, two users) at the one cap rule; compare's optimal row and
    evaluate --vs-optimal solve that same problem."""
    from cw_marl.compare import CompareSettings, compare, versus_optimal
    from cw_marl.solvers.belief_mdp import memory_cap_for

    world = make_world("two_user", travel_slots=3, p=0.1, q=0.9)
    _, sol = registry.optimal_policy(world, 0.9)
    assert sol.memory_cap == memory_cap_for(world, registry.OPTIMAL_CAP_ERROR) and sol.cap_error <= 3e-3
    assert sol.value_stationary() == pytest.approx(solve_two_user(0.1, 0.9, 3, 0.9).value_stationary(), abs=1e-4)
    res = compare([world], 0.9, CompareSettings(episodes=200, policies=("optimal",), progress=False))
    assert f"K={sol.memory_cap}," in res.rows[0].detail
    vs = versus_optimal(world, 0.9, evaluate(world, AlwaysStay(), 0.9, episodes=200), 200, 0)
    assert vs["memory_cap"] == sol.memory_cap and vs["optimal_value_exact"] == sol.value_stationary()
    with pytest.raises(registry.PolicyUnavailableError, match="max-exact-users"):
        registry.optimal_policy(make_world("ring", 6), 0.9)


def test_optimal_cap_rule_changes_the_value_below_the_monte_carlo_noise():
    """The documented reason for OPTIMAL_CAP_ERROR = 3e-3: the 1e-3 cap moves the optimum by far less than a
    compare CI (about 0.02 at 20,000 episodes)."""
    from cw_marl.solvers.belief_mdp import memory_cap_for
    from cw_marl.solvers.value_iteration import solve

    world = make_world("ring", 3, 2, 0.2, 0.8)
    v = [solve(world, 0.9, memory_cap_for(world, tol), tolerance=1e-9).value_stationary() for tol in (3e-3, 1e-3)]
    assert memory_cap_for(world, 3e-3) < memory_cap_for(world, 1e-3)
    assert abs(v[0] - v[1]) < 1e-3


def _stay_here(world, gamma, settings):
    return AlwaysStay(), "registered in a test"


def test_registering_a_policy_is_one_entry_and_every_command_sees_it(monkeypatch, capsys, tmp_path):
    import json

    import torch

    from cw_marl.cli import main
    from cw_marl.sweep.grid import load_sweep
    from cw_marl.sweep.jobs import run_job

    assert registry.PolicySpec("x", "cw_marl.policies.search:best_memoryless").builder() is best_memoryless
    monkeypatch.setitem(registry.REGISTRY, "stay_here", registry.PolicySpec("stay_here", _stay_here))
    assert "stay_here" in registry.names() and "stay_here" not in registry.compare_defaults()
    rc = main(["compare", "--n-users", "3", "--policies", "always_stay,stay_here", "--episodes", "300",
               "--out", str(tmp_path), "--json"])
    rows = {r["policy"]: r for r in json.loads(capsys.readouterr().out)["rows"]}
    assert rc == 0 and rows["stay_here"]["detail"] == "registered in a test"
    assert rows["stay_here"]["mean_return"] == rows["always_stay"]["mean_return"]  # the same policy, same seed
    sweep = tmp_path / "s.toml"
    sweep.write_text("[grid]\nn_users = [3]\nmethod = ['stay_here']\n[evaluate]\nepisodes = 300\n")
    job = load_sweep(sweep).jobs[0]
    threads = torch.get_num_threads()
    try:
        assert run_job(job.config)["row"]["mean_return"] == rows["stay_here"]["mean_return"]
    finally:
        torch.set_num_threads(threads)  # a sweep job pins torch to one thread
    rc = main(["inspect", "--policy", "stay_here", "--n-users", "3", "--slots", "20", "--out",
               str(tmp_path / "s.rrd"), "--json"])
    assert rc == 0 and (tmp_path / "s.rrd").exists()
    rc = main(["inspect", "--policy", "no_such_policy", "--out", str(tmp_path / "x.rrd")])
    assert rc == 2 and "stay_here" in capsys.readouterr().err


def test_observation_layout_names_every_entry_of_the_core_observation():
    """ObservationLayout against the observation written out by hand from the core's state (Section 5.1)."""
    from cw_marl.core import ObservationLayout

    world = make_world("ring", 5, 2, 0.2, 0.8, obs_mode="memory")
    core = BatchedCore(world, 32, np.random.default_rng(0))
    for t in range(9):
        core.step(np.where(core.remaining > 0, core.position, (core.position + t % 2) % 5))
    L = ObservationLayout.of(world)
    obs = core.observations()
    assert L.size == obs.shape[-1] == 4 * 5 + 3 and ObservationLayout.from_size(L.size, "memory") == L
    seen = core.k_since_seen >= 0
    assert np.array_equal(obs[..., L.position], np.eye(5)[core.position])
    assert np.array_equal(obs[..., L.in_flight], core.remaining > 0)
    assert np.array_equal(obs[..., L.slots_to_arrival], core.remaining)
    assert np.array_equal(obs[..., L.covered_active], core.covered == 1)
    assert np.array_equal(obs[..., L.seen], seen)
    assert np.array_equal(obs[..., L.last_seen], np.where(seen, core.last_seen, 0))
    assert np.array_equal(obs[..., L.k_since_seen], np.where(seen, core.k_since_seen, 0))
    assert np.array_equal(core.observations("local"), obs[..., :ObservationLayout(5).size])
    low, high = L.bounds(world)
    assert np.all((obs >= low) & (obs <= high))
    with pytest.raises(ValueError, match="no memory block"):
        _ = ObservationLayout(5).seen
