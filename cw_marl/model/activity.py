"""Users' activity: independent two-state Markov chains and the belief operators of Section 2.1.

User ``j`` is idle (0) or active (1). ``P(0 -> 1) = p_j`` and ``P(1 -> 1) = q_j`` (Fig. 1). The model
assumes positive correlation, ``q_j > p_j``, so ``lambda_j = q_j - p_j`` lies in ``(0, 1]``; a belief
``b`` (the probability that a user is active) then moves monotonically toward ``b_H`` under ``T``.

All operators are vectorised: ``b``, ``k``, ``p`` and ``q`` broadcast against each other.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cw_marl.model.validation import ConfigError, check_probability_vector

ArrayLike = float | Sequence[float] | np.ndarray


def correlation(p: ArrayLike, q: ArrayLike) -> np.ndarray:
    """``lambda = q - p``, the factor by which a belief's distance to ``b_H`` shrinks each slot."""
    return np.asarray(q, dtype=np.float64) - np.asarray(p, dtype=np.float64)


def stationary_belief(p: ArrayLike, q: ArrayLike) -> np.ndarray:
    """``b_H = p / (1 - (q - p))``, eq. (5): the stationary active probability (``T^inf``)."""
    p = np.asarray(p, dtype=np.float64)
    return p / (1.0 - correlation(p, q))


def forward(b: ArrayLike, p: ArrayLike, q: ArrayLike, k: ArrayLike = 1) -> np.ndarray:
    """``T^k(b) = (q - p)^k (b - b_H) + b_H``, eqs. (2)-(3): the belief ``k`` slots later.

    ``k = 1`` is eq. (2), ``T(b) = p + (q - p) b``. ``k`` may be an integer array (``k >= 0``).
    """
    b = np.asarray(b, dtype=np.float64)
    b_h = stationary_belief(p, q)
    return correlation(p, q) ** np.asarray(k) * (b - b_h) + b_h


def backward(b: ArrayLike, p: ArrayLike, q: ArrayLike, k: ArrayLike = 1) -> np.ndarray:
    """``T^-k(b)``, eq. (4): the belief ``k`` slots earlier that evolves into ``b``.

    ``T^-k(b) = b / lam^k - (1 - lam^k) / (1 - lam) * p / lam^k``; the inverse of :func:`forward`.
    """
    b = np.asarray(b, dtype=np.float64)
    p = np.asarray(p, dtype=np.float64)
    lam_k = correlation(p, q) ** np.asarray(k)
    return b / lam_k - (1.0 - lam_k) / (1.0 - correlation(p, q)) * p / lam_k


def lowest_belief(p: ArrayLike, q: ArrayLike, travel_slots: ArrayLike) -> np.ndarray:
    """``b_L = T^n(0)`` (Lemma 2): the belief about an idle user just left, on arrival ``n`` slots later."""
    return forward(0.0, p, q, travel_slots)


@dataclass(frozen=True)
class Activity:
    """Per-user chain parameters ``p`` and ``q`` (arrays of length ``n_users``)."""

    p: np.ndarray
    q: np.ndarray

    @classmethod
    def from_values(cls, p: ArrayLike, q: ArrayLike, n_users: int) -> Activity:
        """Validate ``p`` and ``q`` (floats or per-user sequences) and broadcast them to ``n_users``."""
        p_arr = check_probability_vector("p", p, n_users)
        q_arr = check_probability_vector("q", q, n_users)
        for j in range(n_users):
            if not q_arr[j] > p_arr[j]:
                raise ConfigError(
                    f"q must be greater than p for every user (the model assumes positive correlation, "
                    f"q > p); user {j} has p={p_arr[j]:g}, q={q_arr[j]:g}"
                )
            if p_arr[j] == 0.0 and q_arr[j] == 1.0:
                raise ConfigError(
                    f"p=0 with q=1 freezes user {j} in its first state (q - p must be < 1); "
                    "choose p in (0, 1] or q in [0, 1)"
                )
        p_arr.setflags(write=False)
        q_arr.setflags(write=False)
        return cls(p_arr, q_arr)

    @property
    def n_users(self) -> int:
        return int(self.p.shape[0])

    @property
    def b_H(self) -> np.ndarray:  # noqa: N802 - the paper's name
        return stationary_belief(self.p, self.q)

    @property
    def correlation(self) -> np.ndarray:
        return correlation(self.p, self.q)

    def forward(self, b: ArrayLike, k: ArrayLike = 1, user: ArrayLike | None = None) -> np.ndarray:
        """``T^k(b)`` with the parameters of ``user`` (all users, broadcast on the last axis, if None)."""
        p, q = (self.p, self.q) if user is None else (self.p[user], self.q[user])
        return forward(b, p, q, k)

    def backward(self, b: ArrayLike, k: ArrayLike = 1, user: ArrayLike | None = None) -> np.ndarray:
        """``T^-k(b)`` (eq. 4) with the parameters of ``user``."""
        p, q = (self.p, self.q) if user is None else (self.p[user], self.q[user])
        return backward(b, p, q, k)

    def b_L(self, travel_slots: ArrayLike, user: ArrayLike | None = None) -> np.ndarray:  # noqa: N802
        """``b_L = T^n(0)`` (Lemma 2) for the given travel slots."""
        return self.forward(0.0, travel_slots, user)
