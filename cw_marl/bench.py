"""Benchmarks behind ``cw-marl bench ...``: throughput of the adapters and the core on this machine."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from cw_marl.core import BatchedCore
from cw_marl.envs.pettingzoo_env import ChaseOrWaitEnv
from cw_marl.model.config import make_world
from cw_marl.model.validation import ConfigError, check_int


def best_of(repeats: int, run) -> tuple[float, float]:
    """Best and median rate over ``repeats`` timed runs (the VM's neighbours add noise; best is the capacity)."""
    rates = sorted(run() for _ in range(repeats))
    return rates[-1], rates[len(rates) // 2]


def bench_pettingzoo(n_users: int = 8, slots: int = 20_000, seed: int = 0, action_space: str = "neighbour",
                     passive_users: bool = True, clock: str = "wall") -> float:
    """Slots/s of the PettingZoo env (ring, one UAV; the default view, users listed) under a policy that acts
    every slot.

    The policy cycles through the actions the observation's mask allows (stay, neighbours; in flight the one
    "continue"), so the UAV keeps flying and observing; users are passive and may be omitted from the action
    dict. The same policy in either action view: the mask names what it may choose. ``clock="cpu"`` divides
    by this process's CPU time instead of the wall clock (on a machine shared with other jobs it measures
    what a slot costs, not how much of a core the neighbours left).
    """
    timer = {"wall": time.perf_counter, "cpu": time.process_time}[clock]
    env = ChaseOrWaitEnv(topology="ring", n_users=n_users, max_slots=slots + 1, action_space=action_space,
                         passive_users=passive_users)
    obs, _ = env.reset(seed=seed)
    for i in range(200):  # warm-up (numba kernels compiled or loaded from cache)
        legal = np.flatnonzero(obs["uav_0"]["action_mask"])
        obs, *_ = env.step({"uav_0": int(legal[i % legal.size])})
    obs, _ = env.reset(seed=seed)
    t0 = timer()
    for i in range(slots):
        legal = np.flatnonzero(obs["uav_0"]["action_mask"])
        obs, *_ = env.step({"uav_0": int(legal[i % legal.size])})
    return slots / (timer() - t0)


PPO_WORLD = dict(topology="ring", n_users=3, travel_slots=2, p=[0.1, 0.3, 0.2], q=[0.9, 0.7, 0.8], obs_mode="memory",
                 max_slots=150)
PPO_TARGET_FRACTION = 0.7  # the fraction of the exact optimum PPO reaches at the default budget (docs/PERFORMANCE.md)


class SB3NeighbourPolicy:
    """A Stable-Baselines3 model trained on the gymnasium view (neighbour actions) as a batched policy for
    :func:`cw_marl.evaluate.evaluate`: observations and masks from the core, indices back to targets."""

    def __init__(self, model, world, normalize=None, name: str = "ppo"):
        from cw_marl.envs.pettingzoo_env import NeighbourView

        self.model, self.world, self.normalize, self.name = model, world, normalize, name
        self.view = NeighbourView(world.topology)

    def reset(self, core: BatchedCore) -> None:
        pass

    def act(self, core: BatchedCore) -> np.ndarray:
        pos, rem = core.position[:, 0], core.remaining[:, 0]
        obs = {"observation": core.observations(self.world.obs_mode)[:, 0], "action_mask": self.view.mask(pos, rem)}
        if self.normalize is not None:
            obs = self.normalize.normalize_obs(obs)
        action, _ = self.model.predict(obs, deterministic=True)
        return self.view.to_target(pos, rem, action)[:, None]


def bench_ppo(timesteps: int = 200_000, seed: int = 0, episodes: int = 4000, gamma: float = 0.9,
              n_envs: int = 8) -> dict:
    """Stable-Baselines3 PPO on the gymnasium view (default: neighbour actions, memory observations) of a
    3-user heterogeneous ring for ``timesteps`` env steps (a few minutes here; a step budget, not a clock,
    so a rerun with the same seed gives the same policy), then Monte Carlo returns from the standard start
    (common random numbers) of PPO, ``random`` and the exact optimum (value iteration, the oracle)."""

    timesteps = check_int("timesteps", timesteps, n_envs * 256)
    try:
        import torch
        from stable_baselines3 import PPO
        from stable_baselines3.common.callbacks import BaseCallback
        from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
    except ImportError:
        raise ConfigError("bench ppo needs the [rl] extra: pip install 'cw-marl[rl]' (stable-baselines3)") from None
    from cw_marl.envs.gym_env import ChaseOrWaitGymEnv
    from cw_marl.evaluate import evaluate, paired_diff, paired_ratio
    from cw_marl.policies.baselines import RandomPolicy
    from cw_marl.policies.optimal import TablePolicy
    from cw_marl.solvers.api import default_memory_cap
    from cw_marl.solvers.value_iteration import solve

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    world = make_world(**PPO_WORLD)
    t0 = time.perf_counter()
    sol = solve(world, gamma, default_memory_cap(world), tolerance=1e-7)
    solve_s = time.perf_counter() - t0

    venv = VecNormalize(DummyVecEnv([lambda: ChaseOrWaitGymEnv(**PPO_WORLD)] * n_envs), norm_obs=True,
                        norm_reward=False, gamma=gamma)

    class Progress(BaseCallback):
        def _on_training_start(self) -> None:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=timesteps, desc="bench ppo (steps)", unit="step", leave=False, mininterval=1.0)

        def _on_rollout_end(self) -> None:
            self.bar.update(self.model.num_timesteps - self.bar.n)

        def _on_step(self) -> bool:
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    model = PPO("MultiInputPolicy", venv, n_steps=256, batch_size=256, n_epochs=4, gamma=gamma, ent_coef=0.01,
                learning_rate=1e-3, seed=seed, device="cpu", policy_kwargs=dict(net_arch=[64, 64]))
    t0 = time.perf_counter()
    model.learn(total_timesteps=timesteps, callback=Progress())
    train_s = time.perf_counter() - t0
    venv.training = False

    ppo = evaluate(world, SB3NeighbourPolicy(model, world, venv), gamma, episodes=episodes, seed=seed)
    rnd = evaluate(world, RandomPolicy(seed), gamma, episodes=episodes, seed=seed)
    opt = evaluate(world, TablePolicy(sol), gamma, episodes=episodes, seed=seed)
    ratio, ci = paired_ratio(ppo, opt)
    random_ratio, _ = paired_ratio(rnd, opt)
    over_random, over_random_ci = paired_diff(ppo, rnd)
    return {"ppo_mean_return": ppo.mean_return, "ppo_ci95": ppo.ci95, "random_mean_return": rnd.mean_return,
            "optimal_value_exact": sol.value_stationary(), "optimal_mean_return": opt.mean_return,
            "ratio_to_optimal": ratio, "ratio_ci95": ci, "random_ratio_to_optimal": random_ratio,
            "ppo_minus_random": over_random, "ppo_minus_random_ci95": over_random_ci,
            "target_fraction": PPO_TARGET_FRACTION, "beats_random": bool(over_random > over_random_ci),
            "reaches_target_fraction": bool(ratio >= PPO_TARGET_FRACTION), "timesteps": int(model.num_timesteps),
            "train_seconds": round(train_s, 1), "solve_seconds": round(solve_s, 1), "memory_cap": sol.memory_cap,
            "episodes": episodes, "gamma": gamma,
            "setup": (f"SB3 PPO (MultiInputPolicy 64x64, {n_envs} envs, n_steps 256, VecNormalize obs) on "
                      f"ChaseOrWaitGymEnv({PPO_WORLD}) for {timesteps:,} steps, seed {seed}; returns over {episodes} "
                      "episodes from "
                      "the standard start, seed-paired with random and the exact optimum")}


def bench_batched_core(n_users: int = 8, batch_size: int = 4096, slots: int = 500, seed: int = 0) -> float:
    """Env-slots/s of the batched core (ring, one UAV): B copies, a policy that acts every slot.

    The policy stays over active users and flies clockwise from idle ones (a vectorised table lookup), so
    the measured work includes flights, observations and rewards.
    """
    world = make_world("ring", n_users, 2, 0.2, 0.8, max_slots=slots + 1)
    core = BatchedCore(world, batch_size, np.random.default_rng(seed))
    clockwise = (np.arange(n_users) + 1) % n_users

    def act() -> np.ndarray:
        move = core.covered_state() == 0
        return np.where(move, clockwise[core.position], core.position)

    for _ in range(20):
        core.step(act())
    t0 = time.perf_counter()
    for _ in range(slots):
        core.step(act())
    return slots * batch_size / (time.perf_counter() - t0)


def bench_solve(include_n6: bool = True) -> dict:
    """Closed form per parameter point (two users) and value iteration on rings (p=0.2, q=0.8, n=2, gamma=0.9)."""
    from cw_marl.solvers.closed_form import solve_two_user
    from cw_marl.solvers.value_iteration import solve

    rng = np.random.default_rng(0)
    points = [(rng.uniform(0.02, 0.48, 2), rng.uniform(0.52, 0.98, 2), int(rng.integers(1, 7)),
               rng.uniform(0.5, 0.97)) for _ in range(400)]
    solve_two_user(0.1, 0.9, 3, 0.9)
    t0 = time.perf_counter()
    for p, q, n, g in points:
        solve_two_user(p, q, n, g)
    per_point = (time.perf_counter() - t0) / len(points)
    out: dict = {"closed_form_ms_per_point": round(per_point * 1e3, 4)}
    solve(make_world("ring", 3, 2, 0.2, 0.8), 0.9, 4, tolerance=1e-3)  # compile / load the kernels
    cases = [(4, 24), (5, 12)] + ([(6, 12)] if include_n6 else [])
    for N, K in cases:
        world = make_world("ring", N, 2, 0.2, 0.8)
        sol = solve(world, 0.9, K, tolerance=1e-6)
        out[f"ring{N}_K{K}"] = {"solve_seconds": round(sol.solve_seconds, 3), "states": sol.space.n_states,
                                "sweeps": sol.sweeps, "error_bound": sol.error_bound,
                                "value_stationary": sol.value_stationary()}
    # the exact team optimum of two UAVs with one shared memory (issue 15: ring N = 5, M = 2 in <= 60 s)
    from cw_marl.solvers.team_value_iteration import solve_team

    solve_team(make_world("ring", 3, 2, 0.2, 0.8, n_uavs=2, share_observations=True), 0.9, 4, tolerance=1e-3)
    for N, K in [(4, 12), (5, 12)]:
        t0 = time.process_time()
        sol = solve_team(make_world("ring", N, 2, 0.2, 0.8, n_uavs=2, share_observations=True), 0.9, K,
                         tolerance=1e-6, evaluation_sweeps=5)
        out[f"team_ring{N}_M2_K{K}"] = {"solve_seconds": round(sol.solve_seconds, 3),
                                        "cpu_seconds": round(time.process_time() - t0, 3),
                                        "states": sol.space.n_states, "sweeps": sol.sweeps,
                                        "evaluation_sweeps": sol.extras.get("evaluation_sweeps", 0),
                                        "error_bound": sol.error_bound, "value_stationary": sol.value_stationary()}
    import resource

    out["peak_rss_gib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2)
    out["setup"] = ("ring p=0.2 q=0.8 travel_slots=2 gamma=0.9, tolerance 1e-6; closed form: 400 random points; "
                    "team: two UAVs, shared observations, 5 evaluation sweeps per maximising sweep")
    return out


def bench_tabular(updates: int = 100_000_000) -> dict:
    """Q-updates/s, two users (Fig. 7 setting: n = 3, p = 0.1, q = 0.9, K = 12, eps = 0.5), 4,096 streams:
    one table on one core, and two independent tables (2 x 2,048 streams, two seeds) on both cores."""
    from cw_marl.learners.tabular import TabularConfig, TabularQLearner, train_independent

    world = make_world("two_user", travel_slots=3, p=0.1, q=0.9)
    out: dict = {}
    for sched in ("paper", "robust"):
        one = TabularQLearner(world, TabularConfig(memory_cap=12, epsilon=0.5, streams=4096, seed=0, lr_schedule=sched))
        one.train(1000)
        pair = [TabularQLearner(world, TabularConfig(memory_cap=12, epsilon=0.5, streams=2048, seed=s,
                                                     lr_schedule=sched)) for s in (0, 1)]
        for learner in pair:
            learner.train(1000)

        def run_one(one=one) -> float:
            t0 = time.perf_counter()
            one.train(updates)
            return updates / (time.perf_counter() - t0)

        def run_pair(pair=pair) -> float:
            t0 = time.perf_counter()
            train_independent(pair, updates // 2, workers=2)
            return updates / (time.perf_counter() - t0)

        single, single_median = best_of(3, run_one)
        both, both_median = best_of(3, run_pair)
        out[sched] = {"one_table_updates_per_s": round(single), "two_tables_updates_per_s": round(both),
                      "median": {"one_table": round(single_median), "two_tables": round(both_median)}}
    out["updates_per_s"] = out["paper"]["two_tables_updates_per_s"]
    out["setup"] = ("two users, n=3, p=0.1, q=0.9, K=12, eps=0.5, 4096 streams; best of 3 runs of 1e8 updates "
                    "(median beside it); updates_per_s: two independent tables (2 seeds x 2048 streams) on the "
                    "2 cores, paper schedule")
    return out


def steady_training_rate(metrics_csv: Path) -> dict:
    """The training loop's rate once it runs as it will for the rest of a run: from the first collection
    with gradient steps to the last one (``metrics.csv``, one row per collection), so without the start
    (numba compiling the world's kernels, ~5 s, and the ``learning_starts`` collections without updates)
    and without the evaluation at the end. ``{}`` where fewer than two such rows exist."""
    import csv

    with open(metrics_csv, newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["updates"]) > 0]
    if len(rows) < 2:
        return {}
    first, last = rows[0], rows[-1]
    dt = float(last["seconds"]) - float(first["seconds"])
    if dt <= 0:
        return {}
    return {"steady_frames_per_s": round((int(last["frames"]) - int(first["frames"])) / dt),
            "steady_env_slots_per_s": round((int(last["slots"]) - int(first["slots"])) / dt),
            "steady_updates_per_s": round((int(last["updates"]) - int(first["updates"])) / dt, 1),
            "steady_seconds": round(dt, 1)}


def bench_env(repeats: int = 3, slots: int | None = None) -> dict:
    """``cw-marl bench env``: PettingZoo env slots/s in four views (the default neighbour actions with the
    users listed, the target view, UAV-only agents, and the default per CPU second of this process, which
    busy neighbours do not move) and the batched core's slots/s; best of ``repeats`` runs with the median
    beside it. ``slots``: per PettingZoo run (default 20,000) and per batched run (default 500 steps of
    B = 4096)."""
    n = slots or 20_000
    views = {"pettingzoo_slots_per_s": {},
             "pettingzoo_target_view_slots_per_s": {"action_space": "target"},
             "pettingzoo_uav_only_slots_per_s": {"passive_users": False},
             "pettingzoo_cpu_slots_per_s": {"clock": "cpu"}}
    best, median = {}, {}
    for key, kw in views.items():
        best[key], median[key] = best_of(repeats, lambda kw=kw: bench_pettingzoo(slots=n, **kw))
    core_best, core_median = best_of(repeats, lambda: bench_batched_core(slots=slots or 500))
    return {**{k: round(v) for k, v in best.items()}, "batched_env_slots_per_s": round(core_best),
            "median": {**{k: round(v) for k, v in median.items()}, "batched_env_slots_per_s": round(core_median)},
            "repeats": repeats,
            "setup": "ring N=8, one UAV, travel_slots=2; PettingZoo env: default (action_space='neighbour', "
                     "passive users listed), target view, UAV-only agents, the default per CPU second of "
                     "this process; batched core B=4096"}


def bench_train(frames: int = 300_000, draw: int | None = None, changes: dict | None = None) -> dict:
    """Recurrent DQN training throughput on the ring4_hetero config (B = 256 copies): decisions/s and env
    slots/s of the whole run (start, collection, replay, updates, the final evaluation), the same for the
    steady loop alone (``steady_*``: :func:`steady_training_rate`), gradient steps/s, and one gradient
    step's time with 1 and with 2 PyTorch threads.

    ``draw``: a world of the many-users study instead (:mod:`cw_marl.model.draws`, e.g. 12 = a ring of 128
    users) with the default learner settings at that draw's discount (issue 14: >= 10,000 env slots/s at
    N = 128 on one core). ``changes``: ``DQNConfig`` keys on top of the setup's settings (``--set``; unknown
    keys and bad values are refused naming the key, as in a ``[learner]`` table)."""
    import tempfile
    from dataclasses import replace

    import torch

    from cw_marl.envs.torchrl_env import ChaseOrWaitTorchEnv
    from cw_marl.learners.dqn import (
        Collector,
        QNetwork,
        copy_network,
        make_opening_replay,
        make_replay,
        n_max_of,
        td_loss,
        training_batch,
    )
    from cw_marl.learners.dqn_train import load_config, train

    if draw is not None:
        from cw_marl.learners.dqn import DQNConfig
        from cw_marl.model import draws

        d = draws.draw(check_int("draw", draw, 0))
        world, cfg = draws.world(d), DQNConfig(gamma=d["gamma"])
        setup = f"many-users draw {draw} ({d['topology']}, N = {d['n_users']}, gamma {d['gamma']})"
    else:
        config = Path(__file__).resolve().parent.parent / "train" / "ring4_hetero.toml"
        if not config.is_file():  # an installed package has no train/ folder beside it
            raise ConfigError("bench train needs train/ring4_hetero.toml of a source checkout (the repository's "
                             "train/ folder): run it from an editable install (pip install -e .), or use --draw")
        _, world, cfg = load_config(config)
        setup = "train/ring4_hetero.toml"
    check_int("frames", frames, 1)
    if changes:
        from cw_marl.learners.dqn import DQNConfig

        setup += ", " + ", ".join(f"{k} = {v}" for k, v in changes.items())
        if "updates_per_collect" not in changes and "gamma" in changes:
            changes = {**changes, "updates_per_collect": None}  # re-resolve the gamma-dependent default
        cfg = DQNConfig.from_dict({**cfg.to_dict(), **changes})
    cfg = replace(cfg, total_frames=frames, eval_every_frames=frames, eval_episodes=256)
    with tempfile.TemporaryDirectory() as tmp:
        res = train(world, cfg, "bench", logs_dir=tmp, progress=False)
        steady = steady_training_rate(Path(res.run_dir) / "metrics.csv")
    out = {"frames_per_s": round(res.frames / res.seconds), "env_slots_per_s": round(res.slots / res.seconds),
           "updates_per_s": round(res.updates / res.seconds, 1), "batch_envs": cfg.batch_envs, **steady}
    net = QNetwork(world.n_users, cfg, world.obs_mode, travel=world.topology.travel,
                   activity=(world.activity.p, world.activity.q))
    target = copy_network(net)
    policy, _ = net.exploring(cfg)
    env = ChaseOrWaitTorchEnv(batch_size=cfg.batch_envs, seed=0, world=world, decision_level=True)
    collector = Collector(env, net, policy, cfg.hidden, n_max_of(world), world.obs_mode,
                          opening_len=cfg.slice_len if cfg.opening_slices else 0)
    replay = make_replay(cfg)
    openings = make_opening_replay(cfg) if cfg.opening_slices else None
    for _ in range(8):  # 64 decisions a copy: every copy's first episode opening is complete
        replay.extend(collector.collect(cfg.steps_per_collect))
        opening = collector.take_openings()
        if openings is not None and opening is not None:
            openings.extend(opening)
    optim = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    for threads in (1, 2):
        torch.set_num_threads(threads)
        times, parts = [], []
        for _ in range(11):
            t0 = time.perf_counter()
            batch = training_batch(replay, openings, cfg)  # the batch training draws
            t1 = time.perf_counter()
            loss, _ = td_loss(net, target, batch, cfg)
            t2 = time.perf_counter()
            optim.zero_grad()
            loss.backward()
            t3 = time.perf_counter()
            optim.step()
            parts.append((t1 - t0, t2 - t1, t3 - t2, time.perf_counter() - t3))
            times.append(t3 - t1)
        out[f"gradient_step_ms_{threads}_threads"] = round(1e3 * float(np.median(times[1:])), 1)
        if threads == 1:  # where one update's time goes (medians of 10)
            med = np.median(np.array(parts[1:]), axis=0)
            out["update_parts_ms_1_thread"] = {k: round(1e3 * float(v), 1) for k, v in
                                               zip(("sample", "loss", "backward", "optimizer"), med, strict=True)}
    torch.set_num_threads(1)
    out["setup"] = (f"{setup}, {frames:,} decisions from scratch (learning starts at "
                    f"{cfg.learning_starts:,}); gradient step: the batch training draws, {cfg.slices_per_batch} "
                    f"slices{f' + {cfg.opening_slices} episode openings' if cfg.opening_slices else ''} x "
                    f"{cfg.slice_len} decisions")
    return out


def bench_inspect(n_users: int = 32, slots: int = 1000, repeats: int = 5) -> dict:
    """Seconds to run and to write one Rerun recording of a ``slots``-slot episode with ``n_users`` users."""
    import tempfile

    from cw_marl.policies.baselines import RoundRobin
    from cw_marl.viz.episode_recording import run_episode, write_recording

    world = make_world("ring", n_users, 2, [0.3, 0.05] * (n_users // 2), [0.9, 0.6] * (n_users // 2))
    run_s, write_s, size = [], [], 0
    with tempfile.TemporaryDirectory() as d:
        for i in range(repeats):
            t0 = time.perf_counter()
            trace = run_episode(world, RoundRobin(k_th=4), 0.9, slots, seed=i)
            t1 = time.perf_counter()
            path = write_recording(world, trace, Path(d) / f"e{i}.rrd", f"bench-{i}", 0.9)
            t2 = time.perf_counter()
            run_s.append(t1 - t0)
            write_s.append(t2 - t1)
            size = path.stat().st_size
    return {"n_users": n_users, "slots": slots, "write_seconds_best": round(min(write_s), 4),
            "write_seconds_median": round(sorted(write_s)[repeats // 2], 4),
            "episode_seconds_best": round(min(run_s), 4), "rrd_bytes": size, "repeats": repeats}


def bench_sweep(config: str | Path = "sweeps/smoke24.toml", workers: tuple[int, ...] = (1, 2)) -> dict:
    """Jobs per minute of a sweep (fresh result folders, so every job runs) with 1 and 2 local workers,
    on Ray when installed and on the process pool; start-up of Ray / the pool included."""
    import tempfile

    from cw_marl.sweep.grid import load_sweep
    from cw_marl.sweep.runner import _ray_available, run_sweep

    sweep = load_sweep(config)
    out: dict = {"sweep": str(config), "jobs": len(sweep.jobs)}
    for executor in (["ray"] if _ray_available() else []) + ["process"]:
        for w in workers:
            with tempfile.TemporaryDirectory() as d:
                t0 = time.perf_counter()
                rep = run_sweep(sweep, executor=executor, workers=w, out_root=d, progress=False, gather=False)
                wall = time.perf_counter() - t0
            out[f"{executor}_workers_{w}"] = {"jobs_per_minute": round(rep.ran / (wall / 60.0), 1),
                                              "seconds": round(wall, 1), "finished": rep.finished}
    return out


#: the worlds of ``cw-marl bench compare`` (issue: every baseline fast at 128 users), all rings, travel slots 2
COMPARE_PATTERNS = {
    # sticky (the two slowest Whittle tables of the issue), hot and fast-mixing users, repeated
    "ring16_mixed": (16, [0.042, 0.3, 0.2, 0.029], [0.978, 0.9, 0.8, 0.985]),
    "ring128_pattern": (128, [0.3, 0.05, 0.1], [0.9, 0.6, 0.97]),
}
#: the baselines timed: every policy of the compare table but the optimum, tabular Q and the DQN
COMPARE_BASELINES = ("threshold", "always_stay", "always_move", "round_robin", "myopic", "whittle", "random")


def heterogeneous_ring(n_users: int = 128, seed: int = 0, travel_slots: int = 2):
    """A ring of ``n_users`` drawn with ``seed``: a third sticky (p in [0.01, 0.05], q in [0.95, 0.99]), a
    third hot (p in [0.2, 0.4], q in [0.8, 0.95]), a third fast-mixing (p in [0.3, 0.6], q = p + [0.05, 0.3]),
    in a random order around the ring."""
    rng = np.random.default_rng(seed)
    kind = rng.permutation(np.arange(n_users) % 3)
    p = np.select([kind == 0, kind == 1], [rng.uniform(0.01, 0.05, n_users), rng.uniform(0.2, 0.4, n_users)],
                  rng.uniform(0.3, 0.6, n_users))
    q = np.select([kind == 0, kind == 1], [rng.uniform(0.95, 0.99, n_users), rng.uniform(0.8, 0.95, n_users)],
                  p + rng.uniform(0.05, 0.3, n_users))
    return make_world("ring", n_users, travel_slots, p.round(4).tolist(), q.round(4).tolist())


def bench_whittle_setup(world, gamma: float) -> dict:
    """Seconds to build the Whittle policy's index tables on ``world`` from nothing (caches cleared)."""
    from cw_marl.policies import index

    index._whittle_closed_cached.cache_clear()
    core = BatchedCore(world, 1, np.random.default_rng(0))
    t0 = time.perf_counter()
    index.Whittle(gamma).reset(core)
    seconds = time.perf_counter() - t0
    K = [index.index_memory(p, q) for p, q in zip(world.activity.p, world.activity.q, strict=True)]
    return {"seconds": round(seconds, 4), "gamma": gamma, "n_users": world.n_users, "max_memory": max(K),
            "users_at_memory_cap": int(sum(k == index.MAX_INDEX_MEMORY for k in K))}


def bench_compare(episodes: int = 20_000, seed: int = 0, gamma: float = 0.95, world_seed: int = 0) -> dict:
    """Seconds of each baseline (build + evaluation, as ``cw-marl compare`` runs it) on the two worlds of the
    issue and on :func:`heterogeneous_ring`; the mean returns beside them (they must not move when only the
    arithmetic gets faster), and the Whittle set-up alone on the heterogeneous ring at gamma 0.99."""
    from cw_marl.registry import PolicySettings, run_policy

    worlds = {name: make_world("ring", n, 2, [p[i % len(p)] for i in range(n)], [q[i % len(q)] for i in range(n)])
              for name, (n, p, q) in COMPARE_PATTERNS.items()}
    worlds[f"ring128_hetero_seed{world_seed}"] = heterogeneous_ring(128, world_seed)
    settings = PolicySettings(episodes=episodes, seed=seed, progress=False)
    for world in worlds.values():  # compile (or load from numba's cache) the kernels of every size first
        for name in ("always_stay", "round_robin", "myopic", "whittle", "random"):
            run_policy(name, world, gamma, PolicySettings(episodes=2, seed=seed, search_episodes=2, progress=False))
    out: dict = {"episodes": episodes, "seed": seed, "gamma": gamma, "search_episodes": settings.search_episodes,
                 "worlds": {}}
    for label, world in worlds.items():
        row: dict = {"n_users": world.n_users, "p": world.activity.p.tolist(), "q": world.activity.q.tolist(),
                     "seconds": {}, "cpu_seconds": {}, "mean_return": {}, "detail": {}}
        for name in COMPARE_BASELINES:
            t0, c0 = time.perf_counter(), time.process_time()
            ev, detail = run_policy(name, world, gamma, settings)
            row["seconds"][name] = round(time.perf_counter() - t0, 2)
            row["cpu_seconds"][name] = round(time.process_time() - c0, 2)
            row["mean_return"][name] = None if ev is None else ev.mean_return
            if detail:
                row["detail"][name] = detail
        row["total_seconds"] = round(sum(row["seconds"].values()), 2)
        row["total_cpu_seconds"] = round(sum(row["cpu_seconds"].values()), 2)
        out["worlds"][label] = row
    out["whittle_setup_gamma_0.99"] = bench_whittle_setup(worlds[f"ring128_hetero_seed{world_seed}"], 0.99)
    out["load_average_1_5_15_min"] = [round(x, 2) for x in os.getloadavg()]
    out["cpus"] = os.cpu_count()
    out["setup"] = (f"rings, travel slots 2, one UAV; {episodes:,} episodes from the standard start per policy, "
                    f"seed {seed}, gamma {gamma}; threshold: the k_th search on {settings.search_episodes:,} "
                    "episodes (seed + 1) included; kernels compiled before timing; seconds: wall clock, "
                    "cpu_seconds: this process's CPU time (the machine may be shared: see the load average)")
    return out


#: the worlds of ``cw-marl bench bound``: the many-users study's N = 128 draws (ring, line, geometric)
BOUND_DRAWS = (12, 13, 14)


def bench_bound(draw_ids: tuple[int, ...] = BOUND_DRAWS) -> dict:
    """Seconds and value of every upper bound (``cw-marl bound``'s set) on the study's N = 128 worlds
    (:mod:`cw_marl.model.draws`; draw 12 is the ring of 128 users with 3 travel slots per edge), and the
    coupled program's size; for the first world also its memory, the rise of this process's peak resident
    memory over its nonzeros (later worlds reuse memory the first one freed, so a rise says less there)."""
    import resource

    from cw_marl.bounds.api import upper_bounds
    from cw_marl.model import draws

    out: dict = {"worlds": {}}
    for i in draw_ids:
        d = draws.draw(i)
        world = draws.world(d)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
        b = upper_bounds(world, d["gamma"], progress=True)
        rise = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak) * 1024
        seconds = {k: round(v["seconds"], 3) for k, v in b["details"].items() if isinstance(v, dict)}
        row = {"topology": d["topology"], "n_users": d["n_users"], "gamma": d["gamma"],
               "bounds": {k: round(v, 6) for k, v in b["bounds"].items()}, "seconds": seconds,
               "upper_bound": round(b["upper_bound"], 6), "best": b["best"]}
        coupled = b["details"].get("coupled")
        if isinstance(coupled, dict):
            row["coupled_nonzeros"] = coupled["nonzeros"]
            if not out["worlds"]:
                row["peak_memory_rise_mib"] = round(rise / 2**20, 1)
                row["bytes_per_nonzero"] = round(rise / coupled["nonzeros"])
        out["worlds"][f"draw{i}"] = row
    out["load_average_1_5_15_min"] = [round(x, 2) for x in os.getloadavg()]
    out["cpus"] = os.cpu_count()
    out["setup"] = ("cw_marl.bounds.api.upper_bounds with its defaults (coupled: window 8, memory 48) on the "
                    "many-users draws; seconds: wall clock per bound (the machine may be shared)")
    return out


def replay_bytes(world, cfg) -> dict:
    """What the one-UAV DQN's replay holds at ``world`` with ``cfg`` when full: bytes per stored decision
    (measured on a collected row: features, mask, recurrent state and the rest), times ``replay_frames``,
    plus the episode openings (``opening_replay`` slices of ``slice_len``)."""
    from cw_marl.envs.torchrl_env import ChaseOrWaitTorchEnv
    from cw_marl.learners.dqn import SLICE_KEYS, Collector, QNetwork, n_max_of

    net = QNetwork(world.n_users, cfg, world.obs_mode, travel=world.topology.travel,
                   activity=(world.activity.p, world.activity.q), reward=world.reward)
    policy, _ = net.exploring(cfg)
    env = ChaseOrWaitTorchEnv(batch_size=4, seed=0, world=world, decision_level=True)
    rows = Collector(env, net, policy, cfg.hidden, n_max_of(world), world.obs_mode).collect(2)
    per_row = rows.bytes() / rows.numel()
    per_opening_row = rows.select(*SLICE_KEYS).bytes() / rows.numel()
    openings = cfg.slice_len * cfg.opening_replay if cfg.opening_slices else 0
    total = per_row * cfg.replay_frames + per_opening_row * openings
    return {"bytes_per_decision": round(per_row), "replay_gib": round(total / 2**30, 2),
            "replay_frames": cfg.replay_frames, "opening_replay": cfg.opening_replay if cfg.opening_slices else 0}


#: the recipe of the shipped universal network (train/universal.py's RECIPE): shorter slices (the belief
#: network's memory is exact, so a slice needs no burn-in) and more of them, 6 gradient steps a collection
#: (collection, not the update, is most of a step's time), and 15 validation worlds of 300 episodes (every
#: topology at every discount: on 6 the best checkpoint was chosen on too few worlds to see its failures)
UNIVERSAL_RECIPE = {"slice_len": 16, "burn_in": 0, "slices_per_batch": 96, "updates_per_collect": 6,
                    "validation_worlds": 15, "eval_episodes": 300}


def bench_universal(episodes: int = 1_000, repeats: int = 200) -> dict:
    """The universal network at N = 128 (issue 32): ``episodes`` evaluation episodes of a line of 128 users
    at gamma 0.99 (the horizon :func:`cw_marl.evaluate.horizon_for` gives, all copies in one batch, torch's
    default threads), one batch-1 greedy slot (the median of ``repeats`` at a decision, through the same
    step the evaluator and the service run, on one torch thread as the service runs it), and the replay's
    size at N = 128 with the universal recipe and with the belief network's default settings. It times
    models/universal.pt where it is shipped, else the same network untrained (the time does not depend on
    the weights; ``model`` says which)."""
    import warnings

    import torch

    from cw_marl import checkpoints
    from cw_marl.evaluate import evaluate, horizon_for
    from cw_marl.learners.dqn import DQNConfig
    from cw_marl.learners.dqn_policy import DQNBatchedPolicy, RecurrentMemory, greedy_step
    from cw_marl.learners.universal import UniversalAlgorithm, UniversalConfig, representative_world
    from cw_marl.model.config import make_world
    from cw_marl.registry import UNIVERSAL_MODEL

    gamma = 0.99
    world = make_world("line", 128, travel_slots=2, p=0.2, q=0.8)
    shipped = checkpoints.shipped_models() / UNIVERSAL_MODEL
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        if shipped.is_file():
            policy, model = checkpoints.load(shipped, world, gamma).batched, str(shipped)
        else:
            cfg = UniversalConfig()
            torch.manual_seed(0)  # the same untrained weights every run
            net = UniversalAlgorithm(representative_world(cfg), cfg).online.on_world(world, gamma)
            policy, model = DQNBatchedPolicy(world, net), "untrained (no models/universal.pt)"
    threads = torch.get_num_threads()  # the evaluation as a user runs it: torch's default threads
    t0 = time.perf_counter()
    ev = evaluate(world, policy, gamma, episodes=episodes, seed=0, batch_size=episodes)
    seconds = time.perf_counter() - t0
    torch.set_num_threads(1)  # a decision as the service takes it (cw-marl serve runs torch on one thread)
    obs = np.zeros((1, policy.net.per_user.layout.size), dtype=np.float32)
    obs[0, 0] = 1.0
    mask = np.zeros((1, world.n_users), dtype=bool)
    mask[0, :2] = True
    pos, deciding = np.zeros(1, dtype=np.int64), np.ones(1, dtype=bool)
    memory = RecurrentMemory.fresh(1, policy.hidden_size, world.n_users, policy.state_shape)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        greedy_step(policy.step, obs, mask, pos, deciding, memory)
        times.append(time.perf_counter() - t)
    universal_cfg = UniversalConfig.from_dict(UNIVERSAL_RECIPE)
    per_world = DQNConfig(**{**universal_cfg.dqn_config().to_dict(),
                             "replay_frames": universal_cfg.replay_frames // universal_cfg.pool_worlds,
                             "opening_replay": universal_cfg.opening_replay // universal_cfg.pool_worlds})
    pool = replay_bytes(world, per_world)
    return {"model": model,
            "evaluation": {"world": "line of 128 users, 2 travel slots, p = 0.2, q = 0.8", "gamma": gamma,
                           "episodes": episodes, "slots": horizon_for(gamma), "seconds": round(seconds, 1),
                           "torch_threads": threads,
                           "mean_return": round(ev.mean_return, 4)},
            "batch1_decision_ms": round(1e3 * float(np.median(times)), 3),
            "batch1_decision_p99_ms": round(1e3 * float(np.quantile(times, 0.99)), 3),
            "replay_n128_belief_defaults": replay_bytes(world, DQNConfig(gamma=gamma, network="belief")),
            "replay_n128_universal_pool": {
                **pool, "replay_gib": round(pool["replay_gib"] * universal_cfg.pool_worlds, 2),
                "note": f"{universal_cfg.pool_worlds} worlds of N = 128 at once, the worst case"}}
