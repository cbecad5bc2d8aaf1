"""Threshold rules (eqs. 41, 46-47): stay over an active user; from an idle one move once the target is due."""

from __future__ import annotations

import math

import numpy as np

from cw_marl.core import BatchedCore


class TwoUserThreshold:
    """Two users: from idle covered user ``c``, move once the other user was last seen ``k >= k_th[c]``
    slots ago. The count starts at the last sighting, not at arrival (``k = n`` on arrival after a move).

    A never-seen user counts as seen infinitely long ago (belief ``b_H``), so the rule moves from the
    standard start at once unless ``k_th[c]`` is ``None``/inf (always stay). A user last seen *active*
    has belief above ``b_H``: the rule moves then too (eq. 41 with ``b >= b_th``), unless never moving.
    """

    name = "threshold"

    def __init__(self, k_th: tuple | list):
        self.k_th = np.array([math.inf if k is None else float(k) for k in k_th])

    def reset(self, core: BatchedCore) -> None:
        if core.world.n_users != 2 or core.world.n_uavs != 1:
            raise ValueError("TwoUserThreshold drives one UAV between two users")

    def act(self, core: BatchedCore) -> np.ndarray:
        c = core.position[:, 0]
        other = 1 - c
        rows = np.arange(core.batch_size)
        k = core.k_since_seen[rows, 0, other].astype(np.float64)
        u = core.last_seen[rows, 0, other]
        age = np.where((k < 0) | (u == 1), np.inf, k)
        threshold = self.k_th[c]
        move = (core.covered[:, 0] == 0) & (age >= threshold) & np.isfinite(threshold)
        return np.where(move, other, c)[:, None]
