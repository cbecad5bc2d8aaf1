"""Two users with a finite mission: exact backward induction on the belief MDP (the paper's Remark 2).

The mission ends after ``T`` slots. With ``t`` slots left (the current one included) the Bellman equation of
docs/theory.md section 1 becomes a recursion in ``t`` (derivation: docs/theory.md section 7):

    V^0 = 0
    Q_S^t(c, x, m) = R x + gamma [ (1 - T_c(x)) V^{t-1}(c, 0, m + 1) + T_c(x) V^{t-1}(c, 1, m + 1) ]
    Q_M^t(c, x, m) = gamma^n [ (1 - b') V^{t-n}(u, 0, (x, n)) + b' V^{t-n}(u, 1, (x, n)) ]   (V^{s <= 0} = 0)
    V^t = max(Q_S^t, Q_M^t)

with ``u = 1 - c`` the uncovered user, ``m = (u_seen, k)`` the memory of it (last seen state, slots since;
or "stationary", belief ``b_H``, when never seen), ``b' = T_u^{k + n}(u_seen)`` its belief on arrival
(eq. 3) and ``(x, n)`` the memory of the user just left. A flight that cannot land before the end is worth
nothing, so with ``t <= n`` the UAV stays.

The memory is exact, not capped: ``t`` slots before the end at most ``t`` more stays follow, so the table
of ``k = 1 .. n + 2T`` is exact wherever ``k + t <= n + 2T``, which holds for every ``k <= n + T`` at every
``t <= T``: every state the mission reaches from an arrival (``k = n``) or the start, and the thresholds.
``V^T`` tends to the infinite-horizon value geometrically, ``0 <= V - V^T <= gamma^T R / (1 - gamma)`` (the
slots after ``T`` are worth at most that); the tests check it against the closed form
(:mod:`cw_marl.solvers.closed_form`).

The time threshold ``k_th(t)`` is the smallest ``k >= n`` at which moving from the idle covered user is
optimal with ``t`` slots left (eq. 46 with a clock); ``b_th(t) = T_u^{k_th}(0)`` is the belief there, the
convention of value iteration (docs/theory.md section 4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from cw_marl.model.validation import check_int, check_real
from cw_marl.solvers.closed_form import INF, TwoUserProblem
from cw_marl.solvers.value_iteration import _backup

#: the horizons a backward induction may take (two tables of ``8 T (n + 2T)`` entries: 14 GB at 10^4, so
#: at most 4,000: 2.3 GB)
MAX_HORIZON = 4_000


@dataclass(frozen=True)
class FiniteHorizonSolution:
    """``values[t, c, x, s, k]``: the optimal value with ``t`` slots left, covered user ``c`` in state ``x``
    and the uncovered user last seen in state ``s`` ``k`` slots ago (``k = n + T + 1``: stationary, never
    seen); ``move[t, c, x, s, k]``: moving is strictly better than staying there."""

    problem: TwoUserProblem
    horizon: int
    values: np.ndarray
    move: np.ndarray

    @property
    def stationary(self) -> int:
        """The ``k`` index of the stationary memory (belief ``b_H``)."""
        return self.values.shape[-1] - 1

    def _k(self, k: float) -> int:
        if k == INF:
            return self.stationary
        if not (isinstance(k, (int, np.integer)) and 1 <= k < self.stationary):
            raise ValueError(f"k must be an integer in 1..{self.stationary - 1} or inf, got {k!r}")
        return int(k)

    def value(self, t: int, c: int, x: int, k: float = INF, seen: int = 0) -> float:
        """``V^t(c, x, (seen, k))`` where the table is exact: ``k + t <= n + 2T`` (module docstring)."""
        check_int("t", t, 0, self.horizon)
        for name, v in (("c", c), ("x", x), ("seen", seen)):
            check_int(name, v, 0, 1)
        kk = self._k(k)
        limit = self.problem.travel_slots + 2 * self.horizon
        if kk != self.stationary and kk + t > limit:
            raise ValueError(f"k + t must be <= n + 2T = {limit} (where the table is exact), got k = {kk}, t = {t}")
        return float(self.values[t, c, x, seen, kk])

    def value_stationary(self, t: int | None = None) -> float:
        """From the standard start with ``t`` slots left (default ``T``): over user A, ``x ~ b_H^A``, B
        never seen."""
        t = self.horizon if t is None else t
        bh = self.problem.b_H(0)
        return (1 - bh) * self.value(t, 0, 0) + bh * self.value(t, 0, 1)

    def k_th(self, t: int, c: int) -> float:
        """The smallest ``k >= n`` at which the UAV leaves the idle covered user ``c`` with ``t`` slots left
        (the other user seen idle ``k`` slots ago), or ``inf`` if it stays for every ``k <= n + T``."""
        check_int("t", t, 0, self.horizon)
        check_int("c", c, 0, 1)
        n = self.problem.travel_slots
        row = self.move[t, c, 0, 0, n:n + self.horizon + 1]
        hit = np.flatnonzero(row)
        return INF if hit.size == 0 else int(n + hit[0])

    def b_th(self, t: int, c: int) -> float:
        """The belief about the uncovered user at :meth:`k_th` (``inf`` where it is)."""
        k = self.k_th(t, c)
        return INF if k == INF else self.problem.beta(1 - c, k)


def solve_finite_horizon(p, q, travel_slots: int, gamma: float, horizon: int, reward: float = 1.0
                         ) -> FiniteHorizonSolution:
    """Backward induction over ``horizon`` slots for two users (module docstring); ``p`` and ``q`` one value
    or one per user, as :func:`cw_marl.solvers.closed_form.solve_two_user`."""
    check_int("horizon", horizon, 1, MAX_HORIZON)
    check_real("gamma", gamma, 0.0, 1.0, low_open=True, high_open=True)
    pr = TwoUserProblem.make(p, q, travel_slots, gamma, reward)
    n, g, R, T = pr.travel_slots, pr.gamma, pr.reward, int(horizon)
    check_int("travel_slots", n, 1)
    K = n + 2 * T + 1                               # k = 1 .. n + 2T, then the stationary index K
    ks = np.arange(K + 1, dtype=np.float64)
    # belief[c, s, k]: about user 1 - c, last seen in state s, k slots ago (eq. 3); stationary: b_H
    belief = np.empty((2, 2, K + 1))
    for c in (0, 1):
        u = 1 - c
        lam, bh = pr.lam(u), pr.b_H(u)
        for s in (0, 1):
            belief[c, s] = bh + lam**ks * (s - bh)
        belief[c, :, K] = bh
    on_arrival = np.empty_like(belief)              # T_u^{k + n}(s)
    on_arrival[..., :K] = np.concatenate([belief[..., n:K], np.repeat(belief[..., K - 1:K], n, -1)], -1)[..., :K]
    on_arrival[..., K] = belief[..., K]
    aged = np.minimum(np.arange(K + 1) + 1, K - 1)  # k -> k + 1 (exact while k + t <= n + 2T)
    aged[K] = K                                     # the stationary memory stays stationary
    active_next = np.array([[pr.p[c], pr.q[c]] for c in (0, 1)])   # T_c(x) = P(active next | x)
    x_reward = R * np.array([0.0, 1.0])

    V = np.zeros((T + 1, 2, 2, 2, K + 1))
    move = np.zeros((T + 1, 2, 2, 2, K + 1), dtype=bool)
    for t in range(1, T + 1):
        prev = V[t - 1][..., aged]                  # [c, x', s, k]: V^{t-1} after one slot of ageing
        stay = (x_reward[None, :, None, None]
                + g * ((1 - active_next)[:, :, None, None] * prev[:, None, 0]
                       + active_next[:, :, None, None] * prev[:, None, 1]))
        if t > n:
            # arrival at u = 1 - c: V^{t-n}(u, x', (x, n)) for x' in {0, 1}, the left user's state x
            land = V[t - n][::-1][:, :, :, n]       # [c, x', x]
            b = on_arrival                          # [c, s, k]
            go = g**n * ((1 - b)[:, None] * land[:, 0][:, :, None, None]
                         + b[:, None] * land[:, 1][:, :, None, None])
        else:
            go = np.zeros_like(stay)
        move[t] = go > stay
        V[t] = np.maximum(stay, go)
    return FiniteHorizonSolution(pr, T, V, move)


def horizon_for(gamma: float, tolerance: float, reward: float = 1.0) -> int:
    """The fewest slots ``T`` with ``gamma^T R / (1 - gamma) <= tolerance``: beyond them the mission's end
    changes the value by at most ``tolerance``."""
    check_real("gamma", gamma, 0.0, 1.0, low_open=True, high_open=True)
    check_real("tolerance", tolerance, 0.0, math.inf, low_open=True)
    return max(1, math.ceil(math.log(tolerance * (1 - gamma) / reward) / math.log(gamma)))


# --------------------------------------------------------------- any graph the exact solver holds
#: states per task of a mission layer's parallel loop (one Q buffer each)
_CHUNK = 256


@numba.njit(cache=True, parallel=True)
def _mission_layer(layers, out, policy, sp_digits, succ, prob_active, arrival_digit, others, frame_stride,
                   axis_stride, neighbours, degree, travel, p, q, reward, gamma, gamma_pow):  # pragma: no cover
    """``V^t`` into ``out [N, S, 2]`` from ``layers[i] = V^{t-1-i}`` (zeros before the mission's start):
    value iteration's ``_backup``, whose stay reads ``V^{t-1}`` and whose flight of ``n`` slots reads
    ``V^{t-n}`` (zero where it lands after the end), then the best action; it goes to ``policy``
    (0 = stay, ``1 + a``; ties stay)."""
    N = out.shape[0]
    S = out.shape[1]
    n_chunks = (S + _CHUNK - 1) // _CHUNK
    for z in range(N):
        for c in numba.prange(n_chunks):
            q_buf = np.empty((2, neighbours.shape[1] + 1))
            for flat in range(c * _CHUNK, min(S, (c + 1) * _CHUNK)):
                _backup(layers, z, flat, sp_digits, succ, prob_active, arrival_digit, others, frame_stride,
                        axis_stride, neighbours, degree, travel, p, q, reward, gamma, gamma_pow, q_buf)
                for x in range(2):
                    arg = 0
                    best = q_buf[x, 0]
                    for a in range(1, degree[z] + 1):
                        if q_buf[x, a] > best:
                            best = q_buf[x, a]
                            arg = a
                    out[z, flat, x] = best
                    policy[z, flat, x] = arg


@dataclass(frozen=True)
class MissionSolution:
    """Backward induction on the capped belief MDP of a small graph (:func:`solve_mission`):
    ``start_values[t]`` is the optimum from the standard start with ``t`` slots left; ``V`` and ``policy``
    (``[N, S, 2]``, value_iteration's layout) are those of ``t = T``."""

    space: object
    gamma: float
    horizon: int
    start_values: np.ndarray
    V: np.ndarray
    policy: np.ndarray
    solve_seconds: float

    def value_stationary(self, t: int | None = None) -> float:
        t = self.horizon if t is None else check_int("t", t, 0, self.horizon)
        return float(self.start_values[t])


def solve_mission(world, gamma: float, horizon: int, memory_cap: int, progress: bool = False,
                  memory_limit_bytes: float = 8 * 2**30) -> MissionSolution:
    """The optimum of a mission of ``horizon`` slots on ``world`` by backward induction on the belief MDP
    capped at ``memory_cap`` (:mod:`cw_marl.solvers.belief_mdp`: one UAV, the worlds and memory value
    iteration holds; a memory that reaches ``K`` slots becomes stationary, value iteration's cap error).
    With ``memory_cap > n_max + horizon`` no memory reaches the cap within the mission, and the result is
    exact. Keeps ``n_max`` layers of the value table."""
    import time

    from cw_marl.solvers.belief_mdp import BeliefStateSpace, check_solvable

    check_int("horizon", horizon, 1, MAX_HORIZON)
    check_real("gamma", gamma, 0.0, 1.0, low_open=True, high_open=True)
    n_max = int(world.topology.travel.max())
    check_solvable(world, memory_cap, memory_limit_bytes / max(1, n_max + 1))
    t0 = time.perf_counter()
    space = BeliefStateSpace(world, memory_cap)
    N, S = world.n_users, space.s_mem
    act = world.activity
    layers = np.zeros((n_max, N, S, 2))
    out = np.zeros((N, S, 2))
    policy = np.zeros((N, S, 2), dtype=np.int8)
    gamma_pow = float(gamma) ** np.arange(n_max + 1)
    z0, f0 = space.start_index()
    b0 = float(act.b_H[z0])
    start = np.zeros(horizon + 1)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=horizon, desc="backward induction", unit="slot", leave=False, disable=None)
    for t in range(1, horizon + 1):
        _mission_layer(layers, out, policy, space.digits, space.succ, space.prob_active, space.arrival_digit,
                       space.others, space.frame_stride, space.axis_stride, space.neighbours, space.degree,
                       space.travel, act.p, act.q, float(world.reward), float(gamma), gamma_pow)
        layers[1:] = layers[:-1]
        layers[0] = out
        start[t] = (1 - b0) * out[z0, f0, 0] + b0 * out[z0, f0, 1]
        if bar is not None:
            bar.update()
    if bar is not None:
        bar.close()
    return MissionSolution(space, float(gamma), int(horizon), start, out.copy(), policy.copy(),
                           time.perf_counter() - t0)
