"""One sweep job: build one policy on one world and evaluate it (the code of ``cw-marl compare``)."""

from __future__ import annotations

import os
import time

import numpy as np


def run_job(config: dict, models_dir: str = "models") -> dict:
    """Evaluate ``config["method"]`` on the job's world; returns the row and the per-episode returns.

    Deterministic given the config: the same job gives the same numbers serially, on a process pool or
    on Ray. A policy that cannot run on the world (the optimum past the solver's size ...) is a finished
    job with no number and the reason in ``detail``; anything else that goes wrong raises (and is retried).
    """
    import torch

    from cw_marl.compare import CompareSettings, PolicyUnavailableError, make_policy
    from cw_marl.evaluate import evaluate
    from cw_marl.model.config import make_world

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    c = config
    ev = c["evaluate"]
    world = make_world(c["topology"], c["n_users"], c["travel_slots"], c["p"], c["q"])
    settings = CompareSettings(episodes=ev["episodes"], seed=c["seed"], search_episodes=ev["search_episodes"],
                               policies=(c["method"],), models_dir=models_dir, train=ev["train"],
                               train_minutes=ev["train_minutes"], tabular_updates=ev["tabular_updates"],
                               max_exact_users=ev["max_exact_users"], progress=False).validated()
    row = {"mean_return": None, "ci95": None, "hit_rate": None, "episodes": 0, "detail": ""}
    returns = None
    try:
        policy, row["detail"] = make_policy(c["method"], world, c["gamma"], settings)
        e = evaluate(world, policy, c["gamma"], episodes=settings.episodes, seed=c["seed"])
        row.update(mean_return=e.mean_return, ci95=e.ci95, hit_rate=e.hit_rate, episodes=e.episodes)
        returns = e.returns
    except PolicyUnavailableError as exc:
        row["detail"] = str(exc)
    return {"row": row, "returns": None if returns is None else np.asarray(returns, dtype=np.float64),
            "seconds": time.perf_counter() - t0, "pid": os.getpid()}
