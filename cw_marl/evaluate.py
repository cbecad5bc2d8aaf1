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
from cw_marl.model.validation import check_int
from cw_marl.policies.base import BatchedPolicy, CandidateBank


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

    @classmethod
    def of_returns(cls, policy: str, returns: np.ndarray, hit_rate: float = float("nan"), horizon: int = 0
                   ) -> Evaluation:
        """The evaluation of per-episode ``returns``: their mean and its 95% CI half-width."""
        r = np.asarray(returns, dtype=np.float64)
        ci = 1.96 * r.std(ddof=1) / math.sqrt(len(r)) if len(r) > 1 else float("nan")
        return cls(policy, float(r.mean()), float(ci), float(hit_rate), len(r), horizon, r)

    def to_dict(self) -> dict:
        return {"policy": self.policy, "mean_return": self.mean_return, "ci95": self.ci95,
                "hit_rate": self.hit_rate, "episodes": self.episodes, "horizon": self.horizon}


def evaluate(world: WorldConfig, policy: BatchedPolicy, gamma: float, episodes: int = 4096,
             seed: int = 0, batch_size: int = 4096, horizon: int | None = None) -> Evaluation:
    """Mean discounted return (summed over UAVs) from the standard start, with a 95% normal CI.

    Episodes run ``horizon`` slots (default :func:`horizon_for`), and at most the world's own ``horizon``.

    ``hit_rate`` is the mean number of served active users per UAV and slot over the horizon.
    """
    return _evaluate(world, policy, None, gamma, episodes, seed, batch_size, horizon)[0]


def evaluate_candidates(world: WorldConfig, bank: CandidateBank, gamma: float, episodes: int = 4096,
                        seed: int = 0, batch_size: int = 4096, horizon: int | None = None,
                        max_user_copies: int = 1 << 24) -> list[Evaluation]:
    """:func:`evaluate` of every candidate of ``bank`` on the same episodes: result ``c`` equals
    ``evaluate(world, candidate_c, gamma, episodes, seed, batch_size, horizon)`` to the bit.

    Each chunk of ``B`` episodes runs as one core of ``C x B`` copies, copy ``c B + b`` in the start state
    and on the random stream of episode ``b`` (common random numbers), so every slot of all ``C``
    candidates is one compiled pass instead of ``C``. ``max_user_copies`` caps copies x (users + 8) of one
    core (about 10 bytes each: 160 MiB at the default); past it the candidates run in groups.
    """
    return _evaluate(world, bank, max_user_copies, gamma, episodes, seed, batch_size, horizon)


def _evaluate(world: WorldConfig, policy, max_user_copies: int | None, gamma: float, episodes: int, seed: int,
              batch_size: int, horizon: int | None) -> list[Evaluation]:
    """One policy (``max_user_copies`` None) or a :class:`CandidateBank`, chunk by chunk."""
    check_int("episodes", episodes, 1)
    check_int("batch_size", batch_size, 1)
    T = horizon or horizon_for(gamma)
    if world.horizon is not None:  # a finite mission: nothing after its end counts
        T = min(T, world.horizon)
    names = [policy.name] if max_user_copies is None else list(policy.names)
    C = len(names)
    returns = np.empty((C, episodes))
    hits = np.empty((C, episodes))
    done = 0
    chunk_seed = np.random.SeedSequence(seed)
    while done < episodes:
        B = min(batch_size, episodes - done)
        core = BatchedCore(world, B, np.random.default_rng(chunk_seed.spawn(1)[0]))
        if max_user_copies is None:
            returns[0, done:done + B], hits[0, done:done + B] = _run_chunk(world, core, policy, gamma, T)
        else:
            group = max(1, min(C, max_user_copies // (B * (world.n_users + 8))))
            for c0 in range(0, C, group):
                cs = np.arange(c0, min(C, c0 + group))
                ret, hit = _run_chunk(world, replicated_core(core, cs.size), policy.subset(cs), gamma, T)
                returns[cs, done:done + B] = ret.reshape(cs.size, B)
                hits[cs, done:done + B] = hit.reshape(cs.size, B)
        done += B
    out = []
    for c, name in enumerate(names):
        out.append(Evaluation.of_returns(name, returns[c], float(hits[c].mean()), T))
    return out


def _run_chunk(world: WorldConfig, core: BatchedCore, policy: BatchedPolicy, gamma: float, T: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """``T`` slots of every copy from the core's start state: discounted returns and hit rates ``[B]``."""
    policy.reset(core)
    ret = np.zeros(core.batch_size)
    served = np.zeros(core.batch_size)
    discount = 1.0
    for _ in range(T):
        r = core.step(policy.act(core)).uav_reward.sum(axis=1)
        ret += discount * r
        served += r
        discount *= gamma
    return ret, served / (world.reward * T * world.n_uavs)


def replicated_core(core: BatchedCore, copies: int) -> BatchedCore:
    """A core of ``copies x B`` copies; copy ``c B + b`` is in the state of ``core``'s copy ``b``, random
    stream included (so it sees the same user trajectory whatever the UAVs do). ``core`` is not changed.

    Every per-copy array of the core (an ndarray attribute whose first axis is the batch) is tiled, so the
    copy holds whatever state the core keeps.
    """
    check_int("copies", copies, 1)
    B = core.batch_size
    big = BatchedCore(core.world, B * copies, np.random.default_rng(0))
    for name, value in vars(core).items():
        target = getattr(big, name, None)
        if (isinstance(value, np.ndarray) and value.ndim >= 1 and value.shape[0] == B
                and isinstance(target, np.ndarray) and target.shape == (B * copies,) + value.shape[1:]):
            target[...] = np.tile(value, (copies,) + (1,) * (value.ndim - 1))
    if not np.array_equal(big.stream[:B], core.stream):
        raise RuntimeError("replicated_core: the core keeps its random streams elsewhere than `stream`")
    return big


def paired_ratio(a: Evaluation, b: Evaluation) -> tuple[float, float]:
    """``mean(a) / mean(b)`` and its 95% CI half-width on paired samples (same seed: delta method)."""
    r = a.mean_return / b.mean_return
    d = a.returns - r * b.returns
    return float(r), float(1.96 * d.std(ddof=1) / np.sqrt(len(d)) / b.mean_return)


def paired_diff(a: Evaluation, b: Evaluation) -> tuple[float, float]:
    """``mean(a - b)`` and its 95% CI half-width on paired samples."""
    d = a.returns - b.returns
    return float(d.mean()), float(1.96 * d.std(ddof=1) / np.sqrt(len(d)))
