"""One sweep job: build one policy on one world and evaluate it (the code of ``cw-marl compare``)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np


def run_job(config: dict, models_dir: str = "models") -> dict:
    """Evaluate ``config["method"]`` on the job's world; returns the row and the per-episode returns.

    Deterministic given the config: the same job gives the same numbers serially, on a process pool or
    on Ray. A policy that cannot run on the world (the optimum past the solver's size ...) is a finished
    job with no number and the reason in ``detail``; anything else that goes wrong raises (and is retried).
    """
    import torch

    from cw_marl.model.config import make_world
    from cw_marl.registry import PolicySettings, run_policy
    from cw_marl.sweep.grid import graph_of

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    c = config
    ev = c["evaluate"]
    world = make_world(c["topology"], c["n_users"], c["travel_slots"], c["p"], c["q"], **graph_of(c))
    settings = PolicySettings(episodes=ev["episodes"], seed=c["seed"], search_episodes=ev["search_episodes"],
                              models_dir=models_dir, train=ev["train"], train_minutes=ev["train_minutes"],
                              tabular_updates=ev["tabular_updates"], max_exact_users=ev["max_exact_users"],
                              progress=False).validated()
    if c["method"] == "dqn" and settings.train:
        settings.dqn_model = job_checkpoint(world, c, settings)
    row = {"mean_return": None, "ci95": None, "hit_rate": None, "episodes": 0, "detail": ""}
    returns = None
    e, row["detail"] = run_policy(c["method"], world, c["gamma"], settings)
    if e is not None:
        row.update(mean_return=e.mean_return, ci95=e.ci95, hit_rate=e.hit_rate, episodes=e.episodes)
        returns = e.returns
    return {"row": row, "returns": None if returns is None else np.asarray(returns, dtype=np.float64),
            "seconds": time.perf_counter() - t0, "pid": os.getpid()}


def job_checkpoint(world, config: dict, settings) -> Path:
    """The checkpoint of a ``dqn`` job with ``train = true``: one of this world in ``models_dir``, else one
    trained for this job in a run folder named by the whole job's key (seed and every setting included:
    ``logs/runs/sweep_<key>-<time>/``), so two jobs never write the same file."""
    from cw_marl.checkpoints import find
    from cw_marl.registry import train_dqn
    from cw_marl.sweep.grid import job_key

    found = find(world, config["gamma"], settings.models_dir, "dqn")
    if found is not None:
        return found
    return train_dqn(world, config["gamma"], settings, run=f"sweep_{job_key(config)}")
