"""The belief MDP of one UAV on a small graph, with each user's memory capped at ``K`` slots.

State ``(z, x, m)``: the covered user ``z``, its state ``x`` and, for every other user ``i``, a memory digit
``m_i`` encoding the last observed state ``u_i`` and the slots since ``k_i`` (Section 5.1's refined state):

- ``m = 2 (k - 1) + u`` for ``1 <= k <= K - 1``;
- ``m = 2K - 2`` ("stationary") for ``k >= K`` and for users never observed: the belief is taken as ``b_H``.

The belief about user ``i`` with digit ``(u, k)`` is ``T_i^k(u)`` (eq. 3). Capping replaces ``T^k(u)`` by
``b_H`` for ``k >= K``, an error of at most ``|q_i - p_i|^K`` in belief (the reported ``cap_error``).
Digits are laid out over the users other than ``z`` in increasing user order, most significant first, so
a flat memory index grows with every user's ``k``: staying (all ``k + 1``) never decreases it.

Actions (eq. 12, decision level): stay (reward ``R x``, discount ``gamma``) or fly to a neighbour over
``n`` slots (reward 0, discount ``gamma^n``; the target is observed on arrival, the user left is
remembered as ``(x, n)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cw_marl.model.config import WorldConfig
from cw_marl.model.validation import ConfigError, check_int
from cw_marl.solvers.memory import belief_digits, belief_state_count, memory_count, memory_strides, others

#: The exact solver refuses graphs with more users than this (state space (2K-1)^(N-1) grows too fast).
MAX_EXACT_USERS = 8


def digit_of(u: np.ndarray, k: np.ndarray, K: int) -> np.ndarray:
    """Memory digit of ``(u, k)`` (``u = -1`` or ``k = -1``: never observed -> stationary)."""
    u = np.asarray(u)
    k = np.asarray(k)
    stationary = 2 * K - 2
    valid = (u >= 0) & (k >= 1) & (k < K)
    return np.where(valid, 2 * (np.maximum(k, 1) - 1) + np.maximum(u, 0), stationary)


def cap_error(world: WorldConfig, K: int) -> float:
    """``max_j |q_j - p_j|^K``: the largest belief error the cap makes."""
    return float(np.max(world.activity.correlation) ** K)


def memory_cap_for(world: WorldConfig, tolerance: float) -> int:
    """Smallest ``K`` (> every travel time) with ``cap_error <= tolerance``."""
    lam = float(np.max(world.activity.correlation))
    n_max = int(world.topology.travel.max())
    k_tol = 1 if lam <= 0 else math.ceil(math.log(tolerance) / math.log(lam))
    return max(k_tol, n_max + 1, 2)


def state_bytes(n_users: int, K: int) -> int:
    """Estimated peak memory of value iteration: V (float64), policy (int8) and the digit table."""
    s_mem = memory_count(n_users, belief_digits(K))
    return n_users * 2 * s_mem * (8 + 1) + s_mem * (n_users - 1) * 2


@dataclass
class BeliefStateSpace:
    """Index tables of the capped belief MDP (built once per world and ``K``)."""

    world: WorldConfig
    K: int

    def __post_init__(self) -> None:
        w = self.world
        N = w.n_users
        self.K = K = int(self.K)
        self.D = D = belief_digits(K)
        self.stationary = D - 1
        self.n_axes = N - 1
        self.s_mem = memory_count(N, D)
        self.n_max = int(w.topology.travel.max())
        # others[z]: the users != z, in axis order; frame_stride[z, i]: stride of user i's digit in z's frame
        self.others = others(N)
        axis_stride = memory_strides(N, D)
        self.axis_stride = axis_stride
        self.frame_stride = np.zeros((N, N), dtype=np.int64)
        for z in range(N):
            self.frame_stride[z, self.others[z]] = axis_stride
        # digits[flat, a]: the digit on axis a of memory index flat
        flat = np.arange(self.s_mem, dtype=np.int64)
        self.digits = np.stack([(flat // s) % D for s in axis_stride], axis=1).astype(np.int16)
        # succ[s, d]: digit after s more slots unobserved
        d = np.arange(D)
        k = d // 2 + 1
        u = d % 2
        self.succ = np.empty((self.n_max + 1, D), dtype=np.int64)
        for s in range(self.n_max + 1):
            self.succ[s] = np.where((d == self.stationary) | (k + s >= K), self.stationary, 2 * (k + s - 1) + u)
        # prob_active[i, d, s]: belief that user i is active s slots after a state with digit d
        act = w.activity
        beliefs = np.empty((N, D, self.n_max + 1))
        for s in range(self.n_max + 1):
            kk = np.where(d == self.stationary, 0, k + s)
            beliefs[:, :, s] = act.forward(u[None, :].astype(float), kk[None, :], user=np.arange(N)[:, None])
            beliefs[:, self.stationary, s] = act.b_H
        self.prob_active = beliefs
        # arrival digit of the user just left, remembered as (x, n)
        self.arrival_digit = np.empty((2, self.n_max + 1), dtype=np.int64)
        for s in range(self.n_max + 1):
            for x in (0, 1):
                self.arrival_digit[x, s] = self.stationary if (s >= K or s == 0) else 2 * (s - 1) + x
        # neighbours as a padded table (action index 1 + a flies to neighbours[z, a]; a < degree[z])
        topo = w.topology
        self.degree = (topo.travel > 0).sum(axis=1).astype(np.int64)
        self.neighbours = np.ascontiguousarray(topo.action_targets[:, 1:], dtype=np.int64)
        self.travel = np.ascontiguousarray(topo.travel)

    @property
    def n_states(self) -> int:
        return self.world.n_users * 2 * self.s_mem

    def memory_index(self, z: int, memory_digits: np.ndarray) -> np.ndarray:
        """Flat memory index in ``z``'s frame from per-user digits ``[..., N]`` (the entry of ``z`` ignored)."""
        memory_digits = np.asarray(memory_digits, dtype=np.int64)
        return (memory_digits[..., self.others[z]] * self.axis_stride).sum(axis=-1)

    def start_index(self) -> tuple[int, int]:
        """(position, memory index) of the standard start: UAV over user 0, every other user stationary."""
        return 0, int(self.stationary * self.axis_stride.sum())


def check_solvable(world: WorldConfig, K: int, memory_limit_bytes: float) -> None:
    """Refuse, before allocating anything, a world the exact solver cannot hold."""
    if world.n_uavs != 1:
        raise ConfigError(f"n_uavs must be 1 for the exact solver (got {world.n_uavs}): the belief MDP is for "
                         "one UAV")
    if world.n_users > MAX_EXACT_USERS:
        raise ConfigError(f"n_users={world.n_users} is too large for exact solution (at most {MAX_EXACT_USERS}); "
                         "use a learner: `cw-marl tabular` for small tables or the recurrent DQN (`cw-marl train`)")
    n_max = int(world.topology.travel.max())
    check_int("memory_cap", K, n_max + 1)
    need = state_bytes(world.n_users, K)
    if need > memory_limit_bytes:
        raise ConfigError(
            f"memory_cap K={K} on {world.n_users} users needs about {need / 2**30:.1f} GiB "
            f"({belief_state_count(world.n_users, K):,} states), over the limit of "
            f"{memory_limit_bytes / 2**30:.1f} GiB: lower --memory-cap or use a learner "
            "(`cw-marl tabular`, `cw-marl train`)")
