"""Benchmarks behind ``cw-marl bench ...``: throughput of the adapters and the core on this machine."""

from __future__ import annotations

import time

import numpy as np

from cw_marl.core import BatchedCore
from cw_marl.envs.pettingzoo_env import ChaseOrWaitEnv
from cw_marl.model.config import make_world


def best_of(repeats: int, run) -> tuple[float, float]:
    """Best and median rate over ``repeats`` timed runs (the VM's neighbours add noise; best is the capacity)."""
    rates = sorted(run() for _ in range(repeats))
    return rates[-1], rates[len(rates) // 2]


def bench_pettingzoo(n_users: int = 8, slots: int = 20_000, seed: int = 0) -> float:
    """Slots/s of the PettingZoo env (ring, one UAV) under a policy that acts every slot.

    The policy cycles through the legal actions the observation's mask allows (stay, neighbours), so the
    UAV keeps flying and observing; users are passive and may be omitted from the action dict.
    """
    env = ChaseOrWaitEnv(topology="ring", n_users=n_users, max_slots=slots + 1)
    obs, _ = env.reset(seed=seed)
    for i in range(200):  # warm-up (numba kernels compiled or loaded from cache)
        legal = np.flatnonzero(obs["uav_0"]["action_mask"])
        obs, *_ = env.step({"uav_0": int(legal[i % legal.size])})
    obs, _ = env.reset(seed=seed)
    t0 = time.perf_counter()
    for i in range(slots):
        legal = np.flatnonzero(obs["uav_0"]["action_mask"])
        obs, *_ = env.step({"uav_0": int(legal[i % legal.size])})
    return slots / (time.perf_counter() - t0)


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
