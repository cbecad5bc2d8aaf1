"""The ``cw-marl`` command line: thin shells over the library.

Bad input (a :class:`~cw_marl.model.validation.ConfigError`) exits with code 2 and one line naming the field
and its allowed range. Any other exception is a bug: exit code 1, the traceback and a request to report it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence

# torchrl logs INFO lines to stdout at import; keep stdout for results (--json) and send its log to stderr
os.environ.setdefault("TORCHRL_CONSOLE_STREAM", "stderr")
os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import numpy as np

from cw_marl.model.validation import ConfigError


class CliError(ConfigError):
    """A user error found by the CLI itself: printed as one line, exit code 2 (a :class:`ConfigError`)."""


def _number_or_list(cast, what: str):
    """argparse type: one value or a comma-separated per-user/per-edge list."""

    def parse(text: str):
        try:
            values = [cast(v) for v in text.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what} or a comma-separated list, got {text!r}") from None
        return values[0] if len(values) == 1 else values

    return parse


_floats = _number_or_list(float, "a number")
_ints = _number_or_list(int, "an integer")


def _int_list(text: str) -> list[int]:
    v = _ints(text)
    return v if isinstance(v, list) else [v]


def add_world_flags(p: argparse.ArgumentParser, *, default_topology: str = "ring", n_users_list: bool = False) -> None:
    """The world flags, one definition for every command that takes a world (``solve``, ``bound``,
    ``tabular``, ``train``, ``evaluate``, ``compare``, ``inspect``, ``render``): the topology and its graph
    (``--edges``, ``--graph-seed``, ``--grid``), travel slots (one, or one per edge), the users' chains, the reward, the
    fleet size and gamma. ``n_users_list`` (compare): ``--n-users`` and ``--n-uavs`` take lists, one world
    per pair. :data:`WORLD_FLAGS` lists them (tests/test_cli.py checks every such command has all)."""
    g = p.add_argument_group("environment")
    g.add_argument("--topology", default=default_topology,
                   help="two_user | line | ring | complete | graph (--edges) | geometric (--graph-seed) | "
                        "grid (--grid)")
    if n_users_list:
        g.add_argument("--n-users", type=_int_list, default=None,
                       help="comma-separated user counts, e.g. 3,4,5,8,16,32 (graph, grid: the graph's own)")
    else:
        g.add_argument("--n-users", type=int, default=None, help="number of users (line, ring, complete, geometric)")
    g.add_argument("--edges", default=None, metavar="FILE",
                   help="graph: edge list, one 'i,j,travel_slots' a line (.csv/.txt), or .json/.toml")
    g.add_argument("--graph-seed", type=int, default=None,
                   help="geometric: seed of the random geometric graph (default 0)")
    g.add_argument("--grid", default=None, metavar="ROWSxCOLS", help="grid: a street grid, e.g. 4x8")
    g.add_argument("--travel-slots", type=_ints, default=None,
                   help="slots per edge (n; default 2), or one per edge; geometric: slots of the longest edge "
                        "(default 4)")
    g.add_argument("--p", type=_floats, default=0.2, help="P(0->1), one value or one per user")
    g.add_argument("--q", type=_floats, default=0.8, help="P(1->1), one value or one per user")
    g.add_argument("--reward", type=float, default=1.0, help="reward R per served active user")
    if n_users_list:  # compare: one world per (N, M)
        g.add_argument("--n-uavs", type=_int_list, default=1,
                       help="fleet size M, or a comma-separated list (e.g. 1,2,3,4: the return against M)")
    else:
        g.add_argument("--n-uavs", type=int, default=1, help="fleet size M (UAVs)")
    g.add_argument("--gamma", type=float, default=0.9, help="discount factor in (0, 1)")
    m = p.add_argument_group("mission (docs/model.md, 'A battery and a charging base')")
    m.add_argument("--horizon", type=int, default=None,
                   help="the mission ends after this many slots (default: never; Remark 2)")
    if n_users_list:
        m.add_argument("--battery-slots", type=_int_list, default=None,
                       help="a full battery in slots in the air, or a comma-separated list (e.g. 20,40,80: the "
                            "return against the battery); default: no battery")
    else:
        m.add_argument("--battery-slots", type=int, default=None,
                       help="a full battery in slots in the air (default: no battery)")
    m.add_argument("--base", type=int, default=None, help="the user whose site holds the charging pad (default 0)")
    m.add_argument("--recharge-slots", type=int, default=None,
                   help="slots a recharge takes at the base (default 5)")


#: the option strings :func:`add_world_flags` defines: every command that takes a world accepts all of them
WORLD_FLAGS = ("--topology", "--n-users", "--edges", "--graph-seed", "--grid", "--travel-slots", "--p", "--q",
               "--reward", "--n-uavs", "--gamma", "--horizon", "--battery-slots", "--base", "--recharge-slots")

#: the mission flags (make_world keywords of the same names; None: not given)
MISSION_FLAGS = ("horizon", "battery_slots", "base", "recharge_slots")


#: the flags that name a general graph (make_world keywords of the same names)
GRAPH_FLAGS = ("edges", "graph_seed", "grid")


def world_from_args(args: argparse.Namespace, **overrides):
    from cw_marl.model.config import make_world

    kw = dict(topology=args.topology, n_users=args.n_users, travel_slots=args.travel_slots, p=args.p, q=args.q,
              reward=args.reward, n_uavs=args.n_uavs)
    kw.update({k: getattr(args, k) for k in GRAPH_FLAGS + MISSION_FLAGS if getattr(args, k, None) is not None})
    kw.update(overrides)
    return make_world(**kw)


def models_or_shipped(models: str | None):
    """``--models FOLDER``, or the shipped checkpoints' folder where it is not given."""
    from pathlib import Path

    from cw_marl.models import FOLDER

    return FOLDER if models is None else Path(models)


def check_gamma(gamma: float) -> float:
    from cw_marl.model.validation import check_real

    return check_real("gamma", gamma, 0.0, 1.0, low_open=True, high_open=True)


def emit(obj: dict, as_json: bool, text: str | None = None) -> None:
    if as_json:
        print(json.dumps(obj, indent=2, default=_jsonable))
    else:
        print(text if text is not None else "\n".join(f"{k}: {v}" for k, v in obj.items()))


def _jsonable(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


# ----------------------------------------------------------------------------- subcommands
def cmd_bench(args: argparse.Namespace) -> None:
    from cw_marl import bench

    if args.target != "train" and (args.draw is not None or args.frames is not None or args.set):
        raise CliError(f"--draw, --frames and --set are options of bench train, not of bench {args.target}")
    if args.target != "serve" and (args.repeat is not None or args.profile or args.source is not None):
        raise CliError(f"--repeat, --profile and --source are options of bench serve, not of bench {args.target}")
    if args.target == "env":
        out = bench.bench_env(repeats=args.repeats, slots=args.slots)
    elif args.target == "ppo":
        out = bench.bench_ppo(timesteps=args.timesteps)
    elif args.target == "train":
        from cw_marl.model.validation import parse_settings

        out = bench.bench_train(**({} if args.frames is None else {"frames": args.frames}), draw=args.draw,
                                changes=parse_settings(args.set))
    elif args.target == "tabular":
        out = bench.bench_tabular()
    elif args.target == "solve":
        out = bench.bench_solve(include_n6=not args.quick)
    elif args.target == "sweep":
        out = bench.bench_sweep()
    elif args.target == "inspect":
        out = bench.bench_inspect()
    elif args.target == "compare":
        out = bench.bench_compare(episodes=2_000 if args.quick else 20_000)
    elif args.target == "bound":
        out = bench.bench_bound(bench.BOUND_DRAWS[:1] if args.quick else bench.BOUND_DRAWS)
    elif args.target == "universal":
        out = bench.bench_universal()
    elif args.target == "serve":
        from cw_marl.serve.loadgen import bench_serve

        out = bench_serve(repeat=1 if args.repeat is None else args.repeat, profile=args.profile,
                          source=args.source, progress=not args.json or args.repeat not in (None, 1))
    else:
        raise CliError(f"bench target must be one of {', '.join(BENCH_TARGETS)}, got {args.target!r}")
    emit(out, args.json)


def cmd_demo(args: argparse.Namespace) -> None:
    """The main job on embedded defaults: compare every policy on rings of 3-32 users with the shipped
    checkpoints, record one episode for the Rerun viewer, and say where everything is."""
    import time
    from pathlib import Path

    from cw_marl import checkpoints
    from cw_marl import compare as cmp
    from cw_marl.model.worlds import RING_PATTERNS, RING_USERS
    from cw_marl.viz.episode_recording import record

    t0 = time.perf_counter()
    out = Path(args.out)
    models = models_or_shipped(args.models)
    print(f"cw-marl demo: rings of N = {', '.join(map(str, RING_USERS))} users, travel slots 2, gamma "
          f"{cmp.RING_GAMMA}, {args.episodes} episodes per policy on common random numbers; DQN checkpoints from "
          f"{models}/{' (training missing ones)' if args.train else ''}")
    if not any(models.glob("*.pt")):
        print(f"cw-marl demo: no DQN checkpoints in {models}/ (the shipped ones are the default: leave out "
              f"--models{'' if args.train else ', or pass --train to train them'}); the dqn rows "
              f"{'are trained' if args.train else 'and the episode recording are skipped'}")
    settings = cmp.demo_settings(args.episodes, models, args.train, args.train_minutes)
    written = []
    for label in RING_PATTERNS:
        ring = cmp.compare_ring(label, settings)
        paths = cmp.write_outputs(ring.result, out, ring.title, stem=f"compare_{label}")
        print(f"\n{label} users (p = {ring.p}, q = {ring.q}, repeated around the ring):")
        print(cmp.wide_table(ring.result))
        written += list(paths.values())
    model = models / cmp.DEMO_RECORDING
    episode = out / "episode.rrd"
    if model.is_file():
        policy = checkpoints.load(model)
        rec = record(policy.world, policy.batched, policy.gamma, episode, episodes=1, seed=0, name="demo")
        written.append(rec[0]["path"])
    missing = [p for p in written if not Path(p).exists()]
    if missing:
        raise CliError(f"demo: expected files were not written: {missing}")
    if model.is_file():
        print(f"recorded one episode of {model} ({rec[0]['slots']} slots, return {rec[0]['return']:.3f})")
    else:
        print(f"no {model}: episode recording skipped (leave out --models for the shipped checkpoints)")
    print(f"\nfiles ({time.perf_counter() - t0:.0f} s):")
    for p in written:
        print(f"  {p}")
    print(f"open the tables: cat {out}/compare_hotcold.md; the plots: {out}/compare_*.png")
    if model.is_file():
        rerun = Path(sys.executable).parent / "rerun"
        print(f"open the episode: {rerun} {episode}   (no display: {rerun} --serve-web --bind "
              f"127.0.0.1 {episode}, then http://127.0.0.1:9090)")


def cmd_solve(args: argparse.Namespace) -> None:
    from cw_marl.solvers.api import solve_world, to_builtin

    gamma = check_gamma(args.gamma)
    if args.battery_slots is not None:
        return solve_battery_mission(args, gamma)
    if args.horizon is not None:
        return solve_finite_mission(args, gamma)
    # a fleet's exact optimum is the team optimum with one shared memory (docs/model.md, "Several UAVs")
    world = world_from_args(args, share_observations=True) if args.n_uavs > 1 else world_from_args(args)
    if args.memory_cap is not None and world.n_users == 2 and world.n_uavs == 1:
        if args.method == "closed_form":
            raise CliError("--memory-cap applies to value iteration only (the closed form needs no cap)")
        args.method = "value_iteration"
    out = to_builtin(solve_world(world, gamma, method=args.method, memory_cap=args.memory_cap,
                                 tolerance=args.tolerance, progress=not args.json))
    text = "\n".join(f"{k:>17}: {v}" for k, v in out.items())
    emit(out, args.json, text)


def solve_battery_mission(args: argparse.Namespace, gamma: float) -> None:
    """``cw-marl solve --battery-slots B`` (and ``--horizon T``): the exact optimum with a battery, one UAV and
    at most four users (:mod:`cw_marl.solvers.battery`; memory cap: ``--memory-cap``, default value iteration's)."""
    from cw_marl.solvers.api import default_memory_cap
    from cw_marl.solvers.battery import solve_battery

    world = world_from_args(args)
    if args.method is not None:
        raise CliError("--battery-slots: the battery optimum has one method (battery value iteration); "
                       "--method does not apply")
    if world.n_uavs != 1:
        raise CliError(f"--battery-slots: the battery optimum is solved for one UAV, got n_uavs = {world.n_uavs}")
    K = args.memory_cap if args.memory_cap is not None else default_memory_cap(world)
    try:
        sol = solve_battery(world, gamma, K, tolerance=args.tolerance, progress=not args.json)
    except ValueError as exc:  # the solver's limits (users, memory), named
        raise CliError(f"--battery-slots: {exc}") from None
    method = "battery_backward_induction" if sol.horizon is not None else "battery_value_iteration"
    out = {"method": method, "battery_slots": world.battery_slots, "base": world.base,
           "recharge_slots": world.recharge_slots, "horizon": sol.horizon, "memory_cap": K,
           "value_stationary": sol.value_stationary(), "sweeps": sol.sweeps, "error_bound": sol.error_bound,
           "gamma": gamma, "solve_seconds": sol.solve_seconds}
    if sol.horizon is not None:
        out["value_by_slots_left"] = sol.start_values[1:].tolist()
    text = "\n".join(f"{k:>17}: {v}" for k, v in out.items() if k != "value_by_slots_left")
    emit(out, args.json, text)


def solve_finite_mission(args: argparse.Namespace, gamma: float) -> None:
    """``cw-marl solve --horizon T``: a mission of ``T`` slots. Two users: exact backward induction with the
    start value and each covered user's time threshold against the slots left; the other worlds value
    iteration holds (one UAV): backward induction on the capped belief MDP (``--memory-cap``, default the smaller
    of value iteration's cap and the one that makes it exact, ``n_max + T + 1``)."""
    import time

    from cw_marl.solvers.belief_mdp import cap_error
    from cw_marl.solvers.finite_horizon import MAX_HORIZON, solve_finite_horizon, solve_mission

    world = world_from_args(args)
    horizon = args.horizon
    if isinstance(horizon, bool) or not 1 <= horizon <= MAX_HORIZON:
        raise CliError(f"--horizon must be an integer in [1, {MAX_HORIZON}], got {horizon}")
    if args.method is not None:
        raise CliError("--horizon: a mission is solved by backward induction; --method does not apply")
    if world.n_uavs != 1:
        raise CliError(f"--horizon: a finite mission is solved for one UAV, got n_uavs = {world.n_uavs}")
    t0 = time.perf_counter()
    if world.topology.name == "two_user":
        if args.memory_cap is not None:
            raise CliError("--horizon: two users are solved with the memory kept exactly; --memory-cap does not "
                           "apply")
        sol = solve_finite_horizon(tuple(world.activity.p), tuple(world.activity.q),
                                   int(world.topology.travel[0, 1]), gamma, horizon, world.reward)
        seconds = time.perf_counter() - t0
        k_th = [[None if (k := sol.k_th(t, c)) == float("inf") else k for t in range(1, horizon + 1)]
                for c in (0, 1)]
        out = {"method": "backward_induction", "horizon": horizon, "value_stationary": sol.value_stationary(),
               "k_th": [k_th[c][-1] for c in (0, 1)], "k_th_by_slots_left": k_th, "gamma": gamma,
               "solve_seconds": seconds}
        shown = min(horizon, 20)
        text = "\n".join([f"{'method':>17}: backward_induction over {horizon} slots",
                          f"{'value_stationary':>17}: {out['value_stationary']}",
                          f"{'k_th (t = T)':>17}: {out['k_th']}"]
                         + [f"{f'k_th user {c}':>17}: t = 1..{shown}: "
                            + " ".join("-" if k is None else str(k) for k in k_th[c][:shown]) for c in (0, 1)]
                         + [f"{'solve_seconds':>17}: {seconds:.3f}"])
        return emit(out, args.json, text)
    from cw_marl.solvers.api import default_memory_cap

    exact_cap = int(world.topology.travel.max()) + horizon + 1
    K = args.memory_cap if args.memory_cap is not None else min(default_memory_cap(world), exact_cap)
    try:
        sol = solve_mission(world, gamma, horizon, K, progress=not args.json)
    except ValueError as exc:  # the exact solver's limits (users, memory), named
        raise CliError(f"--horizon: {exc}") from None
    out = {"method": "backward_induction", "horizon": horizon, "memory_cap": K,
           "cap_error": 0.0 if K >= exact_cap else cap_error(world, K),
           "value_stationary": sol.value_stationary(), "value_by_slots_left": sol.start_values[1:].tolist(),
           "gamma": gamma, "solve_seconds": sol.solve_seconds}
    text = "\n".join([f"{'method':>17}: backward_induction over {horizon} slots (memory cap {K})",
                      f"{'value_stationary':>17}: {out['value_stationary']}",
                      f"{'cap_error':>17}: {out['cap_error']:.3g}",
                      f"{'solve_seconds':>17}: {sol.solve_seconds:.3f}"])
    emit(out, args.json, text)


def cmd_bound(args: argparse.Namespace) -> None:
    from cw_marl.bounds.api import upper_bounds

    if args.repeat and args.n_users:  # --p/--q lists repeated around the users (the hot/cold pattern)
        for key in ("p", "q"):
            v = getattr(args, key)
            if isinstance(v, list):
                setattr(args, key, [v[i % len(v)] for i in range(args.n_users)])
    world = world_from_args(args)
    out = upper_bounds(world, check_gamma(args.gamma), full_max_users=args.full_max_users, progress=not args.json,
                       coupled=not args.no_coupled, window=args.window, memory=args.memory)
    text = "\n".join([f"{'upper_bound':>15}: {out['upper_bound']:.6f} ({out['best']})"]
                     + [f"{k:>15}: {v:.6f}" for k, v in out["bounds"].items()]
                     + [f"{'seconds':>15}: {out['seconds']:.3f}"]
                     + ([f"{'mission':>15}: {out['mission']}"] if "mission" in out else []))
    emit(out, args.json, text)


def cmd_figures(args: argparse.Namespace) -> None:
    from pathlib import Path

    from cw_marl.viz.results_doc import write_section
    from cw_marl.viz.two_user_figures import two_user_section

    docs = Path(args.docs)
    parts = ["two_user", "tabular", "dqn", "compare"] if args.only is None else [args.only]
    if "two_user" in parts:
        write_section(docs / "RESULTS.md", "two_user_figures", two_user_section(docs / "figures"))
        print(f"wrote {docs / 'figures'}/fig4_b_th_vs_n.png, fig5_k_th.png, fig6_two_thresholds.png and the "
              f"two-user section of {docs / 'RESULTS.md'}")
    if "tabular" in parts:
        from cw_marl.viz.tabular_figures import tabular_section

        write_section(docs / "RESULTS.md", "tabular_figures", tabular_section(docs / "figures", quick=args.quick))
        print(f"wrote {docs / 'figures'}/fig7_return_vs_belief.png, fig8_convergence.png, fig9_ring_wait.png and "
              f"the tabular section of {docs / 'RESULTS.md'}")
    if "compare" in parts:
        from cw_marl.viz.compare_results import compare_section

        write_section(docs / "RESULTS.md", "compare_rings",
                      compare_section(docs / "figures", models_or_shipped(args.models)))
        print(f"wrote {docs / 'figures'}/compare_rings_*.png and the comparison section of {docs / 'RESULTS.md'}")
    if "dqn" in parts:
        from cw_marl.viz.dqn_results import dqn_section

        write_section(docs / "RESULTS.md", "dqn_results", dqn_section(models_or_shipped(args.models)))
        print(f"wrote the recurrent DQN section of {docs / 'RESULTS.md'}")


def cmd_tabular(args: argparse.Namespace) -> None:
    from cw_marl.evaluate import evaluate
    from cw_marl.learners.runs import check_publish_target, new_run_dir, publish_file
    from cw_marl.learners.tabular import TabularConfig, TabularQLearner
    from cw_marl.learners.tabular_policy import TabularPolicy, exact_return_if_small
    from cw_marl.learners.thresholds import threshold_readout

    gamma = check_gamma(args.gamma)
    world = world_from_args(args)
    cfg = TabularConfig(gamma=gamma, memory_cap=args.memory_cap, epsilon=args.epsilon, lr_schedule=args.lr_schedule,
                        streams=args.streams, seed=args.seed)
    if args.out:
        check_publish_target(args.out, args.force)  # before the training, not after it
    learner = TabularQLearner(world, cfg)
    learner.train(args.iterations, progress=not args.json)
    greedy = learner.greedy()
    # the table goes to a folder of its own run (never over another run's file); --out publishes a copy
    name = f"tabular_{world.topology.name}{world.n_users}_K{cfg.memory_cap}_{cfg.lr_schedule}_seed{cfg.seed}"
    out_path = learner.save(new_run_dir(args.logs, name) / "table.npz")
    if args.out:
        out_path = publish_file(out_path, args.out, force=args.force)
    ev = evaluate(world, TabularPolicy(world, greedy, cfg.memory_cap), gamma, episodes=args.episodes, seed=args.seed)
    out = threshold_readout(world, greedy, cfg.memory_cap)
    out.update(eval_return=ev.mean_return, eval_ci95=ev.ci95, eval_episodes=ev.episodes, updates=learner.updates,
               updates_per_s=learner.updates_per_s, table_size=learner.table_size, model=str(out_path))
    exact = exact_return_if_small(world, gamma, greedy, cfg.memory_cap)
    if exact is not None:
        out["exact_return"] = exact
    emit(out, args.json)


TRAIN_FLAGS = ("topology", "n_users", "travel_slots", "p", "q", "reward", "n_uavs", "gamma", "seed", "network",
               "user_model", *GRAPH_FLAGS, *MISSION_FLAGS)


def cmd_train(args: argparse.Namespace) -> None:
    from cw_marl.learners.dqn_train import fit, resolve_training
    from cw_marl.learners.offpolicy import check_minutes
    from cw_marl.learners.runs import TrainingError

    # defaults < --config file < explicit flags (the train parser's flags default to None: "not given")
    run, world, cfg = resolve_training(args.config, {k: getattr(args, k) for k in TRAIN_FLAGS}, args.mixer,
                                       args.share_observations, init=args.init)
    check_minutes(args.minutes)
    try:
        res = fit(world, cfg, args.run or run, minutes=args.minutes, resume=args.resume, out=args.out,
                  force=args.force, reference=not args.no_optimum, progress=not args.json,
                  **({} if args.init is None else {"init": args.init}))
    except TrainingError as exc:
        raise CliError(str(exc)) from None
    out = {"run": res.run, "run_dir": str(res.run_dir), "model": str(res.published or res.model_path),
           "published": None if res.published is None else str(res.published), "n_uavs": world.n_uavs,
           "share_observations": world.share_observations, "mixer": getattr(cfg, "mixer", None),
           "frames": res.frames, "slots": res.slots, "updates": res.updates, "best_eval_return": res.best_eval,
           "reference": res.reference,
           "learning_curve": None if res.learning_curve is None else str(res.learning_curve),
           "seconds": round(res.seconds, 1), "cpu_seconds": res.cpu_seconds,
           "slots_per_s": round(res.slots / max(res.seconds, 1e-9)), "stopped_by": res.stopped_by}
    emit(out, args.json)
    if not args.json and res.published is None:
        print(f"publish it with: cw-marl promote {res.run_dir}   (to models/{res.run}.pt; --out PATH elsewhere)")


def cmd_promote(args: argparse.Namespace) -> None:
    from cw_marl.checkpoints import promote
    from cw_marl.learners.runs import find_run

    run_dir = find_run(args.run)
    path = promote(run_dir, out=args.out, force=args.force)
    emit({"run_dir": str(run_dir), "published": str(path)}, args.json, f"{run_dir / 'best.pt'} -> {path}")


def cmd_plot(args: argparse.Namespace) -> None:
    from pathlib import Path

    from cw_marl.learners.runs import RUNS, find_run
    from cw_marl.viz.learning_curves import plot_curves, read_curve

    dirs = [find_run(r) for r in args.runs]
    out = Path(args.out) if args.out else (dirs[0] / "learning_curve.png" if len(dirs) == 1
                                           else Path("logs") / RUNS / "learning_curves.png")
    if out.suffix.lower() != ".png":
        raise CliError(f"--out must end in .png, got {str(out)!r}")
    path = plot_curves([read_curve(d) for d in dirs], out, args.title)
    emit({"runs": [str(d) for d in dirs], "png": str(path)}, args.json, f"wrote {path}")


def cmd_evaluate(args: argparse.Namespace) -> None:
    from cw_marl import checkpoints
    from cw_marl.evaluate import evaluate
    from cw_marl.model.worlds import refuse_fleet_checkpoint

    blob = checkpoints.read(args.model)
    refuse_fleet_checkpoint(args.model, blob["world"], args.n_uavs)
    given_gamma = None if args.gamma is None else check_gamma(args.gamma)
    policy = checkpoints.load(args.model, world_override(args, blob["world"], "universal" in blob), gamma=given_gamma)
    world, batched = policy.world, policy.batched
    gamma = policy.gamma if given_gamma is None else given_gamma
    ev = evaluate(world, batched, gamma, episodes=args.episodes, seed=args.seed)
    out = {"model": args.model, "mean_return": ev.mean_return, "ci95": ev.ci95, "episodes": ev.episodes,
           "horizon_slots": ev.horizon, "gamma": gamma, "hit_rate": ev.hit_rate}
    if args.vs_optimal:
        from cw_marl.compare import versus_optimal
        from cw_marl.model.validation import check_real
        from cw_marl.registry import PolicyUnavailableError

        check_real("state_budget", args.state_budget, 1.0, 1e9)
        try:
            out.update(versus_optimal(world, gamma, ev, args.episodes, args.seed, args.state_budget))
        except PolicyUnavailableError as exc:
            raise CliError(f"--vs-optimal: {exc}") from None
    emit(out, args.json)


#: the world flags' defaults where a command leaves them at None so that a checkpoint's own world shows
#: through (``inspect`` and ``render`` with ``--model``); with ``--policy`` these apply
WORLD_DEFAULTS = {"topology": "ring", "p": 0.2, "q": 0.8, "reward": 1.0, "gamma": 0.9}

#: the env flags of ``cw-marl evaluate`` (default None: not given) that override the checkpoint's world
EVALUATE_WORLD_FLAGS = ("topology", "n_users", "travel_slots", "p", "q", "reward", "n_uavs", *GRAPH_FLAGS,
                        *MISSION_FLAGS)


def world_override(args: argparse.Namespace, checkpoint_world: dict, universal: bool = False):
    """``cw-marl evaluate --model M [env flags]``: the checkpoint's world with the given flags over it (None
    where none is given). A new ``--topology`` drops the checkpoint's graph and user count; the world is
    checked by ``make_world`` (errors name the field) and the network by its loader (a gru/mlp one runs
    only on its own N). ``universal``: a universal network's own world is only one of its range, so the
    given flags start from make_world's defaults instead (p = 0.2, q = 0.8 unless given)."""
    from cw_marl.model.config import make_world

    given = {k: getattr(args, k) for k in EVALUATE_WORLD_FLAGS if getattr(args, k, None) is not None}
    if not given:
        return None
    base = {} if universal else dict(checkpoint_world)
    if "topology" in given:  # another topology: its own graph, user count and travel unless the flags say
        for key in ("travel_slots", "n_users", "edges", "graph_seed", "grid"):
            base.pop(key, None)
    if "n_users" in given:  # per-user p and q of another N would not fit: scalars stay, lists must be given
        for k in ("p", "q"):
            if k not in given and isinstance(base.get(k), list) and len(set(base[k])) == 1:
                base[k] = base[k][0]
    base.update(given)
    return make_world(**base)


def cmd_compare(args: argparse.Namespace) -> None:
    from pathlib import Path

    from cw_marl import compare as cmp

    config = cmp.read_config(args.config) if args.config else None
    explicit = {k: getattr(args, k) for k in cmp.CONFIG_KEYS}
    explicit.update(models_dir=args.models, out=args.out, progress=not args.json)
    loaded = None
    if args.model:
        from cw_marl import checkpoints
        from cw_marl.model.worlds import refuse_fleet_checkpoint

        refuse_fleet_checkpoint(args.model, checkpoints.read(args.model)["world"], args.n_uavs)
        loaded = checkpoints.load(args.model)
        explicit["dqn_model"] = Path(args.model)
        explicit["n_uavs"] = None
    settings = cmp.resolve_settings(explicit, config)
    worlds = [loaded.world] if loaded else settings.worlds()
    gamma = loaded.gamma if loaded else settings.gamma
    result = cmp.compare(worlds, gamma, settings)
    w0 = worlds[0]
    fleets = sorted({w.n_uavs for w in worlds})
    title = (f"{w0.topology.name}, N = {', '.join(str(n) for n in dict.fromkeys(w.n_users for w in worlds))}, "
             + (f"M = {', '.join(map(str, fleets))} UAVs, " if fleets != [1] else "")
             + (f"B = {', '.join(str(b) for b in dict.fromkeys(w.battery_slots for w in worlds))}, "
                if w0.has_battery else "")
             + f"n = {int(w0.topology.travel.max())}, gamma = {gamma}")
    paths = cmp.write_outputs(result, settings.out, title)
    if args.json:
        emit({**result.to_json(), "files": paths}, True)
    else:
        print(cmp.wide_table(result))
        print("written: " + ", ".join(paths.values()))


def policy_of(args: argparse.Namespace):
    """``--model PATH`` (a checkpoint on its own world) or ``--policy NAME`` on the world flags:
    ``(world, gamma, batched policy, name)`` for ``inspect`` and ``render``."""
    from pathlib import Path

    if (args.model is None) == (args.policy is None):
        raise CliError("give exactly one of --model PATH or --policy NAME")
    if args.model:
        from cw_marl import checkpoints
        from cw_marl.model.worlds import refuse_fleet_checkpoint

        blob = checkpoints.read(args.model)
        refuse_fleet_checkpoint(args.model, blob["world"], args.n_uavs)
        # a learned fleet: every UAV, its route and its memory; given world flags fly it on that world
        # where its network can (per_user, belief and the universal network)
        given_gamma = None if args.gamma is None else check_gamma(args.gamma)
        loaded = checkpoints.load(args.model, world_override(args, blob["world"], "universal" in blob),
                                  gamma=given_gamma)
        gamma = loaded.gamma if given_gamma is None else given_gamma
        return loaded.world, gamma, loaded.batched, Path(args.model).stem
    for key, value in WORLD_DEFAULTS.items():  # the flags left unset (None: a --model keeps its own world)
        if getattr(args, key) is None:
            setattr(args, key, value)
    from cw_marl import registry

    allowed = registry.by_name()
    if args.policy not in allowed:
        raise CliError(f"--policy must be one of {', '.join(allowed)} (for the DQN use --model), "
                       f"got {args.policy!r}")
    gamma = check_gamma(args.gamma)
    world = world_from_args(args, n_uavs=1 if args.n_uavs is None else args.n_uavs,
                            share_observations=args.share_observations)
    try:
        policy, _ = registry.make_policy(args.policy, world, gamma,
                                         registry.PolicySettings(seed=args.seed, progress=False))
    except registry.PolicyUnavailableError as exc:
        raise CliError(f"--policy {args.policy}: {exc}") from None
    return world, gamma, policy, args.policy


def cmd_inspect(args: argparse.Namespace) -> None:
    from pathlib import Path

    from cw_marl.viz.episode_recording import record

    world, gamma, policy, name = policy_of(args)
    out = Path(args.out) if args.out else Path("logs") / f"{name}.rrd"
    files = record(world, policy, gamma, out, episodes=args.episodes, slots=args.slots, seed=args.seed, name=name)
    if args.json:
        emit({"files": files}, True)
    else:
        for f in files:
            print(f"{f['path']}: {f['slots']} slots, {f['decisions']} decisions, return {f['return']:.3f}")
        print(f"open with: rerun {files[0]['path']}")


#: what ``cw-marl render --out`` may write: a video, or one frame
RENDER_SUFFIXES = (".mp4", ".gif", ".png")


def cmd_render(args: argparse.Namespace) -> None:
    from pathlib import Path

    from cw_marl.evaluate import horizon_for
    from cw_marl.model.validation import check_int
    from cw_marl.viz.episode_recording import episode_seeds, run_episode
    from cw_marl.viz.frames import episode_frames

    out = Path(args.out)
    if out.suffix.lower() not in RENDER_SUFFIXES:
        raise CliError(f"--out must end in {', '.join(RENDER_SUFFIXES)} (a video, or one frame), got {args.out!r}")
    world, gamma, policy, name = policy_of(args)
    T = check_int("slots", args.slots if args.slots is not None else horizon_for(gamma), 1, 100_000)
    if out.suffix.lower() == ".png":
        check_int("slot", args.slot, 0, T - 1)
        T = args.slot + 1
    trace = run_episode(world, policy, gamma, T, episode_seeds(args.seed, 1)[0])
    out.parent.mkdir(parents=True, exist_ok=True)
    frames = episode_frames(world, trace)
    if out.suffix.lower() == ".png":
        import matplotlib.image

        *_, frame = frames
        matplotlib.image.imsave(out, frame)
        what = f"slot {args.slot}"
    else:
        try:
            import imageio.v2 as imageio
        except ImportError:
            raise CliError("--out .mp4/.gif needs imageio: pip install 'cw-marl[video]'") from None
        from tqdm import tqdm

        from cw_marl.envs.pettingzoo_env import ChaseOrWaitEnv

        fps = ChaseOrWaitEnv.metadata["render_fps"]
        with imageio.get_writer(out, fps=fps) as writer:
            for frame in tqdm(frames, total=T, desc="frames", disable=args.json, leave=False):
                writer.append_data(frame)
        what = f"{T} slots at {fps} frames/s"
    info = {"path": str(out), "policy": name, "slots": T, "return": trace.ret,
            "frame": args.slot if out.suffix.lower() == ".png" else None}
    emit(info, args.json, f"{out}: {name}, {what} (episode 0 of cw-marl inspect --seed {args.seed}, "
                          f"discounted return {trace.ret:.3f} over {T} slots)")


def cmd_sweep(args: argparse.Namespace) -> None:
    from cw_marl.sweep.grid import load_sweep
    from cw_marl.sweep.runner import run_sweep

    sweep = load_sweep(args.config)
    if args.workers is not None and args.workers < 1:
        raise CliError(f"--workers must be >= 1, got {args.workers}")
    report = run_sweep(sweep, executor=args.executor, address=args.address, workers=args.workers,
                       models_dir=args.models, out_root=args.out, progress=not args.json)
    out = report.to_dict()
    if args.json:
        emit(out, True)
    else:
        print(f"sweep {report.name} on {report.executor}: {report.jobs} jobs, {report.skipped} already finished, "
              f"{report.ran} ran in {report.seconds:.1f} s ({report.jobs_per_minute:.1f} jobs/min); "
              f"{report.finished} finished, {report.failed} failed")
        for f in report.failures:
            print(f"  failed: {f['job']}: {f['error']}")
        for v in report.files.values():
            print(f"  {v}")
    if report.failed:
        sys.exit(1)


def cmd_serve(args: argparse.Namespace) -> None:
    from cw_marl.serve.app import ServeSettings, read_token_file

    if args.batch_wait_ms > 1000:  # the command line's own, tighter limit (tests use longer waits)
        raise CliError(f"batch_wait_ms must be in [0, 1000], got {args.batch_wait_ms}")
    args.models = models_or_shipped(args.models)
    settings = ServeSettings(models_dir=args.models, token=read_token_file(args.token_file), host=args.host,
                             port=args.port, max_sessions=args.max_sessions, idle_seconds=args.idle_seconds,
                             max_body_bytes=args.max_body_bytes, batch_wait_ms=args.batch_wait_ms)
    import torch
    import uvicorn

    from cw_marl.serve.app import create_app

    torch.set_num_threads(1)  # micro-batches are small: one thread is fastest and leaves a core to uvicorn

    app = create_app(settings)
    token = settings.token
    n = len(app.state.store.models)
    if n == 0:
        raise CliError(f"--models {args.models}: no loadable checkpoint (*.pt) to serve")
    print(f"cw-marl serve: {n} models from {args.models} on http://{args.host}:{args.port} "
          f"(OpenAPI: /openapi.json){'; bearer token required' if token else ''}", file=sys.stderr)
    from cw_marl.serve.trace import install_from_env
    from cw_marl.serve.tuning import tune_gc_for_serving

    tracer = install_from_env()  # CW_MARL_SERVE_TRACE=FILE: every act's spans (cw-marl bench serve --profile)
    if tracer is not None:
        tracer.save_at_shutdown(app)
    tune_gc_for_serving()
    # no proxy-header rewriting (the service is reached directly; a proxy in front must be trusted by its own
    # rules) and no Server header: two layers less on every request
    uvicorn.run(app, host=args.host, port=args.port, log_level="warning", access_log=False, proxy_headers=False,
                server_header=False)


BENCH_TARGETS = ("env", "solve", "tabular", "train", "inspect", "serve", "sweep", "ppo", "compare", "bound",
                 "universal")


def build_parser() -> argparse.ArgumentParser:
    from cw_marl.compare import CONFIG_KEYS as COMPARE_CONFIG_KEYS
    from cw_marl.compare import CompareSettings
    from cw_marl.sweep.grid import DEFAULTS as SWEEP

    COMPARE = CompareSettings()
    parser = argparse.ArgumentParser(prog="cw-marl", description="Chase or wait: UAVs, hidden Markov users, "
                                     "exact solvers and learners.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("bench", help="throughput benchmarks (numbers for docs/PERFORMANCE.md)")
    p.add_argument("target", help=" | ".join(BENCH_TARGETS))
    p.add_argument("--slots", type=int, default=None, help="slots to time per run (default per target)")
    p.add_argument("--repeats", type=int, default=5, help="timed runs; the best is reported, the median beside it")
    p.add_argument("--quick", action="store_true",
                   help="solve: skip the ring N=6 case (about a minute); compare: 2,000 episodes, not 20,000; "
                        "bound: the ring of 128 users only (draw 12), not the line and the geometric graph")
    p.add_argument("--timesteps", type=int, default=200_000,
                   help="ppo: env steps of Stable-Baselines3 PPO training (a few minutes; needs the [rl] extra)")
    p.add_argument("--draw", type=int, default=None,
                   help="train: a world of the many-users study (cw_marl/model/draws.py; 12 = ring of 128 users) "
                        "instead of train/ring4_hetero.toml")
    p.add_argument("--frames", type=int, default=None, help="train: decisions to train (default 300,000)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="train: a [learner] key on top of the setup's settings (repeatable; VALUE read as JSON)")
    p.add_argument("--repeat", type=int, default=None,
                   help="serve: back-to-back runs, each figure's median and worst reported (default 1)")
    p.add_argument("--profile", action="store_true",
                   help="serve: trace every act in the service and report where the slowest 1%% spent their time")
    p.add_argument("--source", default=None, metavar="DIR",
                   help="serve: benchmark the service of another source tree (e.g. git archive of an older commit)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("solve", help="exact optimum: closed form (two users) or value iteration (small graphs); "
                       "--n-uavs 2: the team optimum with shared observations (team value iteration, N <= 5)")
    add_world_flags(p, default_topology="two_user")
    p.add_argument("--method", choices=["closed_form", "value_iteration"], default=None,
                   help="default: closed_form for two users, value_iteration otherwise")
    p.add_argument("--memory-cap", type=int, default=None, help="K: memory cap of value iteration")
    p.add_argument("--tolerance", type=float, default=1e-9, help="value iteration: bound on |V - V*|")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_solve)

    p = sub.add_parser("bound", help="upper bounds on the optimum at any N: Lagrangian (Whittle) relaxations "
                       "with travel, the position-coupled program, the fully observed MDP (small N)")
    add_world_flags(p)
    p.add_argument("--full-max-users", type=int, default=12,
                   help="solve the fully observed MDP up to this many users (N 2^N states, at most 16)")
    p.add_argument("--window", type=int, default=None,
                   help="coupled bound: each user sees the UAV's distance exactly up to this many slots "
                        "(default 8; larger: tighter and slower)")
    p.add_argument("--memory", type=int, default=None,
                   help="coupled bound: at most this many slots since a user was seen are kept exactly (default 48)")
    p.add_argument("--no-coupled", action="store_true", help="skip the position-coupled bound (one UAV only)")
    p.add_argument("--repeat", action="store_true", help="repeat --p/--q lists cyclically to --n-users")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bound)

    p = sub.add_parser("figures", help="reproduce the paper's figures as PNGs with their numbers in RESULTS.md")
    p.add_argument("--docs", default="docs", help="docs folder (figures go to DOCS/figures)")
    p.add_argument("--only", choices=["two_user", "tabular", "dqn", "compare"], default=None,
                   help="one part: two_user (Figs. 4-6, seconds), tabular (Figs. 7-9, Tables 2-3, ~13 min) or "
                        "dqn (the shipped checkpoints against the optimum and the baselines, ~5 min) or compare (every "
                        "policy on rings of 3-32 users, ~15 min)")
    p.add_argument("--models", default=None, help="dqn part: folder of the checkpoints (default: the shipped ones)")
    p.add_argument("--quick", action="store_true", help="tabular part with 1/20 of the updates (a smoke run)")
    p.set_defaults(func=cmd_figures)

    p = sub.add_parser("tabular", help="the paper's refined Q-learning (Algorithm 1) on any small topology")
    add_world_flags(p, default_topology="two_user")
    p.add_argument("--memory-cap", type=int, default=12, help="K: k is truncated at K")
    p.add_argument("--epsilon", type=float, default=0.5, help="exploration probability")
    p.add_argument("--iterations", type=int, default=100_000_000, help="Q-updates")
    p.add_argument("--lr-schedule", choices=["paper", "robust"], default="paper")
    p.add_argument("--streams", type=int, default=4096, help="parallel environment copies feeding the table")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=4096, help="Monte Carlo episodes for eval_return")
    p.add_argument("--out", default=None,
                   help="also publish the table here (refused where the file exists, unless --force); the run "
                        "always writes LOGS/runs/tabular_<world>-<time>/table.npz")
    p.add_argument("--force", action="store_true", help="let --out replace an existing file")
    p.add_argument("--logs", default="logs", help="folder of the run folders (LOGS/runs/)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_tabular)

    p = sub.add_parser("train", help="train the recurrent DQN (a TOML config from train/, or env flags)")
    p.add_argument("--config", default=None, help="train/<name>.toml; without it the env flags below are used")
    add_world_flags(p)
    p.add_argument("--seed", type=int, default=None, help="learner seed (default 0)")
    p.add_argument("--network", default=None,
                   help="auto (default: gru, or belief where a decision has more than 18 targets) | gru | mlp | "
                        "per_user (one shared-weight cell per user) | belief (each user's belief from its p and q, "
                        "no cell); per_user and belief run on any N and graph")
    p.add_argument("--user-model", action="store_const", const=True, default=None,
                   help="per_user only: feed each cell its user's belief, b_H and lambda from p and q "
                        "([learner] user_model; docs/dqn.md)")
    p.add_argument("--minutes", type=float, default=None, help="wall-clock budget")
    p.add_argument("--init", default=None, metavar="CHECKPOINT",
                   help="start from a checkpoint's weights (fine-tuning: e.g. models/universal.pt on this world; "
                        "its network, less exploration and a lower learning rate)")
    p.add_argument("--out", default=None, help="also publish the best checkpoint here at the end (refused if the "
                   "file exists, unless --force); without it the run writes only to logs/runs/<run>-<time>/")
    p.add_argument("--force", action="store_true", help="let --out replace an existing file")
    p.add_argument("--run", default=None, help="run name (default: the config's name)")
    p.add_argument("--resume", nargs="?", const=True, default=False, metavar="RUN",
                   help="continue a run from its last.pt: RUN is its folder, or without RUN the latest run "
                        "of this name")
    p.add_argument("--no-optimum", action="store_true",
                   help="skip the exact optimum line of learning_curve.png (N <= 5: a minute or more)")
    p.add_argument("--mixer", choices=["vdn", "qmix", "independent"], default=None,
                   help="a fleet (--n-uavs > 1): value decomposition of the shared Q-network (default vdn)")
    p.add_argument("--share-observations", action="store_true",
                   help="a fleet with one team memory: every UAV knows what any UAV has seen")
    p.add_argument("--json", action="store_true")
    # every flag defaults to "not given": TrainDefaults < --config file < explicit flags
    p.set_defaults(func=cmd_train, topology=None, travel_slots=None, p=None, q=None, reward=None, n_uavs=None,
                   gamma=None)

    p = sub.add_parser("promote", help="publish a training run's best checkpoint (never over a file without "
                       "--force)")
    p.add_argument("run", help="a run folder (logs/runs/NAME-TIME) or a run name (its latest run)")
    p.add_argument("--out", default=None, help="checkpoint path (default models/<run name>.pt)")
    p.add_argument("--force", action="store_true", help="replace an existing file")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_promote)

    p = sub.add_parser("plot", help="learning curves of training runs, overlaid, with the exact optimum (PNG)")
    p.add_argument("runs", nargs="+", metavar="RUN", help="run folders or run names (their latest run)")
    p.add_argument("--out", default=None, help="PNG path (default: RUN/learning_curve.png for one run, "
                   "logs/runs/learning_curves.png for several)")
    p.add_argument("--title", default=None)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("evaluate", help="mean discounted return of a checkpoint from the standard start")
    p.add_argument("--model", required=True)
    p.add_argument("--episodes", type=int, default=20_000)
    p.add_argument("--seed", type=int, default=0, help="evaluation seed (common random numbers)")
    p.add_argument("--vs-optimal", action="store_true",
                   help="also evaluate the exact optimum on the same seeds and report the ratio with its CI")
    p.add_argument("--state-budget", type=float, default=3e7,
                   help="--vs-optimal: the most belief states the solver may take (default 3e7, about 1 GiB)")
    p.add_argument("--json", action="store_true")
    add_world_flags(p)  # given ones override the checkpoint's world (per_user networks run on any N and graph)
    p.set_defaults(func=cmd_evaluate, topology=None, travel_slots=None, p=None, q=None, reward=None, n_uavs=None,
                   gamma=None)

    p = sub.add_parser("compare", help="every policy on the same worlds (common random numbers): table, CSV, "
                       "plot, --json")
    p.add_argument("--config", default=None, help="a TOML file with these options (a [compare] table); a flag given "
                   "on the command line beats the file")
    add_world_flags(p, n_users_list=True)
    p.add_argument("--repeat", action="store_true", default=None,
                   help="repeat --p/--q lists cyclically to each user count (the hot/cold pattern)")
    p.add_argument("--share-observations", action="store_true", default=None,
                   help="a fleet (--n-uavs > 1) with one team memory: every UAV knows what any UAV has seen")
    p.add_argument("--model", default=None, help="compare on this checkpoint's own config (and with it as dqn)")
    p.add_argument("--models", default=None, help=f"folder searched for a DQN checkpoint of each world (default "
                   f"{COMPARE.models_dir})")
    p.add_argument("--train", action="store_true", default=None,
                   help="train a DQN where no checkpoint matches (--train-minutes)")
    p.add_argument("--train-minutes", type=float, default=None, help=f"default {COMPARE.train_minutes}")
    p.add_argument("--policies", default=None, help=f"comma-separated subset, in table order (default "
                   f"{','.join(COMPARE.policies)})")
    p.add_argument("--episodes", type=int, default=None, help=f"default {COMPARE.episodes}")
    p.add_argument("--search-episodes", type=int, default=None,
                   help=f"episodes per candidate k_th (threshold; default {COMPARE.search_episodes})")
    p.add_argument("--tabular-updates", type=int, default=None,
                   help=f"Q-updates for tabular_q (default {COMPARE.tabular_updates:,})")
    p.add_argument("--max-exact-users", type=int, default=None,
                   help=f"solve the optimum up to this many users (default {COMPARE.max_exact_users})")
    p.add_argument("--seed", type=int, default=None, help="evaluation seed (common random numbers; default "
                   f"{COMPARE.seed})")
    p.add_argument("--out", default=None, help=f"folder for compare.md/.csv/.json/.png (default {COMPARE.out})")
    p.add_argument("--json", action="store_true")
    # every option falls back to CompareSettings (through a --config file first): None = not given
    p.set_defaults(**dict.fromkeys(COMPARE_CONFIG_KEYS))
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("inspect", help="record episodes of a policy for the Rerun viewer (.rrd, timeline slot)")
    p.add_argument("--model", default=None, help="a DQN checkpoint (its own env config)")
    p.add_argument("--policy", default=None, help="or a policy by name (optimal, threshold, myopic ...) on the "
                   "env flags")
    add_world_flags(p)
    p.add_argument("--episodes", type=int, default=1, help="one .rrd per episode")
    p.add_argument("--slots", type=int, default=None, help="slots per episode (default: gamma^T < 1e-6)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--share-observations", action="store_true",
                   help="a fleet (--n-uavs > 1) with one team memory (recorded once); default: one memory per UAV")
    p.add_argument("--out", default=None, help="logs/NAME.rrd (several episodes: NAME_ep0.rrd, NAME_ep1.rrd ...)")
    p.add_argument("--json", action="store_true")
    # None: not given (a checkpoint flies its own world and fleet size; --policy takes WORLD_DEFAULTS)
    p.set_defaults(func=cmd_inspect, n_uavs=None, topology=None, p=None, q=None, reward=None, gamma=None)

    p = sub.add_parser("render", help="one episode of a policy as video frames: an MP4 (or GIF), or the PNG of "
                       "one slot (the frames of render_mode='rgb_array')")
    p.add_argument("--model", default=None, help="a checkpoint (its own world), by path or shipped name")
    p.add_argument("--policy", default=None, help="or a policy by name (optimal, threshold, myopic ...) on the "
                   "world flags")
    add_world_flags(p)
    p.add_argument("--out", required=True, help="FILE.mp4 or FILE.gif (the episode), or FILE.png (one frame)")
    p.add_argument("--slot", type=int, default=0, help="--out FILE.png: the slot drawn (default 0)")
    p.add_argument("--slots", type=int, default=None, help="slots of the episode (default: gamma^T < 1e-6)")
    p.add_argument("--seed", type=int, default=0, help="the users' seed: episode 0 of cw-marl inspect --seed")
    p.add_argument("--share-observations", action="store_true",
                   help="a fleet (--n-uavs > 1) with one team memory; default: one memory per UAV")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_render, n_uavs=None, topology=None, p=None, q=None, reward=None, gamma=None)

    p = sub.add_parser("sweep", help="a grid of solve/train/evaluate jobs on Ray (or a process pool): one table")
    p.add_argument("--config", required=True, help="sweeps/NAME.toml")
    p.add_argument("--address", default=None, help="Ray cluster: auto or HOST:PORT (default: a local Ray instance)")
    p.add_argument("--workers", type=int, default=None, help="parallel jobs on the local machine (default: cores)")
    p.add_argument("--executor", choices=["auto", "ray", "process", "serial"], default=SWEEP.executor,
                   help="auto: Ray when installed, else a local process pool")
    p.add_argument("--models", default=SWEEP.models_dir, help="DQN checkpoints for the dqn method")
    p.add_argument("--out", default=SWEEP.out_root, help="results go to OUT/NAME/")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("serve", help="serve the DQN checkpoints of a folder over HTTP (FastAPI, OpenAPI schema)")
    p.add_argument("--models", default=None, help="checkpoints are loaded from this folder only (default: the shipped "
                   "checkpoints, package data cw_marl.models)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (non-loopback needs --token-file)")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--token-file", default=None, help="file holding the bearer token every request must carry")
    p.add_argument("--max-sessions", type=int, default=1024)
    p.add_argument("--idle-seconds", type=float, default=900.0, help="sessions unused this long expire")
    p.add_argument("--max-body-bytes", type=int, default=1 << 20, help="request body limit (413 above it)")
    p.add_argument("--batch-wait-ms", type=float, default=1.0,
                   help="how long the first request of a batch waits for others to join")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("demo", help="the main job on embedded defaults (what `make demo` runs)")
    p.add_argument("--episodes", type=int, default=2000)
    p.add_argument("--models", default=None, help="folder of the DQN checkpoints (default: the shipped ones, "
                   "package data cw_marl.models)")
    p.add_argument("--train", action="store_true", help="train DQNs for worlds without a checkpoint")
    p.add_argument("--train-minutes", type=float, default=10.0)
    p.add_argument("--out", default="logs/demo")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    import warnings

    def one_line(message, category, filename, lineno, file=None, line=None) -> None:
        """cw-marl's own warnings (a universal network outside its trained range) as one line each."""
        if issubclass(category, UserWarning) and "cw_marl" in str(filename):
            print(f"cw-marl {args.command}: warning: {' '.join(str(message).split())}", file=sys.stderr)
        else:
            shown(message, category, filename, lineno, file, line)

    shown = warnings.showwarning
    warnings.showwarning = one_line
    try:
        args.func(args)
    except ConfigError as exc:  # bad input: one line naming the field, exit 2
        print(f"cw-marl {args.command}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader went away (`cw-marl ... | head`): not a bug; quiet, like cat
        # Python flushes stdout again at exit; point it at devnull so that flush cannot raise once more
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141  # 128 + SIGPIPE, what a shell reports for a command killed by it
    except Exception:  # anything else is a bug: the traceback, and exit 1
        import traceback

        traceback.print_exc()
        print(f"cw-marl {args.command}: internal error (a bug in cw-marl, not in your input); please report it "
              "with the command line and the traceback above", file=sys.stderr)
        return 1
    finally:
        warnings.showwarning = shown
    return 0


if __name__ == "__main__":
    sys.exit(main())
