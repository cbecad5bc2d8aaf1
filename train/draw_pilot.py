"""Pilot: one draw of the many-users study trained with changed learner settings (issue 14).

The study (``train/many_users.py``) trains every draw with the default learner settings; this script
trains one draw with ``--set KEY=VALUE`` changes (``DQNConfig`` keys, VALUE read as JSON), the same CPU-time
budget, and evaluates it beside the study's simple baselines on the same episodes (common random numbers,
``--episodes`` from ``--eval-seed``, paired 95% CIs of the DQN's ratio to each). It answers "would this
setting close the gap on this world?" before a default changes and the study reruns; its numbers are a
pilot's, one seed, not the study's table.

    python train/draw_pilot.py --draw 6 --minutes 10 --set n_step=3
    python train/draw_pilot.py --draw 6 --minutes 10 --set n_step=3 --set tau=0.05 --json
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

from cw_marl.evaluate import evaluate, paired_ratio  # noqa: E402
from cw_marl.model import draws as world_draws  # noqa: E402
from cw_marl.model.validation import ConfigError  # noqa: E402
from cw_marl.policies import registry  # noqa: E402

#: the baselines the pilot compares with (the planner takes minutes per world: the study has it)
BASELINES = ("always_move", "round_robin", "threshold", "whittle", "myopic")
#: the training budget counts CPU time, as in the study
TRAIN_CLOCK = "cpu"


def learner_changes(pairs: list[str]) -> dict:
    """``--set KEY=VALUE`` pairs as ``DQNConfig`` changes (VALUE read as JSON: true, 0.05, 3)."""
    from cw_marl.learners.dqn import DQNConfig

    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise ConfigError(f"--set: expected KEY=VALUE, got {pair!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    DQNConfig.from_dict({"gamma": 0.9, **out})  # unknown keys and bad values: one line naming the field
    return out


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
    except (ConfigError, ValueError) as e:
        print(f"draw_pilot: {e}", file=sys.stderr)
        return 2

    import torch

    from cw_marl.learners.dqn import DQNConfig
    from cw_marl.learners.dqn_train import train

    torch.set_num_threads(1)
    cfg = DQNConfig(gamma=d["gamma"], **changes).validated()
    name = f"draw{d['id']}_" + "_".join(f"{k}{v}" for k, v in changes.items()) if changes else f"draw{d['id']}"
    res = train(world, cfg, name, logs_dir=args.out, minutes=args.minutes, progress=not args.quiet,
                reference=False, clock=TRAIN_CLOCK)
    settings = registry.PolicySettings(episodes=args.episodes, seed=args.eval_seed,
                                       search_episodes=args.search_episodes, dqn_model=Path(res.model_path),
                                       progress=not args.quiet).validated()
    ev = {}
    for name in (*BASELINES, "dqn"):
        policy, _ = registry.make_policy(name, world, d["gamma"], settings)
        ev[name] = evaluate(world, policy, d["gamma"], episodes=args.episodes, seed=args.eval_seed)
    out = {"draw": d, "changes": changes, "learner": cfg.to_dict(), "model": str(res.model_path),
           "frames": res.frames, "updates": res.updates, "minutes": args.minutes, "clock": TRAIN_CLOCK,
           "episodes": args.episodes, "eval_seed": args.eval_seed,
           "returns": {k: {"mean": e.mean_return, "ci95": e.ci95} for k, e in ev.items()},
           "dqn_over": {k: dict(zip(("ratio", "ci95"), paired_ratio(ev["dqn"], ev[k]), strict=True))
                        for k in BASELINES}}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"draw {d['id']} ({d['topology']}, N = {d['n_users']}, gamma {d['gamma']}), changes {changes}: "
              f"{res.frames:,} decisions, {res.updates:,} updates")
        for k in BASELINES:
            r = out["dqn_over"][k]
            print(f"  dqn {ev['dqn'].mean_return:.3f} / {k} {ev[k].mean_return:.3f} = "
                  f"{100 * r['ratio']:.2f}% +- {100 * r['ci95']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
