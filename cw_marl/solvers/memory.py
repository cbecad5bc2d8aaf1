"""The one home of the memory index: per-user memory digits laid out as one flat number.

Both the belief MDP (:mod:`cw_marl.solvers.belief_mdp`, ``2K - 1`` digits per user: ``(u, k < K)`` and
one "stationary" digit) and the Q-table of Algorithm 1 (:mod:`cw_marl.learners.tabular`, ``2K`` digits
per user: ``(u, min(k, K))``, Section 5.1) index a UAV's memory the same way: the digits of the users
other than the covered one ``z``, in increasing user order, most significant first. This module holds
that layout (strides, the flat index, the state counts); the digit *meaning* stays with each table.
"""

from __future__ import annotations

import numpy as np


def belief_digits(K: int) -> int:
    """Digits per user of the capped belief MDP: ``(u, k)`` for ``1 <= k <= K - 1`` and "stationary"."""
    return 2 * int(K) - 1


def table_digits_per_user(K: int) -> int:
    """Digits per user of the Q-table: ``(u, k)`` for ``1 <= k <= K`` (Section 5.1)."""
    return 2 * int(K)


def memory_strides(n_users: int, digits: int) -> np.ndarray:
    """``[N - 1]`` int64 strides of the other users' digits, most significant first."""
    return int(digits) ** np.arange(n_users - 2, -1, -1, dtype=np.int64)


def others(n_users: int) -> np.ndarray:
    """``[N, N - 1]``: row ``z`` lists the users other than ``z`` in axis order."""
    return np.array([[i for i in range(n_users) if i != z] for z in range(n_users)], dtype=np.int64)


def memory_index(position: np.ndarray, digits: np.ndarray, n_digits: int) -> np.ndarray:
    """Flat memory index in each UAV's frame: ``position [...]`` (the covered user ``z``), per-user
    ``digits [..., N]`` (the entry of ``z`` ignored), ``n_digits`` per user."""
    position = np.asarray(position, dtype=np.int64)
    digits = np.asarray(digits, dtype=np.int64)
    N = digits.shape[-1]
    stride = memory_strides(N, n_digits)
    out = np.zeros(position.shape, dtype=np.int64)
    for z in range(N):
        sel = position == z
        if sel.any():
            out[sel] = (digits[sel][:, others(N)[z]] * stride).sum(axis=-1)
    return out


def memory_count(n_users: int, digits: int) -> int:
    """Number of memory indices, ``digits^(N - 1)`` (a Python int: no overflow)."""
    return int(digits) ** (int(n_users) - 1)


def belief_state_count(n_users: int, K: int) -> int:
    """States ``(z, x, m)`` of the capped belief MDP: ``N * 2 * (2K - 1)^(N - 1)`` (a Python int)."""
    return int(n_users) * 2 * memory_count(n_users, belief_digits(K))
