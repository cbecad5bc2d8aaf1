"""The per-user Q-network (``network = "per_user"``): one set of weights for any N and any graph."""

import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict

import cw_marl
from cw_marl.cli import main
from cw_marl.envs.torchrl_env import ChaseOrWaitTorchEnv
from cw_marl.learners.dqn import (
    Collector,
    DQNConfig,
    QNetwork,
    check_target_recompute,
    feature_size,
    make_replay,
    n_max_of,
    reshape_slices,
)
from cw_marl.learners.dqn_policy import save_checkpoint
from cw_marl.learners.dqn_train import train
from cw_marl.learners.networks import n_parameters
from cw_marl.model import make_world
from cw_marl.model.validation import ConfigError

WORLD4 = make_world("ring", 4, 2, [0.1, 0.2, 0.15, 0.3], [0.9, 0.8, 0.85, 0.75], max_slots=40)
TINY = DQNConfig(network="per_user", batch_envs=16, steps_per_collect=8, learning_starts=128, replay_frames=4096,
                 slice_len=16, slices_per_batch=8, burn_in=4, total_frames=384, eval_every_frames=384,
                 eval_episodes=32, max_slots=40, eps_frames=300, opening_slices=2, opening_replay=64)


def _net(world, cfg=TINY):
    return QNetwork(world.n_users, cfg, world.obs_mode, travel=world.topology.travel)


def test_parameter_count_does_not_depend_on_n_or_the_graph():
    worlds = [make_world("ring", n, 2) for n in (3, 8, 64)] + [make_world("line", 8, 3), make_world("grid", grid="3x4")]
    counts = {n_parameters(_net(w, DQNConfig(network="per_user"))) for w in worlds}
    assert len(counts) == 1
    # the GRU network's input layer is sized by N: the same count would mean the check measures nothing
    gru = {n_parameters(QNetwork(w.n_users, DQNConfig())) for w in worlds[:3]}
    assert len(gru) == 3
    # and no weight is tied to the world: the state dicts have the same keys and shapes
    a, b = _net(worlds[0]).state_dict(), _net(worlds[3]).state_dict()
    assert {k: v.shape for k, v in a.items()} == {k: v.shape for k, v in b.items()}


@pytest.mark.parametrize("network", ["per_user", "belief"])
def test_plain_tensor_greedy_step_equals_the_tensordict_path(network):
    torch.manual_seed(1)
    world = make_world("line", 5, [1, 2, 3, 1], [0.1, 0.3, 0.2, 0.05, 0.4], [0.9, 0.5, 0.6, 0.97, 0.45])
    net = QNetwork(world.n_users, DQNConfig(network=network), world.obs_mode, travel=world.topology.travel,
                   activity=(world.activity.p, world.activity.q)).eval()
    H = 64 if network == "per_user" else 0  # belief: no cell, the state is the exact memory only
    B, N = 64, world.n_users
    feats = torch.zeros(B, feature_size(N, "local", previous_position=True))
    pos = torch.randint(0, N, (B,))
    feats[torch.arange(B), pos] = 1.0
    feats[:, N + 2] = (torch.rand(B) < 0.5).float()                       # covered user active
    feats[:, N + 3] = torch.randint(0, 4, (B,)).float() / n_max_of(world)  # slots of the previous decision
    state = torch.randn(B, *net.state_shape).abs()
    first = torch.rand(B, 1) < 0.3
    mask = torch.from_numpy(world.topology.stay_or_neighbour[pos.numpy()].astype(bool))
    with torch.no_grad():
        td = net.greedy(TensorDict({"features": feats, "action_mask": mask, "recurrent_state": state,
                                    "is_init": first}, batch_size=[B]))
        action, q, nxt = net.greedy_step(feats, mask, state, first)
    assert torch.equal(td["action"], action)
    assert torch.equal(td["action_value"], q)
    assert torch.equal(td[("next", "recurrent_state")], nxt)
    assert nxt.shape == (B, N, H + 3)
    assert bool(mask[torch.arange(B), action].all())
    # the memory channels: the current user was just seen (k = 0, u = what is seen now)
    assert torch.equal(nxt[torch.arange(B), pos, H], torch.ones(B))
    assert torch.equal(nxt[torch.arange(B), pos, H + 1], feats[:, N + 2])
    assert torch.equal(nxt[torch.arange(B), pos, H + 2], torch.zeros(B))


def test_collector_and_replay_keep_per_user_states_and_slices_recompute_step_by_step():
    net = _net(WORLD4)
    policy, _ = net.exploring(TINY)
    env = ChaseOrWaitTorchEnv(batch_size=TINY.batch_envs, seed=0, world=WORLD4, decision_level=True)
    col = Collector(env, net, policy, TINY.hidden, n_max_of(WORLD4))
    rb = make_replay(TINY)
    rows = torch.cat([col.collect(8) for _ in range(6)], dim=1)  # [B, 48]: episodes of 40 slots, several
    rb.extend(rows)
    state = rows["recurrent_state"]
    assert state.shape == (TINY.batch_envs, 48, 4, TINY.hidden + 3)
    starts = rows["episode_start"]
    assert starts[:, 0].all() and starts[:, 1:].any()
    assert float(state[starts].abs().max()) == 0.0 and float(state[~starts].abs().amax(dim=(-1, -2)).min()) > 0
    # the memory channel k: slots since seen, 0 at the user just seen, at most the episode length
    k = state[..., -1]
    assert float(k.min()) >= 0.0 and float(k.max()) <= WORLD4.max_slots
    batch = reshape_slices(rb.sample(), TINY)
    assert batch["recurrent_state"].shape == (TINY.slices_per_batch, TINY.slice_len, 4, TINY.hidden + 3)
    assert check_target_recompute(net, batch) < 1e-5


def test_checkpoint_trained_on_four_users_runs_on_nine_and_on_a_line(tmp_path, capsys):
    res = train(WORLD4, TINY, "pu4", logs_dir=tmp_path / "logs", progress=False)
    assert 300 <= res.frames <= 1000 and res.updates > 0
    for world in (make_world("ring", 9, 2, 0.2, 0.8), make_world("line", 6, [1, 3, 2, 1, 2], 0.3, 0.7)):
        pol = cw_marl.load_policy(res.model_path, world=world)
        assert pol.world.n_users == world.n_users
        env = cw_marl.ChaseOrWaitEnv(**pol.env_config)
        obs, _ = env.reset(seed=0)
        pol.reset()
        for _ in range(60):
            mask = obs["uav_0"]["action_mask"]
            action = pol.act(obs)
            q = pol.last_q_values
            assert mask[action["uav_0"]] == 1 and q.shape == (world.n_users,)
            # a finite Q-value for every legal target, every masked one below them, the action the best legal one
            assert np.isfinite(q[mask == 1]).all() and np.all(q[mask == 0] < q[mask == 1].min())
            assert q[action["uav_0"]] == q.max()
            obs, *_ = env.step(action)
        # the env's default action space (stay or a neighbour) is refused in one line that names the flag
        neighbour = cw_marl.ChaseOrWaitEnv(**{k: v for k, v in pol.env_config.items() if k != "action_space"})
        obs, _ = neighbour.reset(seed=0)
        with pytest.raises(ValueError, match="action_space='target'"):
            pol.act(obs)
    rc = main(["evaluate", "--model", str(res.model_path), "--n-users", "9", "--p", "0.2", "--q", "0.8",
               "--episodes", "256", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["episodes"] == 256 and np.isfinite(out["mean_return"])
    rc = main(["evaluate", "--model", str(res.model_path), "--topology", "line", "--n-users", "7",
               "--p", "0.2", "--q", "0.8", "--episodes", "256", "--json"])
    assert rc == 0 and np.isfinite(json.loads(capsys.readouterr().out)["mean_return"])


def test_a_gru_checkpoint_on_another_n_is_refused_in_one_line(tmp_path, capsys):
    cfg = DQNConfig(max_slots=40)
    path = save_checkpoint(tmp_path / "gru.pt", WORLD4, cfg, QNetwork(4, cfg))
    with pytest.raises(ConfigError, match="input size depends on N"):
        cw_marl.load_policy(path, world=make_world("ring", 9))
    rc = main(["evaluate", "--model", str(path), "--n-users", "9", "--p", "0.2", "--q", "0.8", "--json"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "N = 9" in err and "per_user" in err
    # the same N on another graph is the same input size: it runs
    pol = cw_marl.load_policy(path, world=make_world("line", 4, 2, 0.2, 0.8, max_slots=40))
    assert pol.world.topology.name == "line"


def test_an_unknown_network_name_is_one_line_naming_the_field(tmp_path, capsys):
    rc = main(["train", "--network", "transformer", "--n-users", "3", "--no-optimum"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "network" in err and "per_user" in err
    cfg = tmp_path / "x.toml"
    cfg.write_text('[env]\nn_users = 3\n[learner]\nnetwork = "lstm"\n')
    rc = main(["train", "--config", str(cfg), "--no-optimum"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "network" in err


@pytest.mark.slow
@pytest.mark.parametrize("network", ["per_user", "belief"])
def test_per_user_learns_the_two_user_optimum(tmp_path, network):
    """Two users 3 slots apart, sticky users (p = 0.1, q = 0.9): the optimum (closed form, eqs. 6-11) moves
    only after the covered user was idle long enough; always staying scores 92% of it. About 30 s here."""
    from cw_marl.compare import versus_optimal
    from cw_marl.evaluate import evaluate
    from cw_marl.solvers.closed_form import solve_two_user

    world = make_world("two_user", travel_slots=3, p=0.1, q=0.9, max_slots=100)
    cfg = DQNConfig(network=network, batch_envs=32, learning_starts=1000, replay_frames=20_000,
                    total_frames=20_000, eps_frames=10_000, eval_every_frames=20_000, eval_episodes=500,
                    max_slots=100, slice_len=16, burn_in=4, slices_per_batch=16, opening_slices=4,
                    opening_replay=512, updates_per_collect=4, lr=3e-3, seed=0)
    res = train(world, cfg, "pu2", logs_dir=tmp_path / "logs", progress=False)
    pol = cw_marl.load_policy(res.model_path)
    ev = evaluate(pol.world, pol.batched, 0.9, episodes=4000, seed=7)
    vs = versus_optimal(pol.world, 0.9, ev, 4000, 7)  # the exact optimum's policy on the same episodes
    exact = solve_two_user(0.1, 0.9, 3, 0.9)
    assert vs["optimal_value_exact"] == pytest.approx(exact.value_stationary(), rel=1e-3)
    assert vs["ratio_to_optimal"] >= 0.97, vs


def test_the_policy_service_runs_a_per_user_checkpoint_like_load_policy(tmp_path):
    """The service's sessions hold the per_user network's [N, H + 3] state, not the GRU's [1, H]."""
    import asyncio

    import httpx

    from cw_marl.serve.app import ServeSettings, create_app

    torch.manual_seed(3)
    world = make_world("ring", 5, 2, 0.2, 0.8, max_slots=30)
    save_checkpoint(tmp_path / "pu5.pt", world, TINY, _net(world))
    local = cw_marl.load_policy(tmp_path / "pu5.pt")
    app = create_app(ServeSettings(models_dir=tmp_path))
    env = cw_marl.ChaseOrWaitEnv(**local.env_config)
    obs, _ = env.reset(seed=0)
    local.reset()

    async def go():
        nonlocal obs
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as c:
            sid = (await c.post("/v1/sessions", json={"model": "pu5"})).json()["session_id"]
            for slot in range(30):
                o = obs["uav_0"]
                r = await c.post(f"/v1/sessions/{sid}/act", json={
                    "observation": o["observation"].tolist(), "action_mask": o["action_mask"].astype(int).tolist(),
                    "slot": slot})
                assert r.status_code == 200, r.text
                a = local.act(obs)
                assert r.json()["action"] == a["uav_0"], f"slot {slot}"
                obs, *_ = env.step(a)

    asyncio.run(go())


# ------------------------------------------------------------------ user_model: the users' model as inputs
def test_user_model_inputs_are_the_beliefs_of_eqs_2_to_5():
    from cw_marl.learners.networks import N_INPUTS
    from cw_marl.model.activity import forward, stationary_belief

    # a fast-mixing user (0), a sticky one (1), lambda = 0.01 (2) and a line with uneven travel
    world = make_world("line", 4, [1, 3, 2], [0.3, 0.02, 0.4, 0.1], [0.4, 0.97, 0.41, 0.8])
    cfg = DQNConfig(network="per_user", user_model=True, encoder=8, hidden=8, head=8)
    net = QNetwork(4, cfg, world.obs_mode, travel=world.topology.travel,
                   activity=(world.activity.p, world.activity.q)).per_user
    rng = np.random.default_rng(3)
    B, N = 32, 4
    pos = rng.integers(0, N, B)
    covered = rng.integers(0, 2, B)
    elapsed = rng.integers(1, 4, B)
    seen = rng.integers(0, 2, (B, N)).astype(float)
    u = rng.integers(0, 2, (B, N)) * seen
    k = rng.integers(0, 30, (B, N)) * seen
    feats = torch.zeros(B, feature_size(N, "local", previous_position=True))
    feats[torch.arange(B), torch.from_numpy(pos)] = 1.0
    feats[:, N + 2] = torch.from_numpy(covered).float()
    feats[:, N + 3] = torch.from_numpy(elapsed).float() / n_max_of(world)
    memory = torch.from_numpy(np.stack([seen, u, k], -1)).float()
    x, after = net._memory_inputs(feats, torch.ones(B, N, dtype=torch.bool), memory)
    x = x.permute(1, 2, 0)  # [B, N, F]
    assert x.shape == (B, N, N_INPUTS + 4)
    # the expected memory after the observation, then the beliefs from cw_marl.model.activity
    here = np.eye(N)[pos] > 0
    seen2 = np.where(here, 1, seen)
    u2 = np.where(here, covered[:, None], u)
    k2 = np.where(here, 0, (k + elapsed[:, None]) * seen)
    p, q = world.activity.p, world.activity.q
    b_h = stationary_belief(p, q)
    belief = np.where(seen2 > 0, forward(u2, p, q, k2.astype(int)), b_h)
    on_arrival = forward(belief, p, q, world.topology.travel[pos].astype(int))
    np.testing.assert_allclose(after.numpy(), np.stack([seen2, u2, k2], -1), atol=1e-6)
    np.testing.assert_allclose(x[..., N_INPUTS].numpy(), belief, atol=1e-5)
    np.testing.assert_allclose(x[..., N_INPUTS + 1].numpy(), on_arrival, atol=1e-5)
    np.testing.assert_allclose(x[..., N_INPUTS + 2].numpy(), np.broadcast_to(b_h, (B, N)), atol=1e-6)
    np.testing.assert_allclose(x[..., N_INPUTS + 3].numpy(), np.broadcast_to(q - p, (B, N)), atol=1e-6)
    # the belief network: the same inputs, then gamma, the flight's discount gamma^n and the travel-discounted
    # index (1 - gamma) gamma^n T^n(b) / (1 - gamma q), n the travel slots to the target (0: stay)
    g = 0.9
    belief_net = QNetwork(4, DQNConfig(network="belief", gamma=g, encoder=8, head=8), world.obs_mode,
                          travel=world.topology.travel, activity=(p, q)).per_user
    xb, _ = belief_net._memory_inputs(feats, torch.ones(B, N, dtype=torch.bool), memory)
    xb = xb.permute(1, 2, 0)
    n = world.topology.travel[pos]
    assert xb.shape == (B, N, N_INPUTS + 4 + 3)
    np.testing.assert_allclose(xb[..., :N_INPUTS + 4].numpy(), x.numpy(), atol=1e-6)
    np.testing.assert_allclose(xb[..., -3].numpy(), np.full((B, N), g), atol=1e-7)
    np.testing.assert_allclose(xb[..., -2].numpy(), g ** n, rtol=1e-5)
    np.testing.assert_allclose(xb[..., -1].numpy(), (1 - g) * g ** n * on_arrival / (1 - g * q), rtol=1e-4, atol=1e-6)


def test_user_model_needs_per_user_and_a_checkpoint_takes_the_new_worlds_users(tmp_path):
    with pytest.raises(ConfigError, match="user_model = true needs network = 'per_user'"):
        DQNConfig(user_model=True).validated()
    with pytest.raises(ConfigError, match="user_model must be true or false"):
        DQNConfig(network="per_user", user_model=1).validated()
    cfg = DQNConfig(network="per_user", user_model=True, max_slots=40)
    with pytest.raises(ConfigError, match="needs the users' p and q"):
        QNetwork(4, cfg, travel=WORLD4.topology.travel)
    net = QNetwork(4, cfg, travel=WORLD4.topology.travel, activity=(WORLD4.activity.p, WORLD4.activity.q))
    # p and q are the world's, not weights: nothing of them is in the state dict
    assert not any("lam" in k or "b_h" in k for k in net.state_dict())
    path = save_checkpoint(tmp_path / "um.pt", WORLD4, cfg, net)
    other = make_world("ring", 9, 2, [0.05] * 3 + [0.3] * 6, [0.97] * 3 + [0.5] * 6)
    pol = cw_marl.load_policy(path, world=other)
    np.testing.assert_allclose(pol.net.per_user.b_h.numpy(), other.activity.b_H, rtol=1e-6)
    # the batched form built for one world refuses a world with other users (its buffers are the old ones)
    from cw_marl.core import BatchedCore

    same_graph = make_world("ring", 9, 2, 0.2, 0.8)
    with pytest.raises(ValueError, match="user_model"):
        pol.batched.reset(BatchedCore(same_graph, 4))
    # a checkpoint from before the key trained without it
    from cw_marl.learners.dqn_policy import learner_as_trained

    old = {k: v for k, v in DQNConfig().to_dict().items() if k != "user_model"}
    assert learner_as_trained(old)["user_model"] is False


def test_train_user_model_flag_reaches_the_config_and_needs_per_user(capsys):
    from cw_marl.learners.dqn_train import resolve_options

    _, _, cfg = resolve_options(None, {"n_users": 3, "network": "per_user", "user_model": True})
    assert cfg.user_model is True and cfg.network == "per_user"
    _, _, cfg = resolve_options(None, {"n_users": 3, "network": "per_user", "user_model": None})
    assert cfg.user_model is False  # not given: the default
    rc = main(["train", "--user-model", "--n-users", "3", "--no-optimum"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "user_model" in err and "per_user" in err


# ------------------------------------------------------------------ belief: no cell, the users' model as inputs
def test_auto_network_is_the_gru_on_sparse_graphs_and_belief_where_a_decision_has_many_targets(tmp_path):
    from cw_marl.learners.dqn import AUTO_GRU_MAX_TARGETS, auto_network
    from cw_marl.learners.dqn_policy import learner_as_trained, read_checkpoint
    from cw_marl.model import draws

    # targets of a decision = 1 (stay) + the neighbours: 3 on a ring, N on a complete graph
    assert AUTO_GRU_MAX_TARGETS == 18
    assert auto_network(make_world("ring", 64).topology.travel) == "gru"
    assert auto_network(make_world("complete", 18).topology.travel) == "gru"     # 18 targets
    assert auto_network(make_world("complete", 19).topology.travel) == "belief"  # 19 targets
    # every ring, line and geometric draw of the many-users study keeps the GRU it was measured with
    for d in draws.draws():
        assert DQNConfig(gamma=d["gamma"]).for_world(draws.world(d)).network == "gru", d["id"]
    for d in draws.complete_draws():
        assert DQNConfig(gamma=d["gamma"]).for_world(draws.world(d)).network == "belief", d["id"]
    # a run records the resolved network, and its checkpoint loads as that network
    world = make_world("complete", 20, 1, [0.3] * 4 + [0.05] * 16, [0.85] * 4 + [0.95] * 16, max_slots=20)
    cfg = DQNConfig(batch_envs=8, steps_per_collect=4, learning_starts=32, replay_frames=1024, slice_len=8,
                    slices_per_batch=4, burn_in=2, total_frames=64, eval_every_frames=64, eval_episodes=8,
                    max_slots=20, opening_slices=0, encoder=8, head=8)
    assert cfg.network == "auto" and DQNConfig().encoder is None
    # auto's belief network has its own layer sizes; sizes given explicitly are kept
    assert (DQNConfig().for_world(world).encoder, DQNConfig().for_world(world).head) == (16, 32)
    assert DQNConfig(encoder=24).for_world(world).encoder == 24
    assert (DQNConfig().for_world(WORLD4).network, DQNConfig().for_world(WORLD4).encoder) == ("gru", 64)
    res = train(world, cfg, "auto20", logs_dir=tmp_path / "logs", progress=False)
    assert read_checkpoint(res.model_path)["learner"]["network"] == "belief"
    pol = cw_marl.load_policy(res.model_path)
    assert pol.net.network == "belief" and pol.net.state_shape == (20, 3)
    # a checkpoint from before the key trained the GRU, whatever its world
    old = {k: v for k, v in DQNConfig().to_dict().items() if k != "network"}
    assert learner_as_trained(old)["network"] == "gru"


def test_belief_network_has_no_cell_and_its_weights_fit_any_world():
    worlds = [make_world("ring", 3), make_world("complete", 40), make_world("line", 8, 3)]
    nets = [QNetwork(w.n_users, DQNConfig(network="belief"), travel=w.topology.travel,
                     activity=(w.activity.p, w.activity.q)) for w in worlds]
    assert len({n_parameters(n) for n in nets}) == 1
    assert not any("cell" in k for k in nets[0].state_dict())
    assert nets[1].state_shape == (40, 3)  # seen, u, k per user: 400k decisions x 128 users x 3 floats = 614 MB
    with pytest.raises(ConfigError, match="needs the users' p and q"):
        QNetwork(3, DQNConfig(network="belief"), travel=worlds[0].topology.travel)


@pytest.mark.parametrize("network", ["per_user", "belief"])
def test_the_split_head_is_the_head_on_the_concatenated_inputs(network):
    torch.manual_seed(0)
    net = QNetwork(6, DQNConfig(network=network, encoder=8, hidden=8, head=8),
                   travel=make_world("ring", 6).topology.travel, activity=(np.full(6, 0.2), np.full(6, 0.8))).per_user
    W = 8
    F = net.head[0].in_features - 3 * W
    h, pooled, x = torch.randn(3, 5, 6, W), torch.randn(3, 5, 2 * W), torch.randn(3, 5, 6, F)
    whole = net.head(torch.cat([h, pooled[:, :, None].expand(-1, -1, 6, -1), x], dim=-1)).squeeze(-1)
    # the dense path (most targets legal) and the gathered one (few): the head's value where legal, 0 elsewhere
    for density in (0.9, 0.2):
        legal = torch.rand(3, 5, 6) < density
        torch.testing.assert_close(net.score(h, pooled, x, legal), whole.masked_fill(~legal, 0.0),
                                   rtol=1e-5, atol=1e-5)


def test_belief_network_refusals_name_the_field():
    with pytest.raises(ConfigError, match="user_model: the belief network always has"):
        DQNConfig(network="belief", user_model=True).validated()
    with pytest.raises(ConfigError, match="network must be one of"):
        QNetwork(4, DQNConfig(network="bogus"), travel=WORLD4.topology.travel)
    from cw_marl.learners.networks import PerUserQ

    with pytest.raises(ConfigError, match="needs the users' p and q"):
        PerUserQ(4, "local", WORLD4.topology.travel, 8, 8, 8, cell=False, gamma=0.9)
    with pytest.raises(ConfigError, match="gamma: the belief network needs the discount"):
        PerUserQ(4, "local", WORLD4.topology.travel, 8, 8, 8, activity=(WORLD4.activity.p, WORLD4.activity.q),
                 cell=False, gamma=1.0)
