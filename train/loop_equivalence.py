"""Does this tree's training loop train the same networks as an earlier commit's?

Trains a small one-UAV DQN and a small fleet (with a demonstrator and the final selection) for a fixed
number of frames with the same seed, once with this tree's code and once with the code of ``--against``
(unpacked with ``git archive`` into a temporary folder), and compares best.pt and last.pt weight by
weight. Frames, not minutes, bound the runs, so the comparison does not depend on the machine's speed.

    python train/loop_equivalence.py --against 2fcee2b
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

RUN = r'''
import sys
from cw_marl.model.config import make_world
from cw_marl.learners.dqn import DQNConfig
from cw_marl.learners.dqn_train import train
from cw_marl.learners.fleet_dqn import FleetDQNConfig
from cw_marl.learners.fleet_train import train_fleet
out = sys.argv[1]
w = make_world(topology="ring", n_users=4, p=0.2, q=0.8, max_slots=200)
cfg = DQNConfig(gamma=0.9, batch_envs=32, total_frames=12_000, learning_starts=2_000, eval_every_frames=4_000,
                eval_episodes=100, replay_frames=20_000, opening_replay=256)
train(w, cfg, "single", logs_dir=out, progress=False)
wf = make_world(topology="ring", n_users=4, p=0.2, q=0.8, n_uavs=2)
fc = FleetDQNConfig(gamma=0.9, batch_envs=16, total_frames=8_000, learning_starts=1_000, eval_every_frames=2_000,
                    eval_episodes=100, replay_frames=4_000, select_top=2, select_episodes=100,
                    demonstrator="partition", demo_share=0.25)
train_fleet(wf, fc, "fleet", logs_dir=out)
'''


def train_with(code_root: Path, out: Path) -> None:
    env = {"PYTHONPATH": str(code_root), "PATH": "/usr/bin:/bin"}
    subprocess.run([sys.executable, "-c", RUN, str(out)], check=True, env=env, cwd=out, capture_output=True)


def main() -> int:
    import torch

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", required=True, help="the commit whose loop is the reference")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        old = tmp / "old"
        old.mkdir()
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.against, "cw_marl"], check=True,
                                 capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(old)], input=archive, check=True)
        runs = {}
        for label, code in (("old", old), ("new", ROOT)):
            (tmp / f"runs_{label}").mkdir()
            train_with(code, tmp / f"runs_{label}")
            runs[label] = tmp / f"runs_{label}" / "runs"
        same = True
        for kind in ("single", "fleet"):
            for name in ("best.pt", "last.pt"):
                a, b = (torch.load(next(runs[label].glob(f"{kind}-*")) / name, weights_only=True)
                        for label in ("old", "new"))
                equal = all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
                equal = equal and set(a["model"]) == set(b["model"]) and a["frames"] == b["frames"]
                print(f"{kind} {name}: weights {'identical' if equal else 'DIFFER'} (frames {b['frames']}, "
                      f"best_eval {b['best_eval']:.6f})")
                same &= equal
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
