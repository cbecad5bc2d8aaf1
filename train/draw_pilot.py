"""Pilot: one draw of the many-users study trained with changed learner settings (issue 14).

The study (``train/many_users.py``) trains every draw with the default learner settings; this script
trains one draw with ``--set KEY=VALUE`` changes (``DQNConfig`` keys, VALUE read as JSON), the same CPU-time
budget, and evaluates it beside the study's simple baselines on the same episodes (common random numbers,
``--episodes`` from ``--eval-seed``, paired 95% CIs of the DQN's ratio to each). It answers "would this
setting close the gap on this world?" before a default changes and the study reruns; its numbers are a
pilot's, one seed, not the study's table. ``--model`` evaluates a checkpoint of the draw instead (the
study's, ``logs/many_users/runs/draw<id>-*/best.pt``), nothing trained.

It also reports ``value_check``: the network's greedy Q-value at the first decision (the value it believes
the standard start has) beside the discounted return its greedy policy then collects in one training-length
episode (a lower bound on the true value: the episode is cut at ``max_slots``), over 256 copies. A Q-value
far below that return means the run stopped long before its values converged. ``users_visited``: the users
the UAV decides over in that episode, in any copy (a policy that camps near the start shows few).

    python train/draw_pilot.py --draw 6 --minutes 10 --set n_step=3
    python train/draw_pilot.py --draw 6 --minutes 10 --set n_step=3 --set tau=0.05 --json
    python train/draw_pilot.py --draw 4 --model logs/many_users/runs/draw4-20261218-020901/best.pt
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

# torchrl logs INFO lines to stdout at import; keep stdout for results (--json), as cw_marl/cli.py does
os.environ.setdefault("TORCHRL_CONSOLE_STREAM", "stderr")
os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cw_marl import registry  # noqa: E402
from cw_marl.evaluate import evaluate, paired_ratio  # noqa: E402
from cw_marl.model import draws as world_draws  # noqa: E402
from cw_marl.model.validation import ConfigError, parse_settings  # noqa: E402

#: the baselines the pilot compares with (the planner takes minutes per world: the study has it)
BASELINES = ("always_move", "round_robin", "threshold", "whittle", "myopic")
#: the training budget counts CPU time, as in the study
TRAIN_CLOCK = "cpu"


def learner_changes(pairs: list[str]) -> dict:
    """``--set KEY=VALUE`` pairs as ``DQNConfig`` changes (VALUE read as JSON: true, 0.05, 3); ``gamma`` is
    the draw's and cannot be changed."""
    out = parse_settings(pairs)
    if "gamma" in out:
        raise ConfigError("--set: gamma is the draw's discount (the world's), not a learner setting to change")
    return out


def value_check(model: Path, copies: int = 256, seed: int = 0) -> dict:
    """The greedy max Q at the first decision against the greedy discounted return of one training-length
    episode (decision level, eq. 12 discounts), mean over ``copies`` env copies (module docstring)."""
    import torch

    from cw_marl.core import ObservationLayout
    from cw_marl.envs.torchrl_env import ChaseOrWaitTorchEnv
    from cw_marl.learners.dqn import Collector, n_max_of
    from cw_marl.learners.dqn_policy import network_from_checkpoint, read_checkpoint

    world, cfg, net = network_from_checkpoint(read_checkpoint(model), model)
    policy, egreedy = net.exploring(cfg)
    egreedy.eps.fill_(0.0)
    env = ChaseOrWaitTorchEnv(batch_size=copies, seed=seed, world=world, decision_level=True)
    rows = Collector(env, net, policy, cfg.hidden, n_max_of(world)).collect(world.max_slots)
    with torch.no_grad():
        _, q, _ = net.greedy_step(rows["features"][:, 0], rows["action_mask"][:, 0], rows["recurrent_state"][:, 0],
                                  torch.ones(copies, 1, dtype=torch.bool))
    first = torch.cumsum(rows["episode_start"].long(), dim=1) <= 1  # the first episode's decisions only
    elapsed = torch.cumsum(rows["slots"].float(), dim=1) - rows["slots"].float()
    ret = (first * cfg.gamma ** elapsed * rows["reward"]).sum(dim=1)
    position = rows["features"][..., ObservationLayout(world.n_users, world.obs_mode).position].argmax(dim=-1)
    return {"q_start": float(q.max(dim=-1).values.mean()), "greedy_return_one_episode": float(ret.mean()),
            "users_visited": sorted(set(position[first].tolist())),
            "max_slots": world.max_slots, "copies": copies}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draw", type=int, required=True, help="the study's draw id (train/many_users.py)")
    ap.add_argument("--seed", type=int, default=world_draws.STUDY_SEED, help="seed of the world draws")
    ap.add_argument("--minutes", type=float, default=10.0, help="training: one core's CPU minutes")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a DQNConfig change (repeatable)")
    ap.add_argument("--episodes", type=int, default=4000, help="evaluation episodes per policy")
    ap.add_argument("--search-episodes", type=int, default=2000, help="episodes per k_th candidate of threshold")
    ap.add_argument("--eval-seed", type=int, default=0)
    ap.add_argument("--out", default="logs/draw_pilot", help="training runs go to OUT/runs/")
    ap.add_argument("--model", default=None, help="evaluate this checkpoint of the draw; train nothing")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        if args.minutes <= 0:
            raise ConfigError(f"--minutes must be > 0, got {args.minutes}")
        if args.episodes < 2:
            raise ConfigError(f"--episodes must be >= 2, got {args.episodes}")
        changes = learner_changes(args.set)
        d = world_draws.draw(args.draw, seed=args.seed)
        world = world_draws.world(d)
        from cw_marl.learners.dqn import DQNConfig

        # every check before the training: a bad value must not cost the --minutes first
        cfg = DQNConfig.from_dict({"gamma": d["gamma"], **changes}).for_world(world)
        registry.PolicySettings(episodes=args.episodes, seed=args.eval_seed,
                                search_episodes=args.search_episodes).validated()
        if args.model is not None:
            if args.set:
                raise ConfigError("--set trains a new network; with --model nothing is trained")
            from cw_marl.learners.dqn_policy import read_checkpoint

            blob = read_checkpoint(args.model)
            if blob["world"] != world.env_kwargs():
                raise ConfigError(f"--model: {args.model} was not trained on draw {args.draw}")
    except (ConfigError, ValueError) as e:
        print(f"draw_pilot: {e}", file=sys.stderr)
        return 2

    import torch

    from cw_marl.learners.dqn_train import train

    torch.set_num_threads(1)
    if args.model is None:
        name = f"draw{d['id']}_" + "_".join(f"{k}{v}" for k, v in changes.items()) if changes else f"draw{d['id']}"
        res = train(world, cfg, name, logs_dir=args.out, minutes=args.minutes, progress=not args.quiet,
                    reference=False, clock=TRAIN_CLOCK)
        model, frames, updates = Path(res.model_path), res.frames, res.updates
    else:
        from cw_marl.learners.dqn_policy import learner_as_trained

        model, frames, updates = Path(args.model), None, None
        cfg = DQNConfig.from_dict(learner_as_trained(blob["learner"]))
    settings = registry.PolicySettings(episodes=args.episodes, seed=args.eval_seed,
                                       search_episodes=args.search_episodes, dqn_model=model,
                                       progress=not args.quiet).validated()
    ev = {}
    for name in (*BASELINES, "dqn"):
        policy, _ = registry.make_policy(name, world, d["gamma"], settings)
        ev[name] = evaluate(world, policy, d["gamma"], episodes=args.episodes, seed=args.eval_seed)
    out = {"draw": d, "changes": changes, "learner": cfg.to_dict(), "model": str(model),
           "frames": frames, "updates": updates, "minutes": args.minutes, "clock": TRAIN_CLOCK,
           "value_check": value_check(model),
           "episodes": args.episodes, "eval_seed": args.eval_seed,
           "returns": {k: {"mean": e.mean_return, "ci95": e.ci95} for k, e in ev.items()},
           "dqn_over": {k: dict(zip(("ratio", "ci95"), paired_ratio(ev["dqn"], ev[k]), strict=True))
                        for k in BASELINES}}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"draw {d['id']} ({d['topology']}, N = {d['n_users']}, gamma {d['gamma']}), changes {changes}: "
              + (f"{frames:,} decisions, {updates:,} updates" if frames is not None else f"checkpoint {model}"))
        vc = out["value_check"]
        print(f"  Q at the first decision {vc['q_start']:.2f}; greedy return of one {vc['max_slots']}-slot "
              f"episode {vc['greedy_return_one_episode']:.2f}, over users {vc['users_visited']}")
        for k in BASELINES:
            r = out["dqn_over"][k]
            print(f"  dqn {ev['dqn'].mean_return:.3f} / {k} {ev[k].mean_return:.3f} = "
                  f"{100 * r['ratio']:.2f}% +- {100 * r['ci95']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
