"""Monte Carlo returns on the batched core, with common random numbers across policies.

The users' chains consume one raw draw per copy and slot whatever the UAVs do, so two policies evaluated
with the same seed see exactly the same user trajectories (common random numbers).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cw_marl.core import BatchedCore
from cw_marl.model.config import WorldConfig
from cw_marl.policies.base import BatchedPolicy


def horizon_for(gamma: float, tail: float = 1e-6) -> int:
    """Smallest ``T`` with ``gamma^T < tail``: episodes this long miss less than ``tail R / (1-gamma)``."""
    return int(math.floor(math.log(tail) / math.log(gamma))) + 1


@dataclass
class Evaluation:
    policy: str
    mean_return: float
    ci95: float
    hit_rate: float
    episodes: int
    horizon: int
    returns: np.ndarray

    def to_dict(self) -> dict:
        return {"policy": self.policy, "mean_return": self.mean_return, "ci95": self.ci95,
                "hit_rate": self.hit_rate, "episodes": self.episodes, "horizon": self.horizon}


def evaluate(world: WorldConfig, policy: BatchedPolicy, gamma: float, episodes: int = 4096,
             seed: int = 0, batch_size: int = 4096, horizon: int | None = None) -> Evaluation:
    """Mean discounted return (summed over UAVs) from the standard start, with a 95% normal CI.

    ``hit_rate`` is the mean number of served active users per UAV and slot over the horizon.
    """
    T = horizon or horizon_for(gamma)
    returns = np.empty(episodes)
    hits = np.empty(episodes)
    done = 0
    chunk_seed = np.random.SeedSequence(seed)
    while done < episodes:
        B = min(batch_size, episodes - done)
        core = BatchedCore(world, B, np.random.default_rng(chunk_seed.spawn(1)[0]))
        policy.reset(core)
        ret = np.zeros(B)
        served = np.zeros(B)
        discount = 1.0
        for _ in range(T):
            r = core.step(policy.act(core)).uav_reward.sum(axis=1)
            ret += discount * r
            served += r
            discount *= gamma
        returns[done:done + B] = ret
        hits[done:done + B] = served / (world.reward * T * world.n_uavs)
        done += B
    ci = 1.96 * returns.std(ddof=1) / math.sqrt(episodes) if episodes > 1 else float("nan")
    return Evaluation(policy.name, float(returns.mean()), float(ci), float(hits.mean()), episodes, T, returns)


def paired_ratio(a: Evaluation, b: Evaluation) -> tuple[float, float]:
    """``mean(a) / mean(b)`` and its 95% CI half-width on paired samples (same seed: delta method)."""
    r = a.mean_return / b.mean_return
    d = a.returns - r * b.returns
    return float(r), float(1.96 * d.std(ddof=1) / np.sqrt(len(d)) / b.mean_return)


def paired_diff(a: Evaluation, b: Evaluation) -> tuple[float, float]:
    """``mean(a - b)`` and its 95% CI half-width on paired samples."""
    d = a.returns - b.returns
    return float(d.mean()), float(1.96 * d.std(ddof=1) / np.sqrt(len(d)))
