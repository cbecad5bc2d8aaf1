"""The fully observed MDP: the UAV sees every user's state. Its optimum bounds every policy of the POMDP.

State ``(z, x)``: the hovered user ``z`` and the activity vector ``x`` in {0, 1}^N (``2^N`` entries, user 0
the most significant bit). Decision level as in the belief MDP (eqs. 9, 11-12, 14-15 with ``x`` known):

    Q_S(z, x) = R x_z + gamma E[V(z, x') | x],           x' ~ prod_i P_i(x_i, .)
    Q_j(z, x) = gamma^n E[V(j, x^(n)) | x],              x^(n) ~ prod_i P_i^n(x_i, .), n = travel[z, j]

``P_i^n = Pi_i + rho_i^n (I - Pi_i)`` (eq. 3 per row). The expectation over the ``2^N`` next vectors is a
product kernel, applied one user axis at a time (``N`` passes of a 2x2 matrix): no ``4^N`` matrix.

Value iteration starts from 0, so iterates increase toward ``V*``; after the last sweep ``V* <= V_T +
gamma / (1 - gamma) ||V_T - V_{T-1}||`` (contraction), and that is the reported bound (valid whenever the
iteration stops).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cw_marl.model.config import WorldConfig

#: the largest number of users whose fully observed MDP this module accepts (N 2^N states)
MAX_FULL_USERS = 16


@dataclass(frozen=True)
class FullyObservedBound:
    value: float
    """Upper bound on the fully observed optimum from the standard start (hence on the POMDP's)."""
    iterate: float
    """``V_T`` at the start (a lower estimate of the same optimum)."""
    sweeps: int
    seconds: float


def _kernels(p: np.ndarray, q: np.ndarray, s: int) -> np.ndarray:
    """``[N, 2, 2]``: each user's ``s``-step transition matrix ``P^s`` (rows: from 0, from 1)."""
    rho = q - p
    b_h = p / (1.0 - rho)
    pi = np.stack([1.0 - b_h, b_h], axis=-1)[:, None, :]  # both rows (1 - b_H, b_H)
    eye = np.eye(2)[None]
    return pi + (rho ** s)[:, None, None] * (eye - pi)


def apply_product_kernel(V: np.ndarray, kernels: np.ndarray) -> np.ndarray:
    """``E[V(., x') | x]`` for ``V [Z, 2^N]`` under independent per-user kernels ``[N, 2, 2]``."""
    Z, S = V.shape
    N = kernels.shape[0]
    out = V
    for i in range(N):
        w = out.reshape(Z, 2 ** i, 2, 2 ** (N - 1 - i))
        P = kernels[i]
        out = np.stack([P[0, 0] * w[:, :, 0] + P[0, 1] * w[:, :, 1],
                        P[1, 0] * w[:, :, 0] + P[1, 1] * w[:, :, 1]], axis=2).reshape(Z, S)
    return out


def fully_observed_bound(world: WorldConfig, gamma: float, tolerance: float = 1e-7, max_sweeps: int = 100_000,
                         progress: bool = False) -> FullyObservedBound:
    """Value iteration on the fully observed MDP of a one-UAV world with at most :data:`MAX_FULL_USERS`
    users; stops once the slack ``gamma / (1 - gamma) ||V_T - V_{T-1}||`` is below ``tolerance``."""
    if world.n_uavs != 1:
        raise ValueError(f"n_uavs must be 1 for the fully observed bound (got {world.n_uavs})")
    N = world.n_users
    if N > MAX_FULL_USERS:
        raise ValueError(f"n_users={N} is too large for the fully observed MDP (at most {MAX_FULL_USERS}: "
                         f"N 2^N states)")
    t0 = time.perf_counter()
    act = world.activity
    R = float(world.reward)
    travel = world.topology.travel
    S = 2 ** N
    bits = ((np.arange(S)[None, :] >> (N - 1 - np.arange(N))[:, None]) & 1).astype(np.float64)  # [N, S]
    stay_reward = R * bits  # R x_z for z = row
    slots = sorted({int(n) for n in travel[travel > 0]})
    kernels = {s: _kernels(act.p, act.q, s) for s in sorted({1, *slots})}
    moves = [(z, j, int(travel[z, j])) for z in range(N) for j in np.flatnonzero(travel[z] > 0)]
    V = np.zeros((N, S))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(desc="fully observed MDP", unit="sweep", leave=False, disable=None)
    factor = gamma / (1.0 - gamma)
    slack = np.inf
    sweeps = 0
    while sweeps < max_sweeps:
        expect = {s: apply_product_kernel(V, k) for s, k in kernels.items()}
        new = stay_reward + gamma * expect[1]
        for z, j, n in moves:
            np.maximum(new[z], gamma ** n * expect[n][j], out=new[z])
        delta = float(np.max(np.abs(new - V)))
        V = new
        sweeps += 1
        slack = factor * delta
        if bar is not None:
            bar.set_postfix(slack=f"{slack:.1e}")
            bar.update()
        if slack < tolerance:
            break
    if bar is not None:
        bar.close()
    b_h = act.b_H
    start = world.start_positions()[0]
    pi = np.prod(np.where(bits == 1, b_h[:, None], 1.0 - b_h[:, None]), axis=0)  # x ~ prod b_H (eq. 5)
    iterate = float(pi @ V[start])
    return FullyObservedBound(iterate + slack, iterate, sweeps, time.perf_counter() - t0)
