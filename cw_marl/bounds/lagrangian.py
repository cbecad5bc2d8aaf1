"""The Lagrangian (Whittle) relaxation of "one UAV's time is shared by the users", with travel.

For a price ``lam >= 0`` on a slot of UAV time (docs/theory.md, "Upper bounds", for the proofs)::

    V*  <=  B(lam) = M lam / (1 - gamma) + sum_j W_j(lam)

``W_j`` is user ``j``'s value in its own relaxed problem (:mod:`cw_marl.bounds.arm`), started as the
standard start has it: hovered with ``x ~ b_H`` (eq. 5) if a UAV starts over ``j``, else unobserved with
belief ``b_H`` and first reachable after ``tau_j`` slots (the shortest travel from a start position).
``B`` is convex in ``lam`` (a sum of suprema of affine functions of ``lam``); every ``lam`` gives a valid
bound, so the reported bound is the smallest ``B`` found by a grid-and-zoom search over ``[0, R]``.

Two relaxations, both valid for every policy of the POMDP:

- ``whittle``: the classic one. Each *hovered* slot (a stay or a departure slot, where the UAV observes its
  user) is charged, any return time ``k >= 1`` is allowed, and the start is ignored (``tau_j = 0``).
- ``whittle_travel``: the resource is UAV time including flight. A stay slot is charged 1; a move over an
  edge ``(i, j)`` has ``n_ij >= max(n_min(i), n_min(j))`` dead slots (the departure slot and the flight,
  nothing observed after the departure and nothing collected), of which the first ``n_min(i)`` are charged
  with weight ``theta`` to the departure from ``i`` and the last ``n_min(j)`` with weight ``1 - theta`` to
  the arrival at ``j`` (``n_min(j)``: the cheapest edge at ``j``). With one UAV a user left at slot ``d`` is
  not seen again before ``d + 2 n_min(j)`` (out and back over edges at ``j``); with several, another UAV may
  come at once (``gap = 1``). The bound is minimised over ``theta`` in a small grid too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cw_marl.bounds.arm import solve_arms
from cw_marl.bounds.graph import cheapest_edge, distance_from
from cw_marl.model.config import WorldConfig

THETAS = (0.0, 0.25, 0.5, 0.75, 1.0)


@dataclass(frozen=True)
class LagrangianBound:
    """The smallest ``B(lam, theta)`` found, its arguments and the per-user values ``W_j`` there."""

    name: str
    value: float
    lam: float
    theta: float
    user_values: np.ndarray
    evaluations: int


def _arm_terms(world: WorldConfig, gamma: float, travel: bool, theta: np.ndarray):
    """Per-user ``dep, arr [T, N]`` (one row per ``theta [T]``), ``gap, tau [N]`` and the start flags."""
    N, M = world.n_users, world.n_uavs
    starts = world.start_positions()
    started = np.zeros(N, dtype=bool)
    started[starts] = True
    if not travel:
        dep = np.ones((theta.size, N))  # the departure slot itself is a hovered slot
        return dep, np.zeros_like(dep), np.ones(N), np.zeros(N), started
    n_min = cheapest_edge(world.topology).astype(np.float64)
    weight_after = (1.0 - gamma ** n_min) / (1.0 - gamma)  # sum_{i < n} gamma^i
    weight_before = (gamma ** -n_min - 1.0) / (1.0 - gamma)  # sum_{i=1..n} gamma^-i
    th = theta[:, None]
    dep = th * weight_after
    arr = (1.0 - th) * weight_before
    gap = 2.0 * n_min if M == 1 else np.ones(N)
    tau = distance_from(world.topology, starts)
    return dep, arr, gap, tau, started


def dual_values(world: WorldConfig, gamma: float, lam: np.ndarray, theta: np.ndarray, travel: bool = True
                ) -> tuple[np.ndarray, np.ndarray]:
    """``B(lam, theta)`` for a grid ``lam [L]`` x ``theta [T]``: returns ``B [T, L]`` and ``W [T, L, N]``.

    Users with the same ``(p, q, dep, arr, gap)`` share one arm solve."""
    act = world.activity
    R = float(world.reward)
    lam = np.asarray(lam, dtype=np.float64)
    theta = np.asarray(theta, dtype=np.float64)
    dep, arr, gap, tau, started = _arm_terms(world, gamma, travel, theta.reshape(-1))
    # one arm type per distinct (p, q, theta-row of charges, gap)
    keys = np.stack([np.broadcast_to(act.p, dep.shape), np.broadcast_to(act.q, dep.shape), dep, arr,
                     np.broadcast_to(gap, dep.shape)], axis=-1).reshape(-1, 5)
    types, inverse = np.unique(keys, axis=0, return_inverse=True)
    tp = types[:, None, :]  # [U, 1, 5] against lam [L]
    sol = solve_arms(tp[..., 0], tp[..., 1], R, gamma, lam[None, :], tp[..., 2], tp[..., 3], tp[..., 4])
    H = sol.H[inverse.reshape(-1)].reshape(theta.size, world.n_users, lam.size, 2)  # [T, N, L, 2]
    H = np.moveaxis(H, 1, 2)  # [T, L, N, 2]
    b_h = act.b_H
    arrival = (1.0 - b_h) * H[..., 0] + b_h * H[..., 1]  # x ~ b_H on arrival or at the start
    first_visit = gamma ** tau * np.maximum(0.0, -lam[None, :, None] * arr[:, None, :] + arrival)
    W = np.where(started, arrival, first_visit)
    B = world.n_uavs * lam[None, :] / (1.0 - gamma) + W.sum(axis=-1)
    return B, W


def lagrangian_bound(world: WorldConfig, gamma: float, travel: bool = True, grid: int = 33, rounds: int = 4,
                     thetas: tuple[float, ...] = THETAS) -> LagrangianBound:
    """Minimise ``B(lam, theta)`` over ``lam`` in ``[0, R]`` (grid, then ``rounds`` zooms around the best
    point of each ``theta``) and over ``theta`` in ``thetas`` (``whittle`` ignores ``theta``)."""
    R = float(world.reward)
    th = np.asarray(thetas if travel else (1.0,), dtype=np.float64)
    lo = np.zeros(th.size)
    hi = np.full(th.size, R)
    best_B = np.full(th.size, np.inf)
    best_lam = np.zeros(th.size)
    best_W = np.zeros((th.size, world.n_users))
    evaluations = 0
    for _ in range(rounds + 1):
        lam = np.linspace(lo, hi, grid, axis=-1)  # [T, G]
        # one call per theta keeps the shapes simple; the arms inside are vectorised over lam
        for t in range(th.size):
            B, W = dual_values(world, gamma, lam[t], th[t:t + 1], travel)
            evaluations += lam.shape[1]
            i = int(np.argmin(B[0]))
            if B[0, i] < best_B[t]:
                best_B[t], best_lam[t], best_W[t] = B[0, i], lam[t, i], W[0, i]
            step = (hi[t] - lo[t]) / (grid - 1)
            lo[t] = max(0.0, best_lam[t] - step)
            hi[t] = min(R, best_lam[t] + step)
    t = int(np.argmin(best_B))
    return LagrangianBound("whittle_travel" if travel else "whittle", float(best_B[t]), float(best_lam[t]),
                           float(th[t]), best_W[t].copy(), evaluations)
