"""Value iteration and exact policy evaluation on the capped belief MDP (:mod:`.belief_mdp`).

Bellman equation (eqs. 9, 11-12, 14-15 generalised to a graph): for covered user ``z`` in state ``x``,

    Q_S = R x + gamma [ (1 - T_z(x)) V(z, 0, m + 1) + T_z(x) V(z, 1, m + 1) ]
    Q_j = gamma^n [ (1 - b_j') V(j, 0, m') + b_j' V(j, 1, m') ],   b_j' = T_j^{k_j + n}(u_j)

where ``m + 1`` ages every memory by one slot and ``m'`` ages them by ``n`` and remembers ``z`` as
``(x, n)``. One numba kernel computes these backups; it serves value iteration (max over actions), policy
evaluation (a given action per state) and point queries (the Q-values of given states).

Sweeps are Gauss-Seidel, in place, positions in order and memory indices in decreasing order: a stay's
successor has every ``k`` at least as large, so its value is already this sweep's. The stopping rule uses
the contraction bound ``||V - V*|| <= gamma / (1 - gamma) ||V_t - V_{t-1}||``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numba
import numpy as np

from cw_marl.model.config import WorldConfig
from cw_marl.solvers.belief_mdp import BeliefStateSpace, cap_error, check_solvable, digit_of


@numba.njit(inline="always")
def _backup(layers, z, flat, sp_digits, succ, prob_active, arrival_digit, others, frame_stride, axis_stride,
            neighbours, degree, travel, p, q, reward, gamma, gamma_pow, q_out):  # pragma: no cover - compiled
    """Fill ``q_out[x, 0]`` (stay) and ``q_out[x, 1 + a]`` (fly to ``neighbours[z, a]``) for both ``x``.

    ``layers [L, N, S, 2]``: the values a backup reads, ``layers[i]`` those ``i + 1`` slots ahead; a stay
    reads ``layers[0]`` and a flight of ``n`` slots ``layers[min(n, L) - 1]``. Value iteration passes its one
    table (``L = 1``); a finite mission (:func:`cw_marl.solvers.finite_horizon.solve_mission`) passes the
    values of the slots left after each landing. The reference form of the backup, used for point queries
    and missions; :func:`_sweep_outer` computes the same numbers incrementally over the innermost memory axis
    (a test checks that they agree)."""
    n_axes = sp_digits.shape[1]
    n_layers = layers.shape[0]
    s1 = 0
    for a in range(n_axes):
        s1 += succ[1, sp_digits[flat, a]] * axis_stride[a]
    v0 = layers[0, z, s1, 0]
    v1 = layers[0, z, s1, 1]
    q_out[0, 0] = gamma * ((1.0 - p[z]) * v0 + p[z] * v1)
    q_out[1, 0] = reward + gamma * ((1.0 - q[z]) * v0 + q[z] * v1)
    for ai in range(degree[z]):
        j = neighbours[z, ai]
        n = travel[z, j]
        idx = 0
        b = 0.0
        for a in range(n_axes):
            i = others[z, a]
            d = sp_digits[flat, a]
            if i == j:
                b = prob_active[j, d, n]
            else:
                idx += succ[n, d] * frame_stride[j, i]
        g = gamma_pow[n]
        li = min(n, n_layers) - 1
        for x in range(2):
            k = idx + arrival_digit[x, n] * frame_stride[j, z]
            q_out[x, 1 + ai] = g * ((1.0 - b) * layers[li, j, k, 0] + b * layers[li, j, k, 1])


@numba.njit(inline="always")
def _sweep_outer(V, policy, fixed, z, outer, sp_digits, succ, prob_active, arrival_digit, others, frame_stride,
                 axis_stride, neighbours, degree, travel, p, q, reward, gamma_pow):  # pragma: no cover
    """Update every state ``(z, outer * D + d, x)`` (d descending); return the largest change.

    Contributions of the outer axes to each successor index are computed once per ``outer``; only the
    innermost axis (user ``others[z, -1]``) varies in the loop."""
    n_axes = sp_digits.shape[1]
    D = succ.shape[1]
    gamma = gamma_pow[1]
    last = others[z, n_axes - 1]
    first = outer * D
    n_act = degree[z] + 1
    base_stay = 0
    for a in range(n_axes - 1):
        base_stay += succ[1, sp_digits[first, a]] * axis_stride[a]
    max_deg = neighbours.shape[1]
    base_move = np.zeros(max_deg, dtype=np.int64)
    b_outer = np.zeros(max_deg)
    for ai in range(degree[z]):
        j = neighbours[z, ai]
        n = travel[z, j]
        idx = 0
        for a in range(n_axes - 1):
            i = others[z, a]
            d = sp_digits[first, a]
            if i == j:
                b_outer[ai] = prob_active[j, d, n]
            else:
                idx += succ[n, d] * frame_stride[j, i]
        base_move[ai] = idx
    qv = np.empty((2, max_deg + 1))
    delta = 0.0
    pz = p[z]
    qz = q[z]
    for d_last in range(D - 1, -1, -1):
        flat = first + d_last
        s1 = base_stay + succ[1, d_last]
        v0 = V[z, s1, 0]
        v1 = V[z, s1, 1]
        qv[0, 0] = gamma * ((1.0 - pz) * v0 + pz * v1)
        qv[1, 0] = reward + gamma * ((1.0 - qz) * v0 + qz * v1)
        for ai in range(degree[z]):
            j = neighbours[z, ai]
            n = travel[z, j]
            if j == last:
                b = prob_active[j, d_last, n]
                idx = base_move[ai]
            else:
                b = b_outer[ai]
                idx = base_move[ai] + succ[n, d_last] * frame_stride[j, last]
            g = gamma_pow[n]
            for x in range(2):
                k = idx + arrival_digit[x, n] * frame_stride[j, z]
                qv[x, 1 + ai] = g * ((1.0 - b) * V[j, k, 0] + b * V[j, k, 1])
        for x in range(2):
            if fixed:
                best = qv[x, policy[z, flat, x]]
            else:
                arg = 0
                best = qv[x, 0]
                for a in range(1, n_act):
                    if qv[x, a] > best:
                        best = qv[x, a]
                        arg = a
                policy[z, flat, x] = arg
            change = abs(best - V[z, flat, x])
            if change > delta:
                delta = change
            V[z, flat, x] = best
    return delta


@numba.njit(cache=True, parallel=True)
def _sweep(V, policy, fixed, sp_digits, succ, prob_active, arrival_digit, others, frame_stride, axis_stride,
           neighbours, degree, travel, p, q, reward, gamma_pow):  # pragma: no cover - compiled
    """One Gauss-Seidel sweep; returns max |change|. ``fixed``: evaluate ``policy`` instead of maximising.

    Positions in order; within a position, blocks of the first memory axis in decreasing digit order. A
    stay from a block whose first digit is not "stationary" lands in a block with a larger digit, already
    swept, so the outer indices of such a block are independent and run in parallel (deterministically:
    each reads only finished blocks and other positions). The stationary block runs sequentially.
    """
    N = V.shape[0]
    s_mem = V.shape[1]
    D = succ.shape[1]
    n_outer = s_mem // D
    block = n_outer // D if sp_digits.shape[1] >= 2 else n_outer
    n_blocks = n_outer // block
    deltas = np.zeros(n_outer)
    for z in range(N):
        for blk in range(n_blocks - 1, -1, -1):
            lo = blk * block
            if blk == n_blocks - 1:  # first digit stationary (or a single block): sequential, descending
                for o in range(lo + block - 1, lo - 1, -1):
                    deltas[o] = max(deltas[o], _sweep_outer(
                        V, policy, fixed, z, o, sp_digits, succ, prob_active, arrival_digit, others,
                        frame_stride, axis_stride, neighbours, degree, travel, p, q, reward, gamma_pow))
            else:
                for t in numba.prange(block):
                    o = lo + block - 1 - t
                    deltas[o] = max(deltas[o], _sweep_outer(
                        V, policy, fixed, z, o, sp_digits, succ, prob_active, arrival_digit, others,
                        frame_stride, axis_stride, neighbours, degree, travel, p, q, reward, gamma_pow))
    return deltas.max()


@numba.njit(cache=True)
def _q_at(layers, zs, xs, flats, sp_digits, succ, prob_active, arrival_digit, others, frame_stride, axis_stride,
          neighbours, degree, travel, p, q, reward, gamma, gamma_pow, out):  # pragma: no cover - compiled
    q_buf = np.empty((2, neighbours.shape[1] + 1))
    for r in range(zs.shape[0]):
        q_buf[:, :] = -np.inf
        _backup(layers, zs[r], flats[r], sp_digits, succ, prob_active, arrival_digit, others, frame_stride,
                axis_stride, neighbours, degree, travel, p, q, reward, gamma, gamma_pow, q_buf)
        out[r, :] = q_buf[xs[r]]


@dataclass
class BeliefMDPSolution:
    """``V [N, S, 2]`` (position, memory index, covered state) and the greedy ``policy`` of the same shape
    (0 = stay, ``1 + a`` = fly to ``neighbours[z, a]``)."""

    space: BeliefStateSpace
    gamma: float
    V: np.ndarray
    policy: np.ndarray
    sweeps: int
    error_bound: float
    solve_seconds: float
    method: str = "value_iteration"
    extras: dict = field(default_factory=dict)

    @property
    def memory_cap(self) -> int:
        return self.space.K

    @property
    def cap_error(self) -> float:
        return cap_error(self.space.world, self.space.K)

    def _args(self):
        s = self.space
        a = s.world.activity
        return (s.digits, s.succ, s.prob_active, s.arrival_digit, s.others, s.frame_stride, s.axis_stride,
                s.neighbours, s.degree, s.travel, a.p, a.q, float(s.world.reward), float(self.gamma),
                float(self.gamma) ** np.arange(s.n_max + 1))

    def value_stationary(self) -> float:
        """Optimal expected discounted return from the standard start (covered state drawn from ``b_H``)."""
        z, flat = self.space.start_index()
        b = float(self.space.world.activity.b_H[z])
        return float((1 - b) * self.V[z, flat, 0] + b * self.V[z, flat, 1])

    def q_values(self, z, x, flat) -> np.ndarray:
        """``[R, 1 + max_degree]`` Q-values of the given states (``-inf`` for missing neighbours)."""
        zs = np.atleast_1d(np.asarray(z, dtype=np.int64))
        xs = np.broadcast_to(np.asarray(x, dtype=np.int64), zs.shape).copy()
        flats = np.broadcast_to(np.asarray(flat, dtype=np.int64), zs.shape).copy()
        out = np.empty((zs.shape[0], self.space.neighbours.shape[1] + 1))
        _q_at(self.V[None], zs, xs, flats, *self._args(), out)
        return out

    def action_targets(self, z: np.ndarray, action_index: np.ndarray) -> np.ndarray:
        """Map action indices (0 = stay, ``1 + a``) to target users."""
        return self.space.world.topology.action_targets[np.asarray(z), np.asarray(action_index)]

    def target_q_values(self, position: np.ndarray, covered: np.ndarray, last_seen: np.ndarray,
                        k_since_seen: np.ndarray) -> np.ndarray:
        """``[B, N]`` optimal Q-values of flying to (or, at the position, staying over) each user, at the
        decisions of ``B`` hovering UAVs given the core's memory arrays (``position [B]``, ``covered [B]``,
        ``last_seen`` and ``k_since_seen [B, N]``); ``-inf`` where a user is not a legal target (not a
        neighbour). The same capped state and backup as :meth:`q_values`, indexed by target user."""
        pos = np.asarray(position, dtype=np.int64)
        if (np.asarray(covered) < 0).any():
            raise ValueError("target_q_values: every UAV must hover over a user (covered >= 0)")
        flat = self.state_of(pos, covered, last_seen, k_since_seen)
        q = self.q_values(pos, np.asarray(covered, dtype=np.int64), flat)   # [B, 1 + max degree]
        out = np.full((pos.shape[0], self.space.world.n_users), -np.inf)
        rows = np.arange(pos.shape[0])
        for a in range(q.shape[1]):
            legal = np.isfinite(q[:, a])
            out[rows[legal], self.action_targets(pos[legal], a)] = q[legal, a]
        return out

    def state_of(self, position: np.ndarray, covered: np.ndarray, last_seen: np.ndarray,
                 k_since_seen: np.ndarray) -> np.ndarray:
        """Flat memory indices of UAV states given the core's memory arrays (``[..., N]``)."""
        digits = digit_of(last_seen, k_since_seen, self.space.K)
        pos = np.asarray(position)
        out = np.empty(pos.shape, dtype=np.int64)
        for z in range(self.space.world.n_users):
            sel = pos == z
            if sel.any():
                out[sel] = self.space.memory_index(z, digits[sel])
        return out


def sweep_to_tolerance(sweep, gamma: float, tolerance: float, max_sweeps: int, progress: bool = False,
                       desc: str = "value iteration") -> tuple[int, float]:
    """Call ``sweep()`` (one sweep, returning the largest change of the values) until the contraction bound
    ``gamma / (1 - gamma) x change`` on the distance to the fixed point is below ``tolerance`` or
    ``max_sweeps`` ran, with a progress bar where asked; returns ``(sweeps, bound)``."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(desc=desc, unit="sweep", leave=False, disable=None)
    factor = gamma / (1.0 - gamma)
    sweeps, bound = 0, np.inf
    while sweeps < max_sweeps:
        bound = factor * sweep()
        sweeps += 1
        if bar is not None:
            bar.set_postfix(bound=f"{bound:.2e}")
            bar.update()
        if bound < tolerance:
            break
    if bar is not None:
        bar.close()
    return sweeps, float(bound)


def solve(world: WorldConfig, gamma: float, memory_cap: int, tolerance: float = 1e-9,
          max_sweeps: int = 100_000, memory_limit_bytes: float = 8 * 2**30,
          policy: np.ndarray | None = None, progress: bool = False) -> BeliefMDPSolution:
    """Value iteration (or, with ``policy``, exact evaluation of that policy) on the capped belief MDP.

    Stops when the contraction bound on the distance to the fixed point is below ``tolerance``.
    """
    check_solvable(world, memory_cap, memory_limit_bytes)
    t0 = time.perf_counter()
    space = BeliefStateSpace(world, memory_cap)
    N = world.n_users
    V = np.zeros((N, space.s_mem, 2))
    fixed = policy is not None
    pol = np.zeros((N, space.s_mem, 2), dtype=np.int8) if policy is None else np.ascontiguousarray(policy, np.int8)
    if fixed:
        if pol.shape != V.shape:
            raise ValueError(f"policy must have shape {V.shape} (position, memory index, covered state), "
                             f"got {pol.shape}")
        bad = (pol < 0) | (pol > space.degree[:, None, None])
        if bad.any():
            raise ValueError("policy holds action indices outside [0, degree of the position]")
    sol = BeliefMDPSolution(space, gamma, V, pol, 0, np.inf, 0.0, "policy_evaluation" if fixed else "value_iteration")
    args = sol._args()
    sweeps, bound = sweep_to_tolerance(lambda: _sweep(V, pol, fixed, *args[:-2], args[-1]), gamma, tolerance,
                                       max_sweeps, progress, "value iteration")
    sol.sweeps = sweeps
    sol.error_bound = float(bound)
    sol.solve_seconds = time.perf_counter() - t0
    return sol


def two_user_thresholds(sol: BeliefMDPSolution) -> tuple[list, list]:
    """From a two-user solution: per covered user, ``k_th`` (smallest ``k >= n`` at which moving from the
    idle covered user is optimal, the other user last seen idle ``k`` slots ago; ``None`` if never) and the
    regime ("always_move", "wait_to_move", "always_stay")."""
    space = sol.space
    if space.world.n_users != 2:
        raise ValueError("two_user_thresholds needs a two-user world")
    K = space.K
    k_th: list = []
    regime: list = []
    for c in (0, 1):
        n = int(space.travel[c, 1 - c])
        ks = np.arange(n, K)
        moves = sol.policy[c, digit_of(0, ks, K), 0] != 0
        stationary_move = sol.policy[c, space.stationary, 0] != 0
        if moves.any():
            k = int(ks[np.argmax(moves)])
        elif stationary_move:
            k = K  # moving only once the belief is (within the cap error) b_H
        else:
            k = None
        k_th.append(k)
        regime.append("always_stay" if k is None else ("always_move" if k == n else "wait_to_move"))
    return k_th, regime
