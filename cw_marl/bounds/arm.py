"""One user's relaxed problem (one arm of the Lagrangian relaxation), solved exactly and vectorised.

The arm sees its own user only: a two-state chain (``P(0->1) = p``, ``P(1->1) = q``, Fig. 1). In each slot
the UAV either hovers over the user (observing its state ``x``) or is away. Hovering, it may

- **stay**: collect ``R x`` (eq. 6) and pay the price ``lam`` for the slot of UAV time it uses; hover
  again next slot, where the state is ``x' ~ T(x)`` (eq. 2: ``T(0) = p``, ``T(1) = q``);
- **leave**: collect nothing, pay ``lam * dep`` (the discounted weight of the departure's own dead slots,
  charged from the departure slot on), and come back ``k >= gap`` slots later (or never), paying
  ``lam * arr`` for the dead slots just before the arrival (``arr`` is their weight relative to the arrival
  slot) and finding ``x ~ T^k(x_left)`` (eq. 3).

Values at a hovering slot, for ``x`` in {0, 1} (the Bellman equation of the arm)::

    H(x) = max( R x - lam + gamma [(1 - T(x)) H(0) + T(x) H(1)],
                -lam dep + max(0, sup_{k >= gap} gamma^k [-lam arr + (1 - T^k(x)) H(0) + T^k(x) H(1)]) )

The away phase is deterministic (nothing is observed), so a leave is an open-loop choice of the return time
``k``: no memory cap and no truncation. With ``rho = q - p`` and ``D = H(1) - H(0)`` the return value is
``f(k) = gamma^k (A + B rho^k)``, ``A = -lam arr + H(0) + b_H D``, ``B = (x - b_H) D``; ``f'(k) = gamma^k
(A ln gamma + B ln(gamma rho) rho^k)`` changes sign at most once, so the supremum over integers ``k >=
gap`` is attained at ``gap``, at the floor or ceiling of the stationary point, or at infinity (value 0).

:func:`solve_arms` runs policy iteration (exact 2x2 evaluations) and returns values inflated by the final
Bellman residual over ``1 - gamma``: the returned ``H`` is at least the arm's true optimal value (the
Bellman operator is a ``gamma``-contraction), which is what an upper bound needs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: return times beyond this are treated as "never" (gamma^k underflows long before)
K_MAX = 1e7


@dataclass(frozen=True)
class ArmSolution:
    """``H [..., 2]``: upper bounds on the arm's optimal values at a hovering slot with ``x = 0, 1``;
    ``leave_k [..., 2]``: the return time of the optimal leave (``inf``: never; ``nan``: stay is optimal);
    ``residual``: the largest Bellman residual before inflation; ``iterations`` of policy iteration."""

    H: np.ndarray
    leave_k: np.ndarray
    residual: float
    iterations: int


def return_value(H: np.ndarray, x: int, p: np.ndarray, q: np.ndarray, gamma: float, lam: np.ndarray,
                 arr: np.ndarray, gap: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``sup_{k >= gap} f(k)`` and its maximiser for leaving a user last seen in state ``x``, where
    ``f(k) = gamma^k [-lam arr + (1 - T^k(x)) H0 + T^k(x) H1]`` (``T^k``: eq. 3). Candidates: ``gap``, the
    floor and ceiling of the stationary point of ``f`` (it has at most one); the value is not floored at 0
    here (the caller compares with "never come back")."""
    rho = q - p
    b_h = p / (1.0 - rho)
    D = H[..., 1] - H[..., 0]
    A = -lam * arr + H[..., 0] + b_h * D
    B = (x - b_h) * D
    gapf = gap.astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        r = -A * np.log(gamma) / (B * np.log(gamma * rho))
        ok = np.isfinite(r) & (r > 0)
        k_star = np.where(ok, np.log(np.where(ok, r, 1.0)) / np.log(rho), gapf)
    k_star = np.clip(k_star, gapf, K_MAX)
    cand = np.stack([gapf, np.floor(k_star), np.ceil(k_star)], axis=-1)
    cand = np.maximum(cand, gapf[..., None])
    vals = gamma ** cand * (A[..., None] + B[..., None] * rho[..., None] ** cand)
    i = vals.argmax(axis=-1)[..., None]
    return np.take_along_axis(vals, i, -1)[..., 0], np.take_along_axis(cand, i, -1)[..., 0]


def _backup(H, p, q, R, gamma, lam, dep, arr, gap):
    """Stay and best-leave values ``[..., 2]`` each, and the leave's return times."""
    T = np.stack([p, q], axis=-1)
    reward = np.stack([np.zeros_like(p), np.broadcast_to(R, p.shape)], axis=-1)
    stay = reward - lam[..., None] + gamma * ((1.0 - T) * H[..., :1] + T * H[..., 1:])
    leave = np.empty_like(stay)
    k = np.empty_like(stay)
    for x in (0, 1):
        v, kx = return_value(H, x, p, q, gamma, lam, arr, gap)
        never = v <= 0.0
        leave[..., x] = -lam * dep + np.where(never, 0.0, v)
        k[..., x] = np.where(never, np.inf, kx)
    return stay, leave, k


def solve_arms(p, q, R: float, gamma: float, lam, dep, arr, gap, max_iterations: int = 200) -> ArmSolution:
    """Solve every arm ``(p, q, lam, dep, arr, gap)`` (broadcast together) by policy iteration.

    ``dep``: discounted slot weight charged at a departure (``sum_{i < alpha} gamma^i`` for ``alpha``
    charged slots); ``arr``: weight of the slots charged before an arrival, relative to the arrival slot
    (``sum_{i=1}^{beta} gamma^-i``); ``gap``: the smallest return time after a departure (integer >= 1).
    """
    p, q, lam, dep, arr, gap = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64)
                                                     for a in (p, q, lam, dep, arr, gap)))
    T = np.stack([p, q], axis=-1)
    rho = (q - p)[..., None]
    b_h = (p / (1.0 - (q - p)))[..., None]
    reward = np.stack([np.zeros_like(p), np.full_like(p, R)], axis=-1)
    H = np.zeros(p.shape + (2,))
    stays = np.ones(p.shape + (2,), dtype=bool)
    k = np.full(p.shape + (2,), np.nan)
    iterations = 0
    while iterations < max_iterations:
        iterations += 1
        # evaluate the current policy: H = r + M H (2x2 per arm)
        xs = np.array([0.0, 1.0])
        with np.errstate(over="ignore", invalid="ignore"):
            finite = np.isfinite(k)
            kk = np.where(finite, k, 0.0)
            Tk = b_h + rho ** kk * (xs - b_h)  # T^k(x), eq. 3
            g_k = np.where(finite, gamma ** kk, 0.0)
        r = np.where(stays, reward - lam[..., None],
                     -lam[..., None] * dep[..., None] - lam[..., None] * arr[..., None] * g_k)
        m1 = np.where(stays, gamma * T, g_k * Tk)  # weight on H(1)
        m0 = np.where(stays, gamma * (1.0 - T), g_k * (1.0 - Tk))  # weight on H(0)
        # (I - M) H = r with rows x = 0, 1 and columns H0, H1
        a00, a01 = 1.0 - m0[..., 0], -m1[..., 0]
        a10, a11 = -m0[..., 1], 1.0 - m1[..., 1]
        det = a00 * a11 - a01 * a10
        H = np.stack([(r[..., 0] * a11 - a01 * r[..., 1]) / det, (a00 * r[..., 1] - a10 * r[..., 0]) / det], -1)
        stay_v, leave_v, leave_k = _backup(H, p, q, R, gamma, lam, dep, arr, gap)
        current = np.where(stays, stay_v, leave_v)
        # switch only on a strict improvement (policy iteration terminates)
        tol = 1e-12 * (1.0 + np.abs(current))
        new_stays = np.where(stays, stay_v >= leave_v - tol, stay_v > leave_v + tol)
        new_k = np.where(new_stays, np.nan, leave_k)
        same = (new_stays == stays) & ((new_stays) | (new_k == k) | (np.isinf(new_k) & np.isinf(k)))
        stays, k = new_stays, new_k
        if same.all():
            break
    stay_v, leave_v, leave_k = _backup(H, p, q, R, gamma, lam, dep, arr, gap)
    TH = np.maximum(stay_v, leave_v)
    residual = float(np.max(np.abs(TH - H))) if H.size else 0.0
    # ||H* - H|| <= ||TH - H|| / (1 - gamma): inflate so H >= H* everywhere
    H_up = TH + gamma * residual / (1.0 - gamma)
    return ArmSolution(H_up, np.where(stay_v >= leave_v, np.nan, leave_k), residual, iterations)
