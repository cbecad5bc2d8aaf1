"""Fleets: the shared team memory in the core, the exact team optimum, fleet baselines, bad input."""

import subprocess
import sys

import numpy as np
import pytest

from cw_marl.core import NEVER, BatchedCore
from cw_marl.evaluate import evaluate, paired_diff
from cw_marl.model import make_world
from cw_marl.policies import fleet
from cw_marl.policies.baselines import AlwaysMove, AlwaysStay, RandomPolicy, RoundRobin
from cw_marl.policies.index import Myopic, Whittle
from cw_marl.solvers.team_value_iteration import TeamStateSpace, check_team_solvable, solve_team, team_state_count
from cw_marl.solvers.value_iteration import solve


def _random_play(core, rng, slots):
    for _ in range(slots):
        mask = core.action_mask().astype(float)
        a = (rng.random(mask.shape) * mask).argmax(axis=-1)
        core.step(a)


# ------------------------------------------------------------------------------ shared memory (core)
def test_shared_reset_gives_every_uav_every_covered_user():
    world = make_world("ring", 6, 2, n_uavs=3, share_observations=True)
    core = BatchedCore(world, 4, np.random.default_rng(0))
    start = world.start_positions()  # 0, 2, 4
    for m in range(3):
        assert core.k_since_seen[:, m, start].tolist() == [[0, 0, 0]] * 4
        np.testing.assert_array_equal(core.last_seen[:, m, start], core.user_state[:, start])
        assert (core.k_since_seen[:, m, [1, 3, 5]] == NEVER).all()
    dec = BatchedCore(make_world("ring", 6, 2, n_uavs=3), 1, np.random.default_rng(0))
    assert dec.k_since_seen[0].tolist() == [[0, -1, -1, -1, -1, -1], [-1, -1, 0, -1, -1, -1],
                                            [-1, -1, -1, -1, 0, -1]]


@pytest.mark.parametrize("n_uavs,topology,n_users", [(2, "ring", 5), (3, "line", 6)])
def test_shared_memory_is_the_most_recent_observation_by_any_uav(n_uavs, topology, n_users):
    """The same seed and actions on a decentralised and a shared core: the shared core's memory (every
    UAV's) equals the per-user most recent observation among the decentralised UAVs' memories, and the
    users, positions and rewards agree (sharing changes what is known, not what happens)."""
    kw = dict(topology=topology, n_users=n_users, travel_slots=[1, 2, 3, 1, 2][: n_users - 1]
              if topology == "line" else 2, n_uavs=n_uavs)
    dec = BatchedCore(make_world(**kw), 64, np.random.default_rng(5))
    sha = BatchedCore(make_world(**kw, share_observations=True), 64, np.random.default_rng(5))
    rng = np.random.default_rng(1)
    for _ in range(120):
        mask = dec.action_mask().astype(float)
        a = (rng.random(mask.shape) * mask).argmax(axis=-1)
        r1 = dec.step(a).uav_reward
        r2 = sha.step(a).uav_reward
        np.testing.assert_array_equal(r1, r2)
        np.testing.assert_array_equal(dec.user_state, sha.user_state)
        # the merge, computed here from the decentralised memories by brute force
        k = dec.k_since_seen
        for b in range(0, 64, 7):
            for j in range(n_users):
                seen = [m for m in range(n_uavs) if k[b, m, j] >= 0]
                if not seen:
                    assert (sha.k_since_seen[b, :, j] == NEVER).all()
                    continue
                m = min(seen, key=lambda m: k[b, m, j])
                assert (sha.k_since_seen[b, :, j] == k[b, m, j]).all()
                assert (sha.last_seen[b, :, j] == dec.last_seen[b, m, j]).all()


def test_two_uavs_staying_over_one_active_user_serve_it_once_in_shared_mode_too():
    world = make_world("ring", 4, 2, p=0.999, q=1 - 1e-9, n_uavs=2, share_observations=True)
    core = BatchedCore(world, 1, np.random.default_rng(0))
    core.step(np.array([[1, 2]]))
    core.step(np.array([[1, 1]]))  # uav_1 flies 2 -> 1 (2 slots); uav_0 arrives at 1
    core.step(np.array([[1, 1]]))
    core.user_state[:] = 1
    core.covered[:] = 1
    r = core.step(np.array([[1, 1]])).uav_reward[0]
    assert r.tolist() == [1.0, 0.0]


def test_share_observations_flag_validated_and_in_env_kwargs():
    with pytest.raises(ValueError, match="share_observations"):
        make_world("ring", 4, share_observations="yes")
    assert "share_observations" not in make_world("ring", 4, n_uavs=2).env_kwargs()
    kw = make_world("ring", 4, n_uavs=2, share_observations=True).env_kwargs()
    assert kw["share_observations"] is True
    assert make_world(**kw).share_observations


@pytest.mark.parametrize("n_uavs", [0, 5, -1])
def test_bad_fleet_size_names_the_field(n_uavs):
    with pytest.raises(ValueError, match=r"n_uavs must be an integer in \[1, 4\]"):
        make_world("ring", 4, n_uavs=n_uavs)


@pytest.mark.parametrize("n_uavs", ["0", "5"])
def test_cli_bad_fleet_size_is_one_line_exit_2(n_uavs):
    out = subprocess.run([sys.executable, "-m", "cw_marl.cli", "solve", "--topology", "ring", "--n-users", "4",
                          "--n-uavs", n_uavs, "--json"], capture_output=True, text=True)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "n_uavs" in lines[0], out.stderr


def test_cli_solve_beyond_the_team_solver_says_so_with_the_memory():
    out = subprocess.run([sys.executable, "-m", "cw_marl.cli", "solve", "--topology", "ring", "--n-users", "6",
                          "--n-uavs", "2", "--json"], capture_output=True, text=True)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "GiB" in lines[0] and "memory_cap" in lines[0], out.stderr


@pytest.mark.parametrize("share", [False, True])
@pytest.mark.parametrize("n_uavs", [2, 3])
def test_pettingzoo_api_and_seed_tests_with_a_fleet(n_uavs, share):
    from pettingzoo.test import parallel_api_test, parallel_seed_test

    from cw_marl import ChaseOrWaitEnv

    kw = dict(topology="ring", n_users=6, n_uavs=n_uavs, obs_mode="memory", max_slots=60,
              share_observations=share)
    env = ChaseOrWaitEnv(**kw)
    assert env.world.share_observations is share
    parallel_api_test(env, num_cycles=150)
    parallel_seed_test(lambda: ChaseOrWaitEnv(**kw), num_cycles=150)


# ---------------------------------------------------------------------------------- team solver
@pytest.mark.parametrize("kw", [dict(topology="ring", n_users=4, p=0.2, q=0.8),
                                dict(topology="line", n_users=4, travel_slots=[1, 3, 2], p=[0.1, 0.3, 0.2, 0.05],
                                     q=[0.9, 0.6, 0.8, 0.7], reward=2.0),
                                dict(topology="two_user", travel_slots=3, p=0.1, q=0.9)])
def test_team_solver_with_one_uav_is_the_single_uav_solver(kw):
    """M = 1: slot-level team value iteration with flights followed to arrival is the decision-level
    belief MDP of the single-UAV solver (eqs. 9, 11-15): every state's value agrees."""
    world = make_world(**kw)
    K = 8
    single = solve(world, 0.9, K, tolerance=1e-10)
    team = solve_team(world, 0.9, K, tolerance=1e-10)
    sp = team.space
    assert sp.n_states == single.space.n_states
    for c in range(sp.n_configs):
        z = sp.configs[c, 0]
        for x in (0, 1):
            lo = sp.offset[c] + x * sp.mem_size[c]
            np.testing.assert_allclose(team.V[lo: lo + sp.mem_size[c]], single.V[z, :, x], rtol=0, atol=1e-8)
    assert team.value_stationary() == pytest.approx(single.value_stationary(), abs=1e-8)


def test_team_sweep_agrees_with_the_reference_backup():
    """At the fixed point every state's value is the max of its Q-values from the reference backup
    (:func:`_q_action`, one user at a time), and the stored greedy action attains it."""
    world = make_world("ring", 4, 2, 0.2, 0.8, n_uavs=2, share_observations=True)
    sol = solve_team(world, 0.9, 6, tolerance=1e-10)
    core = BatchedCore(world, 512, np.random.default_rng(3))
    rng = np.random.default_rng(4)
    checked = 0
    for _ in range(30):
        _random_play(core, rng, 1)
        hov = (core.remaining == 0).any(axis=1)
        st, c, _ = sol.space.state_index(core.position, core.remaining, core.last_seen[:, 0], core.k_since_seen[:, 0])
        q = sol.q_values(core.position, core.remaining, core.last_seen[:, 0], core.k_since_seen[:, 0])
        np.testing.assert_allclose(q.max(axis=1)[hov], sol.V[st][hov], atol=1e-8)
        greedy = q[np.arange(len(st)), sol.policy[st]]
        np.testing.assert_allclose(greedy[hov], sol.V[st][hov], atol=1e-8)
        checked += int(hov.sum())
    assert checked > 5000


def test_team_state_count_matches_the_space_and_refusals_name_the_field():
    world = make_world("ring", 4, 2, n_uavs=2, share_observations=True)
    assert team_state_count(world, 7) == TeamStateSpace(world, 7).n_states
    with pytest.raises(ValueError, match="share_observations"):
        check_team_solvable(make_world("ring", 4, 2, n_uavs=2), 7)
    with pytest.raises(ValueError, match="GiB"):
        check_team_solvable(make_world("ring", 6, 2, n_uavs=2, share_observations=True), 12)
    with pytest.raises(ValueError, match="memory_cap"):
        check_team_solvable(world, 2)


def test_mpi_and_plain_value_iteration_reach_the_same_optimum():
    world = make_world("ring", 4, 2, 0.2, 0.8, n_uavs=2, share_observations=True)
    a = solve_team(world, 0.9, 6, tolerance=1e-9)
    b = solve_team(world, 0.9, 6, tolerance=1e-9, evaluation_sweeps=5)
    np.testing.assert_allclose(a.V, b.V, atol=1e-8)
    ev = solve_team(world, 0.9, 6, tolerance=1e-9, policy=a.policy)
    np.testing.assert_allclose(ev.V, a.V, atol=1e-8)


@pytest.mark.slow
@pytest.mark.parametrize("kw", [dict(topology="ring", n_users=3, p=0.2, q=0.8),
                                dict(topology="ring", n_users=4, p=[0.3, 0.05, 0.3, 0.05], q=[0.9, 0.6, 0.9, 0.6])])
def test_team_optimum_agrees_with_monte_carlo_of_its_own_policy(kw):
    """The greedy joint policy run on the core (shared memory) returns V(standard start) within the CI
    (cap error 0.6^16 < 3e-4 in belief); on a decentralised core it merges the memories itself and
    takes the very same actions, so it earns the very same returns."""
    world = make_world(**kw, n_uavs=2, share_observations=True)
    sol = solve_team(world, 0.9, 16, tolerance=1e-8, evaluation_sweeps=5)
    pol = fleet.TeamOptimal(sol)
    ev = evaluate(world, pol, 0.9, episodes=20000, seed=11)
    assert abs(ev.mean_return - sol.value_stationary()) < ev.ci95 + 2e-3, (ev.mean_return, ev.ci95)
    dec = evaluate(make_world(**kw, n_uavs=2), pol, 0.9, episodes=2000, seed=12)
    same = evaluate(world, pol, 0.9, episodes=2000, seed=12)
    np.testing.assert_array_equal(dec.returns, same.returns)


def _fleet_policies(gamma):
    return [AlwaysStay(), AlwaysMove(), RandomPolicy(seed=0), RoundRobin(), RoundRobin(k_th=3, tie_break="high"),
            Myopic(gamma), Whittle(gamma),
            fleet.CoordinatedRule("round_robin", coordinated=True),
            fleet.CoordinatedRule("round_robin", coordinated=True, k_th=3),
            fleet.CoordinatedRule("myopic", gamma, coordinated=True),
            fleet.CoordinatedRule("whittle", gamma, coordinated=True),
            fleet.Partition(), fleet.SpacedRoundRobin()]


@pytest.mark.slow
@pytest.mark.parametrize("share", [True, False])
def test_team_optimum_is_at_least_every_fleet_policy(share):
    """Ring N = 4, M = 2: the shared-observation team optimum (the exact oracle) is >= every fleet
    baseline's Monte Carlo return (paired on common random numbers, within the CI), shared or not."""
    gamma = 0.9
    shared = make_world("ring", 4, 2, 0.2, 0.8, n_uavs=2, share_observations=True)
    world = shared if share else make_world("ring", 4, 2, 0.2, 0.8, n_uavs=2)
    sol = solve_team(shared, gamma, 14, tolerance=1e-7, evaluation_sweeps=5)
    opt = evaluate(world, fleet.TeamOptimal(sol), gamma, episodes=4000, seed=3)
    for pol in _fleet_policies(gamma):
        ev = evaluate(world, pol, gamma, episodes=4000, seed=3)
        d, ci = paired_diff(ev, opt)
        assert d <= ci, (pol.name, ev.mean_return, opt.mean_return, d, ci)
        assert ev.mean_return <= sol.value_stationary() + ev.ci95, pol.name


# --------------------------------------------------------------------------------------- baselines
@pytest.mark.parametrize("share", [False, True])
def test_uncoordinated_rules_act_as_the_single_uav_rules(share):
    gamma = 0.9
    world = make_world("ring", 6, [1, 2, 3, 1, 2, 2], [0.1, 0.3, 0.2, 0.1, 0.25, 0.15], 0.8, n_uavs=3,
                       share_observations=share)
    core = BatchedCore(world, 256, np.random.default_rng(2))
    rng = np.random.default_rng(3)
    pairs = [(fleet.CoordinatedRule("round_robin", coordinated=False), RoundRobin()),
             (fleet.CoordinatedRule("round_robin", coordinated=False, k_th=4, tie_break="high"),
              RoundRobin(k_th=4, tie_break="high")),
             (fleet.CoordinatedRule("myopic", gamma, coordinated=False), Myopic(gamma)),
             (fleet.CoordinatedRule("whittle", gamma, coordinated=False), Whittle(gamma))]
    for a, b in pairs:
        a.reset(core)
        b.reset(core)
    for _ in range(60):
        for a, b in pairs:
            np.testing.assert_array_equal(a.act(core), b.act(core), err_msg=a.name)
        _random_play(core, rng, 1)


@pytest.mark.parametrize("rule", ["round_robin", "myopic", "whittle"])
def test_coordinated_rules_never_send_two_uavs_to_one_user_while_independent_ones_do(rule):
    world = make_world("ring", 5, 2, 0.2, 0.8, n_uavs=2, share_observations=True)
    ind = fleet.collisions(world, fleet.CoordinatedRule(rule, 0.9, coordinated=False), 0.9, episodes=500)
    co = fleet.collisions(world, fleet.CoordinatedRule(rule, 0.9, coordinated=True), 0.9, episodes=500)
    assert co["same_heading"] == 0.0 and co["co_located"] == 0.0
    assert ind["same_heading"] > 0.01  # with one team memory both UAVs chase the same stale user


def test_coordinated_actions_are_legal_and_distinct_with_three_uavs():
    world = make_world("ring", 7, 2, 0.2, 0.8, n_uavs=3)
    core = BatchedCore(world, 512, np.random.default_rng(0))
    pol = fleet.CoordinatedRule("myopic", 0.9)
    pol.reset(core)
    for _ in range(100):
        a = pol.act(core)
        mask = core.action_mask()
        assert np.take_along_axis(mask, a[..., None], axis=-1).all()
        s = np.sort(a, axis=1)
        assert not (np.diff(s, axis=1) == 0).any()
        core.step(a)


def test_partition_keeps_each_uav_in_its_part():
    world = make_world("ring", 8, 2, 0.2, 0.8, n_uavs=3)
    assert fleet.partition(world).tolist() == [0, 0, 1, 1, 1, 2, 2, 2]  # starts 0, 2, 5: blocks [0, 2), ...
    core = BatchedCore(world, 256, np.random.default_rng(0))
    pol = fleet.Partition()
    pol.reset(core)
    visited = np.zeros((3, 8), dtype=bool)
    for _ in range(300):
        core.step(pol.act(core))
        for m in range(3):
            visited[m, core.position[:, m]] = True
    for m in range(3):
        assert set(np.flatnonzero(visited[m])) == set(np.flatnonzero(fleet.partition(world) == m))
    # other graphs: the nearest start by travel; on a street grid with equal edges that is the Manhattan
    # distance (ties to the lower UAV index)
    grid = make_world(topology="grid", n_users=12, grid="3x4", n_uavs=3)
    cell = np.array([divmod(u, 4) for u in range(12)])
    starts = grid.start_positions()
    manhattan = np.abs(cell[:, None, :] - cell[None, starts, :]).sum(axis=-1)  # [user, uav]
    assert fleet.partition(grid).tolist() == manhattan.argmin(axis=1).tolist()


def test_spaced_round_robin_flies_one_way_and_never_bunches():
    world = make_world("ring", 6, 2, 0.2, 0.8, n_uavs=2)
    core = BatchedCore(world, 256, np.random.default_rng(0))
    pol = fleet.SpacedRoundRobin()
    pol.reset(core)
    for _ in range(200):
        a = pol.act(core)
        hov = core.remaining == 0
        moved = hov & (a != core.position)
        assert ((a - core.position) % 6 == 1)[moved].all()
        assert (a[:, 0] != a[:, 1]).all()
        core.step(a)
    with pytest.raises(ValueError, match="ring"):
        pol.reset(BatchedCore(make_world("line", 4, n_uavs=2), 1))


def test_team_memory_merges_decentralised_memories():
    world = make_world("ring", 5, 1, n_uavs=2)
    core = BatchedCore(world, 8, np.random.default_rng(0))
    _random_play(core, np.random.default_rng(1), 40)
    last, k = fleet.team_memory(core)
    kk = np.where(core.k_since_seen < 0, 10**9, core.k_since_seen)
    np.testing.assert_array_equal(np.where(kk.min(axis=1) == 10**9, -1, kk.min(axis=1)), k)
    assert last.shape == (8, 5)


def test_registry_builds_every_fleet_policy_and_the_team_optimum():
    from cw_marl import registry

    world = make_world("ring", 4, 2, 0.2, 0.8, n_uavs=2, share_observations=True)
    s = registry.PolicySettings(episodes=200, search_episodes=100)
    values = {}
    for name in registry.FLEET_POLICIES:
        ev, detail = registry.run_policy(name, world, 0.9, s)
        assert ev is not None, (name, detail)
        values[name] = ev
    assert "team value iteration" in registry.make_policy("optimal", world, 0.9, s)[1]
    best = values.pop("optimal")  # the exact team optimum: no rule beats it beyond the two CIs
    assert all(ev.mean_return <= best.mean_return + ev.ci95 + best.ci95 for ev in values.values()), values
    with pytest.raises(registry.PolicyUnavailableError, match="ring"):
        registry.make_policy("spaced_round_robin", make_world("line", 4, n_uavs=2), 0.9, s)


def test_cli_compare_runs_a_shared_fleet(tmp_path):
    import json

    out = subprocess.run([sys.executable, "-m", "cw_marl.cli", "compare", "--topology", "ring", "--n-users", "3",
                          "--n-uavs", "2", "--share-observations", "--policies",
                          "optimal,myopic,myopic_coordinated,partition", "--episodes", "100", "--out", str(tmp_path),
                          "--json"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["worlds"][0]["n_uavs"] == 2 and res["worlds"][0]["share_observations"] is True
    assert [r["policy"] for r in res["rows"]] == ["optimal", "myopic", "myopic_coordinated", "partition"]
    rows = {r["policy"]: r for r in res["rows"]}
    # every row has a return, and no rule is above the exact team optimum beyond the two CIs
    assert all(isinstance(r["mean_return"], float) for r in rows.values())
    best = rows.pop("optimal")
    assert all(r["mean_return"] <= best["mean_return"] + r["ci95"] + best["ci95"] for r in rows.values()), rows


@pytest.mark.parametrize("N,p,q", [(4, [0.3, 0.05], [0.9, 0.6]), (5, [0.2, 0.1, 0.3], [0.8, 0.7, 0.85])])
def test_team_evaluation_of_always_stay_is_the_closed_form(N, p, q):
    """Joint action 0 everywhere (every hovering UAV stays) from the standard start earns
    sum_m b_H(z_m) / (1 - gamma) (eq. 5: each covered user stays stationary); the optimum is at least that,
    and on the hot/cold ring N = 4 (both UAVs over hot users) it is exactly that: 2 x 0.75 / 0.1 = 15."""
    world = make_world("ring", N, 2, [p[i % len(p)] for i in range(N)], [q[i % len(q)] for i in range(N)],
                       n_uavs=2, share_observations=True)
    K = 4  # any cap: the covered users' beliefs are exact
    space = TeamStateSpace(world, K)
    stay = solve_team(world, 0.9, K, tolerance=1e-10, policy=np.zeros(space.n_states, dtype=np.int16))
    closed = world.activity.b_H[world.start_positions()].sum() / (1 - 0.9)
    assert stay.value_stationary() == pytest.approx(closed, abs=1e-8)
    opt = solve_team(world, 0.9, K, tolerance=1e-10)
    assert opt.value_stationary() >= closed - 1e-9
    if N == 4:
        assert closed == pytest.approx(15.0) and opt.value_stationary() == pytest.approx(15.0, abs=1e-8)
