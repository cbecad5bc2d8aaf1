"""Write and run ``docs/tutorial.ipynb``, the first hour with cw-marl, from the cells below.

    python docs/make_tutorial.py            # build the notebook, execute it, save it with its outputs
    python docs/make_tutorial.py --check    # exit 1 where docs/tutorial.ipynb's cells differ from these

The notebook runs from the repository root and writes under ``logs/tutorial/`` only. tests/test_tutorial.py
executes the committed notebook from a copy of its cells (every cell within :data:`CELL_SECONDS`) and
checks that its cells are these.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "docs" / "tutorial.ipynb"
#: the most seconds one cell may take on a 2-core machine (the DQN cell trains for 24 s of them)
CELL_SECONDS = 60

CELLS: list[tuple[str, str]] = [
    ("markdown", """\
# cw-marl in one hour: chase or wait

A UAV serves ground users whose activity is a hidden idle/active Markov chain (`p` = P(idle -> active),
`q` = P(active -> active)). It sees only the user below it, and flying to another user costs
`travel_slots` slots with no reward. So it must decide: wait for the idle user below, or chase one it
cannot see? This notebook walks through the library top to bottom:

1. the environment, step by step, with action masks;
2. the paper's two-user closed form against exact value iteration;
3. the threshold policy;
4. a short DQN run and its learning curve;
5. `compare`: every policy on one world, as a table and a plot;
6. one episode as video frames;
7. the same episode in the Rerun viewer.

Run it from the repository root (`make test` does, with `nbclient`); it writes under `logs/tutorial/`."""),
    ("code", """\
%matplotlib inline
import os
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Image, Markdown, display

os.environ["RL_LOGGING_LEVEL"] = "WARNING"  # before torchrl is imported: no buffer set-up notes
OUT = Path("logs/tutorial")
OUT.mkdir(parents=True, exist_ok=True)"""),
    ("markdown", """\
## 1. The environment, step by step

The PettingZoo env is imported as PettingZoo's own envs are. Each UAV observes a dict: `observation`
(its position, flight, and whether the user below is active) and `action_mask`. In the default
`"neighbour"` view action `0` stays and action `i` flies to the `i`-th neighbour; the mask marks the
distinct actions (in flight only `0`, "continue")."""),
    ("code", """\
from cw_marl.envs import chase_or_wait_v1

env = chase_or_wait_v1.parallel_env(topology="ring", n_users=5, p=0.2, q=0.8, passive_users=False)
obs, infos = env.reset(seed=0)
print("action space:", env.action_space("uav_0"), "  observation size:",
      env.observation_space("uav_0")["observation"].shape[0])
for slot in range(8):
    mask = obs["uav_0"]["action_mask"]
    active_below = bool(obs["uav_0"]["observation"][-1])
    action = 0 if active_below or mask.sum() == 1 else 1  # stay on an active user, else chase neighbour 1
    obs, rewards, terminations, truncations, infos = env.step({"uav_0": action})
    print(f"slot {slot}: mask {mask.tolist()}  user below active: {active_below!s:5}  action {action}"
          f"  -> reward {rewards['uav_0']}")"""),
    ("markdown", """\
## 2. Two users: the closed form against value iteration

For two users (the paper's Fig. 1) the optimal policy is a threshold on the time since the other user
was seen, with a closed form (Section 4). Value iteration on the belief MDP is an independent algorithm;
the two must agree."""),
    ("code", """\
from cw_marl import make_world
from cw_marl.solvers.api import solve_world

rows = []
for p, q, n in [(0.1, 0.9, 3), (0.2, 0.8, 2), (0.05, 0.6, 4), (0.3, 0.9, 1)]:
    world = make_world("two_user", travel_slots=n, p=p, q=q)
    cf = solve_world(world, 0.9, method="closed_form")
    vi = solve_world(world, 0.9, method="value_iteration")
    assert abs(cf["value_stationary"] - vi["value_stationary"]) < 1e-6 and cf["k_th"] == vi["k_th"]
    rows.append(f"| {p} | {q} | {n} | {cf['regime'][0]} | {cf['k_th'][0]} | {cf['value_stationary']:.6f} | "
                f"{vi['value_stationary']:.6f} |")
display(Markdown("| p | q | travel slots | regime | k_th | closed form | value iteration |\\n"
                 "|---|---|---|---|---|---|---|\\n" + "\\n".join(rows)))"""),
    ("markdown", """\
## 3. The threshold policy

On a ring the paper's threshold policy waits on an idle user until the oldest neighbour has not been
seen for `k_th` slots, then chases it. The registry builds every policy by name; `evaluate` runs
episodes on common random numbers, so policies are compared on the same users' chains."""),
    ("code", """\
from cw_marl import registry
from cw_marl.evaluate import evaluate

ring = make_world("ring", n_users=4, p=[0.1, 0.2, 0.15, 0.3], q=[0.9, 0.8, 0.85, 0.75])
settings = registry.PolicySettings(search_episodes=500, progress=False)
for name in ("optimal", "threshold", "myopic"):
    policy, detail = registry.make_policy(name, ring, 0.9, settings)
    ev = evaluate(ring, policy, 0.9, episodes=2000, seed=0)
    print(f"{name:>10}: {ev.mean_return:.3f} +- {ev.ci95:.3f}  {detail}")"""),
    ("markdown", """\
## 4. A short DQN run and its learning curve

The recurrent DQN (torchrl) trains on batched copies of the env. Twenty-four seconds is far from
converged (the shipped `ring4_hetero` checkpoint trained for an hour), but the curve already climbs
towards the exact optimum, drawn as the reference line."""),
    ("code", """\
from dataclasses import replace

from cw_marl.learners.dqn_train import fit, resolve_training
from cw_marl.viz.learning_curves import read_curve

flags = {"topology": "ring", "n_users": 4, "p": [0.1, 0.2, 0.15, 0.3], "q": [0.9, 0.8, 0.85, 0.75]}
name, world, cfg = resolve_training(None, flags)
cfg = replace(cfg, batch_envs=64, learning_starts=2000, eps_frames=30_000, eval_every_frames=8000,
              eval_episodes=300)
result = fit(world, cfg, "tutorial_dqn", logs_dir=OUT, minutes=0.4, reference=True, progress=False)
curve = read_curve(result.run_dir)
fig, ax = plt.subplots(figsize=(6, 3.2), dpi=80)
ax.errorbar(curve.frames, curve.eval_return, yerr=curve.eval_ci95, marker="o", capsize=3, label="DQN")
ax.axhline(curve.reference["value"], color="k", ls="--", label=f"exact optimum ({curve.reference['kind']})")
ax.set_xlabel("decisions trained")
ax.set_ylabel("mean discounted return")
ax.legend()
plt.show()
print(f"{result.frames:,} decisions in {result.seconds:.0f} s; best evaluation {result.best_eval:.3f}")"""),
    ("markdown", """\
## 5. `compare`: every policy on the same worlds

`cw-marl compare` is the command our users run most; here is its library form on rings of 3 to 8
homogeneous users, with the shipped DQN checkpoints as the `dqn` row (found by world among the package's
checkpoints). The exact optimum is solved up to 5 users. The same table comes from
`cw-marl compare --n-users 3,4,5,8 --episodes 1000`."""),
    ("code", """\
from cw_marl import compare as cmp
from cw_marl.model.worlds import worlds_for

rings = worlds_for("ring", [3, 4, 5, 8], p=0.2, q=0.8)
settings = cmp.CompareSettings(policies=("optimal", "dqn", "threshold", "whittle", "myopic", "round_robin",
                                         "random"), episodes=1000, search_episodes=500, progress=False)
result = cmp.compare(rings, 0.9, settings)
display(Markdown(cmp.wide_table(result)))
paths = cmp.write_outputs(result, OUT / "compare", "rings of homogeneous users, gamma = 0.9")
display(Image(filename=paths["plot"], width=640))"""),
    ("markdown", """\
## 6. One episode as frames

`render_mode="rgb_array"` gives a frame per slot: the graph with each user active (green) or idle (grey),
the UAV and its flight, its beliefs as bars, and the slot, reward and return. Gymnasium's `RecordVideo`
turns them into an MP4, and so does `cw-marl render --model ring4_hetero --out episode.mp4`. Here the
shipped DQN flies the gymnasium view, registered as `cw_marl/ChaseOrWait-v1` (every second slot shown)."""),
    ("code", """\
import gymnasium

import cw_marl

policy = cw_marl.load_policy("ring4_hetero")
env = gymnasium.make("cw_marl/ChaseOrWait-v1", render_mode="rgb_array", **policy.env_config)
obs, _ = env.reset(seed=3)
policy.reset(seed=3)
frames = [env.render()]
for _ in range(11):
    target = policy.act({"uav_0": obs})["uav_0"]
    obs, reward, terminated, truncated, _ = env.step(target)
    frames.append(env.render())
fig, axes = plt.subplots(2, 3, figsize=(12, 4.6), dpi=80)
for ax, frame in zip(axes.flat, frames[::2]):
    ax.imshow(frame)
    ax.axis("off")
plt.tight_layout()
plt.show()"""),
    ("markdown", """\
## 7. The same policy in the Rerun viewer

`cw-marl inspect` (here its library form) writes a Rerun recording: the graph, the beliefs, the
Q-values at each decision and the decision log, on a `slot` timeline."""),
    ("code", """\
from cw_marl.viz.episode_recording import record

(summary,) = record(policy.world, policy.batched, policy.gamma, OUT / "ring4_hetero.rrd", seed=0,
                    name="tutorial")
print(f"{summary['path']}: {summary['slots']} slots, {summary['decisions']} decisions, "
      f"return {summary['return']:.3f}")
display(Markdown(f"Open it with `rerun {summary['path']}` (no display: `rerun --serve-web "
                 f"{summary['path']}`, then http://127.0.0.1:9090), or the file itself: "
                 f"[{summary['path']}](../{summary['path']})."))"""),
]


def build():
    import nbformat

    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_markdown_cell(src) if kind == "markdown" else nbformat.v4.new_code_cell(src)
                for kind, src in CELLS]
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    return nb


def execute(nb, cwd: Path = ROOT, cell_seconds: int = CELL_SECONDS) -> list[float]:
    """Run the notebook in place (cwd ``cwd``); returns each code cell's seconds. A cell past
    ``cell_seconds`` or an error stops it (nbclient raises)."""
    import os

    from nbclient import NotebookClient

    seconds: list[float] = []

    def timed(cell, cell_index, **_):
        if cell.cell_type == "code":
            seconds.append(time.perf_counter() - t0[0])

    t0 = [0.0]

    def start(cell, cell_index, **_):
        t0[0] = time.perf_counter()

    os.environ.setdefault("TQDM_DISABLE", "1")
    client = NotebookClient(nb, timeout=cell_seconds, kernel_name="python3",
                            resources={"metadata": {"path": str(cwd)}}, on_cell_start=start, on_cell_executed=timed)
    client.execute()
    return seconds


def cells_of(path: Path) -> list[tuple[str, str]]:
    import nbformat

    nb = nbformat.read(path, as_version=4)
    return [(c.cell_type, c.source) for c in nb.cells]


def main(argv=None) -> int:
    import nbformat

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 where the committed notebook's cells are stale")
    args = ap.parse_args(argv)
    if args.check:
        stale = not NOTEBOOK.exists() or cells_of(NOTEBOOK) != CELLS
        print(f"{NOTEBOOK}: {'stale, run python docs/make_tutorial.py' if stale else 'up to date'}")
        return int(stale)
    nb = build()
    t = time.perf_counter()
    seconds = execute(nb)
    for cell in nb.cells:  # outputs only: no timings or ids that change every run
        cell.pop("execution", None)
        cell.get("metadata", {}).pop("execution", None)
    nbformat.write(nb, NOTEBOOK)
    print(f"wrote {NOTEBOOK}: {len(seconds)} code cells in {time.perf_counter() - t:.0f} s "
          f"(slowest {max(seconds):.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
