"""The paper's closed-form two-user solution (Sections 3-4, 4.5), for identical and non-identical users.

Notation: covered user ``c`` (``p_c, q_c``), uncovered user ``u`` (``p_u, q_u``, ``lam_u = q_u - p_u``),
travel slots ``n``. After the UAV leaves an idle user (Lemma 1: it never leaves an active one), the belief
about it ``k`` slots later is ``beta_u(k) = T_u^k(0) = b_H^u (1 - lam_u^k)`` (eq. 3), ``k >= n``.

A threshold policy moves from idle ``c`` once ``k >= kappa_c`` (eq. 47). Its values on arrival,
``A_c = V(c, 0, b_L)`` and ``B_c = V(c, 1, b_L)``, follow in closed form (derivation: ``docs/theory.md``):

- in the move region (eqs. 32-35): ``W_c(0, k) = gamma^n [A_u + beta_u(k + n) D_u]`` and
  ``W_c(1, k) = R/(1 - gamma q_c) + gamma^{n+1} (1 - q_c) [(A_u + b_H^u D_u)/(1 - gamma q_c)
  - b_H^u D_u lam_u^{k+1+n} / (1 - gamma q_c lam_u)]``, with ``D_u = B_u - A_u``;
- waiting ``m = kappa_c - n`` slots (eqs. 42-43): ``W_c(n) = S_m r + G^m W_c(kappa_c)``, ``G = gamma P_c``,
  ``S_m = sum_{i<m} G^i``, both in closed form from ``P_c^i = Pi_c + lam_c^i (I - Pi_c)``;
- never moving (eqs. 23-24): ``W_c = Pi_c r / (1 - gamma) + (I - Pi_c) r / (1 - gamma lam_c)``.

The four arrival values solve one 4x4 linear system. The belief threshold ``b_th`` solves
``V_S(0, b) = V_M(0, b)`` (eqs. 39, 44), linear in ``b``; ``k_th`` is the smallest ``k >= n`` with
``beta_u(k) >= b_th`` (eq. 46). The optimal thresholds are the fixed point ``kappa = k_th(b_th(kappa))``,
found by iterating from "always move" and from "always stay" (the paper's line search over ``j``), keeping
the better, and checked against its neighbours.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cw_marl.model.activity import Activity

INF = math.inf


@dataclass(frozen=True)
class TwoUserProblem:
    """Two users A (0) and B (1), ``n`` slots apart."""

    p: tuple[float, float]
    q: tuple[float, float]
    travel_slots: int
    gamma: float
    reward: float = 1.0

    @classmethod
    def make(cls, p, q, travel_slots: int, gamma: float, reward: float = 1.0) -> TwoUserProblem:
        act = Activity.from_values(p, q, 2)
        return cls((float(act.p[0]), float(act.p[1])), (float(act.q[0]), float(act.q[1])), int(travel_slots),
                   float(gamma), float(reward))

    def lam(self, c: int) -> float:
        return self.q[c] - self.p[c]

    def b_H(self, c: int) -> float:  # noqa: N802
        return self.p[c] / (1.0 - self.lam(c))

    def beta(self, u: int, k: float) -> float:
        """``T_u^k(0)``: belief about user ``u`` ``k`` slots after it was seen idle."""
        return self.b_H(u) * (1.0 - self.lam(u) ** k) if k != INF else self.b_H(u)

    def b_L(self, u: int) -> float:  # noqa: N802
        return self.beta(u, self.travel_slots)


# ----------------------------------------------------------------------------- building blocks
def _stay_sums(pr: TwoUserProblem, c: int, m: float) -> tuple[np.ndarray, np.ndarray]:
    """``S_m = sum_{i<m} G^i`` and ``G^m`` for ``G = gamma P_c`` (``m = inf``: ``S_inf`` and 0)."""
    g, lam, bh = pr.gamma, pr.lam(c), pr.b_H(c)
    Pi = np.array([[1 - bh, bh], [1 - bh, bh]])
    I_Pi = np.eye(2) - Pi
    if m == INF:
        return Pi / (1 - g) + I_Pi / (1 - g * lam), np.zeros((2, 2))
    S = (1 - g**m) / (1 - g) * Pi + (1 - (g * lam) ** m) / (1 - g * lam) * I_Pi
    return S, g**m * Pi + (g * lam) ** m * I_Pi


def _move_region_values(pr: TwoUserProblem, c: int, b: float) -> np.ndarray:
    """``[2, 3]``: rows ``V(c, 0, b)``, ``V(c, 1, b)`` as ``const + a A_u + b B_u`` in the move region
    (eqs. 32-35, with ``b`` the belief about ``u``); row 0 needs ``b >= b_th``, row 1 ``T_u(b) >= b_th``."""
    u = 1 - c
    g, n, R = pr.gamma, pr.travel_slots, pr.reward
    qc, lam_u, bh_u = pr.q[c], pr.lam(u), pr.b_H(u)
    b_next = bh_u - lam_u**n * (bh_u - b)  # T_u^n(b)
    row0 = np.array([0.0, g**n * (1 - b_next), g**n * b_next])
    tail = (bh_u - b) * lam_u ** (n + 1) / (1 - g * qc * lam_u)
    f = g ** (n + 1) * (1 - qc)
    row1 = np.array([R / (1 - g * qc), f * ((1 - bh_u) / (1 - g * qc) + tail), f * (bh_u / (1 - g * qc) - tail)])
    return np.stack([row0, row1])


def arrival_values_affine(pr: TwoUserProblem, c: int, kappa: float) -> np.ndarray:
    """``[2, 3]``: ``(A_c, B_c)`` as affine functions of ``(A_u, B_u)`` under threshold ``kappa`` at ``c``."""
    n, R = pr.travel_slots, pr.reward
    r = np.array([0.0, R])
    if kappa == INF:
        S, _ = _stay_sums(pr, c, INF)
        return np.column_stack([S @ r, np.zeros(2), np.zeros(2)])
    S, Gm = _stay_sums(pr, c, kappa - n)
    W = _move_region_values(pr, c, pr.beta(1 - c, kappa))
    out = Gm @ W
    out[:, 0] += S @ r
    return out


def threshold_values(pr: TwoUserProblem, kappa: tuple[float, float]) -> np.ndarray:
    """``[[A_0, B_0], [A_1, B_1]]``: exact arrival values of the threshold policy ``kappa`` (a 4x4 solve)."""
    M = np.zeros((4, 4))
    const = np.zeros(4)
    for c in (0, 1):
        aff = arrival_values_affine(pr, c, kappa[c])
        u = 1 - c
        const[2 * c:2 * c + 2] = aff[:, 0]
        M[2 * c:2 * c + 2, 2 * u:2 * u + 2] = aff[:, 1:]
    X = np.linalg.solve(np.eye(4) - M, const)
    return X.reshape(2, 2)


def indifference_belief(pr: TwoUserProblem, c: int, values_u: np.ndarray) -> float:
    """Belief ``b`` about ``u`` at which staying at idle ``c`` and moving are worth the same (eqs. 39, 44).

    Both sides are affine in ``b`` once the next belief ``T_u(b)`` lies in the move region; write them as
    ``alpha + beta (b - b_H^u)`` and solve. Derivation and the comparison with the printed eq. (40):
    ``docs/theory.md``.
    """
    u = 1 - c
    g, n, R = pr.gamma, pr.travel_slots, pr.reward
    pc, qc, lam, bh = pr.p[c], pr.q[c], pr.lam(u), pr.b_H(u)
    A, B = float(values_u[0]), float(values_u[1])
    D = B - A
    # V_M(0, b) = gamma^n [A + (bh + lam^n y) D]
    a_m, b_m = g**n * (A + bh * D), g**n * lam**n * D
    # V(0, T b) = gamma^n [A + (bh + lam^{n+1} y) D]
    a_0, b_0 = g**n * (A + bh * D), g**n * lam ** (n + 1) * D
    # V(1, T b) = R/(1-g qc) + g^{n+1}(1-qc)[(A + bh D)/(1-g qc) + lam^{n+2} y D/(1-g qc lam)]
    f = g ** (n + 1) * (1 - qc)
    a_1 = R / (1 - g * qc) + f * (A + bh * D) / (1 - g * qc)
    b_1 = f * lam ** (n + 2) * D / (1 - g * qc * lam)
    a_s, b_s = g * ((1 - pc) * a_0 + pc * a_1), g * ((1 - pc) * b_0 + pc * b_1)
    return bh + (a_s - a_m) / (b_m - b_s)


def time_threshold(pr: TwoUserProblem, u: int, b_th: float) -> float:
    """Smallest ``k >= n`` with ``T_u^k(0) >= b_th`` (eq. 46, rounded up); ``inf`` if ``b_th > b_H^u``."""
    n = pr.travel_slots
    bh, lam = pr.b_H(u), pr.lam(u)
    if b_th <= pr.beta(u, n):
        return n
    if b_th > bh:
        return INF
    if b_th == bh:
        return INF
    k = math.ceil(math.log(1.0 - b_th / bh) / math.log(lam) - 1e-12)
    k = max(n, k)
    while pr.beta(u, k) < b_th:  # guard the floating-point rounding of the log
        k += 1
    while k > n and pr.beta(u, k - 1) >= b_th:
        k -= 1
    return k


# ----------------------------------------------------------------------------- the solution
@dataclass
class ClosedFormSolution:
    problem: TwoUserProblem
    k_th: tuple[float, float]            # indexed by the covered user; inf = never move
    b_th: tuple[float, float]            # indexed by the uncovered user (clipped to [b_L, b_H], footnote 2)
    b_th_raw: tuple[float, float]        # the root of eq. (39) before clipping
    arrival_values: np.ndarray           # [[A_0, B_0], [A_1, B_1]]
    iterations: int

    def regime(self, c: int) -> str:
        k = self.k_th[c]
        if k == INF:
            return "always_stay"
        return "always_move" if k == self.problem.travel_slots else "wait_to_move"

    def value(self, c: int, x: int, k: float) -> float:
        """Optimal ``V(c, x, beta_u(k))``: covered ``c`` in state ``x``, ``u`` seen idle ``k >= n`` slots ago
        (``k = inf``: belief ``b_H``, e.g. never seen)."""
        return self.value_at_belief(c, x, self.problem.beta(1 - c, k))

    def value_at_belief(self, c: int, x: int, b: float) -> float:
        """Optimal ``V(c, x, b)`` for any belief ``b`` about the uncovered user in ``[0, 1]``.

        Stay ``m`` slots while the belief ``T^i(b)`` is below ``b_th`` (eqs. 42-43), then the move-region
        form (eqs. 32-35); ``m = 0`` when already past the threshold. Beliefs above ``b_H`` fall toward
        ``b_H`` and never cross a threshold from below, so they are in the move region if ``b_H`` is.
        """
        pr = self.problem
        u = 1 - c
        r = np.array([0.0, pr.reward])
        if self.k_th[c] == INF:
            S, _ = _stay_sums(pr, c, INF)
            return float((S @ r)[x])
        b_th = self.b_th_raw[u]
        lam, bh = pr.lam(u), pr.b_H(u)
        # stays needed: x = 0 moves once the belief is >= b_th; x = 1 uses the move form once T(b) >= b_th
        def crossing(start: float) -> int:
            if start >= b_th:
                return 0
            # smallest m with bh - lam^m (bh - start) >= b_th
            m = math.ceil(math.log((bh - b_th) / (bh - start)) / math.log(lam) - 1e-12)
            while bh - lam**m * (bh - start) < b_th:
                m += 1
            while m > 0 and bh - lam ** (m - 1) * (bh - start) >= b_th:
                m -= 1
            return m
        m = crossing(b) if x == 0 else max(0, crossing(b) - 1)
        vals_u = self.arrival_values[u]
        b_m = bh - lam**m * (bh - b)
        W = _move_region_values(pr, c, b_m)
        w = W[:, 0] + W[:, 1:] @ vals_u
        if m == 0:
            return float(w[x])
        S, Gm = _stay_sums(pr, c, m)
        return float((S @ r + Gm @ w)[x])

    def value_stationary(self) -> float:
        """From the standard start: UAV over A, ``x ~ b_H^A``, B never seen (belief ``b_H^B``)."""
        bh = self.problem.b_H(0)
        return (1 - bh) * self.value(0, 0, INF) + bh * self.value(0, 1, INF)


def _fixed_point(pr: TwoUserProblem, kappa: tuple[float, float], max_iter: int = 200):
    seen = set()
    for it in range(1, max_iter + 1):
        X = threshold_values(pr, kappa)
        raw = tuple(indifference_belief(pr, c, X[1 - c]) for c in (0, 1))
        new = tuple(time_threshold(pr, 1 - c, raw[c]) for c in (0, 1))
        if new == kappa:
            return kappa, X, raw, it
        if new in seen:
            break
        seen.add(kappa)
        kappa = new
    return kappa, threshold_values(pr, kappa), raw, max_iter


def solve_two_user(p, q, travel_slots: int, gamma: float, reward: float = 1.0) -> ClosedFormSolution:
    """Optimal thresholds, belief thresholds and values for two (possibly non-identical) users."""
    pr = TwoUserProblem.make(p, q, travel_slots, gamma, reward)
    n = pr.travel_slots
    best = None
    for start in ((n, n), (INF, INF)):
        kappa, X, raw, it = _fixed_point(pr, start)
        score = X.sum()
        if best is None or score > best[0] + 1e-13:
            best = (score, kappa, X, raw, it)
    _, kappa, X, raw, it = best
    # local check: no neighbouring threshold pair is better (guards a non-optimal fixed point)
    improved = True
    while improved:
        improved = False
        for c in (0, 1):
            for step in (-1, 1):
                k = kappa[c]
                if k == INF:
                    continue
                cand = list(kappa)
                cand[c] = k + step
                if cand[c] < n:
                    continue
                Xc = threshold_values(pr, tuple(cand))
                if Xc.sum() > X.sum() + 1e-12:
                    kappa, X, improved = tuple(cand), Xc, True
        if improved:
            raw = tuple(indifference_belief(pr, c, X[1 - c]) for c in (0, 1))
    b_th = tuple(min(max(raw[c], pr.b_L(1 - c)), pr.b_H(1 - c)) for c in (0, 1))
    # report b_th indexed by the uncovered user
    return ClosedFormSolution(pr, kappa, (b_th[1], b_th[0]), (raw[1], raw[0]), X, it)


def b_hat_H(sol: ClosedFormSolution, c: int) -> float:  # noqa: N802
    """Case I boundary for covered ``c`` (eqs. 29-30 generalised): staying at ``b = b_H^u`` is optimal iff
    ``b_H^u < b-hat_H``. With ``V_stay`` the never-move values at ``c`` (eqs. 23-24) and the optimal arrival
    values at ``u``: ``b-hat_H = (V_stay(0) / gamma^n - A_u) / (B_u - A_u)``; for identical users in Case I this
    is the printed eq. (30) (elsewhere the values differ but the classification is the same)."""
    pr = sol.problem
    S, _ = _stay_sums(pr, c, INF)
    v_stay0 = (S @ np.array([0.0, pr.reward]))[0]
    A, B = sol.arrival_values[1 - c]
    return float((v_stay0 / pr.gamma**pr.travel_slots - A) / (B - A))


def b_hat_L(sol: ClosedFormSolution, c: int) -> float:  # noqa: N802
    """Case II boundary for covered ``c`` (eq. 38, derived): moving at ``b_L^u`` is optimal iff
    ``b_L^u > b-hat_L``. It is the indifference belief (:func:`indifference_belief`) under the values of
    "always move from ``c``" (``kappa_c = n``) with the other side's optimal threshold."""
    pr = sol.problem
    kappa = [sol.k_th[0], sol.k_th[1]]
    kappa[c] = pr.travel_slots
    X = threshold_values(pr, tuple(kappa))
    return indifference_belief(pr, c, X[1 - c])


# ----------------------------------------------------------------------------- printed formulas
def b_hat_H_printed(p: float, gamma: float, n: int) -> float:  # noqa: N802
    """Eq. (30): ``b-hat_H = p (1 - gamma^n) / (gamma^{n-1} (1 - gamma))`` (identical users)."""
    return p * (1 - gamma**n) / (gamma ** (n - 1) * (1 - gamma))


def rho_printed(p: float, q: float, gamma: float, n: int) -> float:
    """Eq. (37): ``rho = 1 + (1 - gamma^n) / (b_H gamma^n (1 - (q-p)^{2n}))``, ``V(1, b_L) = rho V(0, b_L)``."""
    lam = q - p
    bh = p / (1 - lam)
    return 1 + (1 - gamma**n) / (bh * gamma**n * (1 - lam ** (2 * n)))


def v0_bL_printed(p: float, q: float, gamma: float, n: int, reward: float = 1.0) -> float:
    """Eq. (36): ``V(0, b_L) = R / ((1 - q gamma) [rho - (f(b_L) + g(b_L) rho)(1 - q)])`` (Case II)."""
    lam = q - p
    bh = p / (1 - lam)
    bl = bh * (1 - lam**n)
    f = gamma ** (n + 1) * ((1 - bh) / (1 - q * gamma) + lam ** (n + 1) * (bh - bl) / (1 - lam * q * gamma))
    g = gamma ** (n + 1) * (bh / (1 - q * gamma) - lam ** (n + 1) * (bh - bl) / (1 - lam * q * gamma))
    rho = rho_printed(p, q, gamma, n)
    return reward / ((1 - q * gamma) * (rho - (f + g * rho) * (1 - q)))


def b_hat_L_printed(p: float, q: float, gamma: float, n: int) -> float:  # noqa: N802
    """Eq. (38) as printed in our copy (identical users), read as typeset."""
    lam = q - p
    bh = p / (1 - lam)
    rp = (1 - gamma**n) / (bh * gamma**n * (1 - lam ** (2 * n)))
    num = (gamma ** (n - 1) - (1 - p) * gamma**n) * (1 + rp * bh) - p * (1 + rp)
    den = rp * gamma ** (n - 1) * lam**n * (1 - (1 - p) * gamma * lam
                                          + p * gamma**2 * lam * (1 - q) * (1 - lam) / (1 - lam * q * gamma))
    return bh - num / den


def b_th_printed(p: float, q: float, gamma: float, n: int, v0: float, v1: float, reward: float = 1.0) -> float:
    """Eq. (40) as printed in our copy (identical users), with ``V(0, b_L) = v0``, ``V(1, b_L) = v1``."""
    lam = q - p
    bh = p / (1 - lam)
    g = gamma
    den = lam**n - lam ** (1 + n) * g * (1 - p) - lam ** (n + 2) / (1 - lam * q * g) * g**2 * p * (1 - q)
    t1 = -(bh * (1 - g * (1 - p) - lam**n + lam ** (1 + n) * g * (1 - p))
           + g ** (1 - n) * p * (1 - q) * g ** (n + 1) * lam ** (n + 1) * (bh - p) / (1 - lam * q * g)) / den
    t2 = (g ** (1 - n) * reward * p / (1 - q * g) - (1 - g * (1 - p)) * v0
          + g ** (1 - n) * p * (1 - q) * g ** (n + 1) / (1 - q * g) * (bh * v1 + (1 - bh) * v0)) / ((v1 - v0) * den)
    return t1 + t2
