"""The exact team optimum: value iteration on the belief MDP of ``M`` UAVs with one shared memory.

With ``share_observations`` (``docs/model.md``, "Several UAVs") the team's information state at the start
of a slot is

- every UAV's *location*: hovering over user ``z``, or in flight toward ``j`` with ``r`` slots to go
  (``1 <= r < n`` on an ``n``-slot edge; the user it left plays no further part);
- the state ``x`` of every *covered* user (a user some hovering UAV is over: observed this slot);
- one memory digit per *uncovered* user: the last observed state ``u`` and the slots since ``k``, capped at
  ``K`` exactly as in the single-UAV solver (:mod:`cw_marl.solvers.belief_mdp`, whose digit tables
  ``succ``, ``prob_active`` and ``arrival_digit`` are reused): belief ``T^k(u)`` (eq. 3), ``b_H`` (eq. 5)
  for ``k >= K`` and for users never seen.

Bellman equation at slot level (eqs. 9, 11-12 and 14 with several UAVs): every hovering UAV stays or flies
to a neighbour, every UAV in flight continues; the slot's reward is ``R`` per *distinct* active covered
user with at least one UAV staying over it (a user is served once, eq. 6, whichever UAV gets the ``R``);
then every memory ages one slot (the users just covered are remembered as ``(x, 1)``), and the users covered
at ``t + 1`` are observed, user ``i`` active with its belief. A joint action that leaves *every* UAV in
flight is followed at once to the first arrival: those ``s`` slots have no reward and no observation, so
the successor is discounted by ``gamma^s`` and the memories age ``s`` slots (with ``M = 1`` this is the
decision-level eq. 12, and the solver reproduces the single-UAV one). States with every UAV in flight are
therefore never stored.

The UAVs are interchangeable (the team reward is a sum and the served-once rule pays ``R`` once whoever
stays), so a state stores the *sorted* locations: ``M = 2`` stores each unordered pair once. A policy for
the core's UAVs sorts them the same way (:meth:`TeamSolution.act`).

Layout: per configuration ``c`` (a sorted location tuple with at least one UAV hovering), covered users
``H_c`` and uncovered users ``U_c`` (increasing order), a block of ``2^|H_c| * D^|U_c|`` states, ``D = 2K - 1``:
``offset[c] + xbits * D^|U_c| + memory index``, bit ``h`` of ``xbits`` the state of ``H_c[h]``, the memory
index the uncovered users' digits most significant first (the single-UAV frame). Sweeps are Gauss-Seidel
in place, memory indices descending (a stay ages every digit, so its successor index is larger), stopped by
the contraction bound ``||V - V*|| <= gamma / (1 - gamma) ||V_t - V_{t-1}||``.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field

import numba
import numpy as np

from cw_marl.model.config import WorldConfig
from cw_marl.model.validation import ConfigError, check_int
from cw_marl.solvers.belief_mdp import BeliefStateSpace, cap_error, digit_of

#: The default memory-cap rule of the team optimum: the smallest ``K`` with ``max_j |q_j - p_j|^K <= 3e-3``,
#: the rule of the single-UAV optimum rows of ``cw-marl compare`` (ring N = 5, p = 0.2, q = 0.8: K = 12).
TEAM_CAP_ERROR = 3e-3
#: Largest number of users the team solver accepts (the state count grows like (2K - 1)^(N - 1) per config).
MAX_TEAM_USERS = 8
#: Default memory limit of the team solver (V in float64 and the policy in int16, per state).
DEFAULT_TEAM_MEMORY_BYTES = 4 * 2**30
BYTES_PER_STATE = 8 + 2


@dataclass
class TeamStateSpace:
    """Index tables of the team belief MDP for ``world`` (any ``n_uavs``) at memory cap ``K``."""

    world: WorldConfig
    K: int

    def __post_init__(self) -> None:
        w = self.world
        N, M = w.n_users, w.n_uavs
        self.K = K = int(self.K)
        self.single = single = BeliefStateSpace(w, K)  # digit tables shared with the single-UAV solver
        self.D = D = single.D
        topo = w.topology
        travel = topo.travel
        # location codes: 0..N-1 hover over z; N + flight_base[j] + r - 1 in flight to j, r slots to go
        max_in = np.array([int(travel[:, j].max()) for j in range(N)])
        self.flight_len = np.maximum(max_in - 1, 0)
        self.flight_base = np.concatenate([[0], np.cumsum(self.flight_len)[:-1]]).astype(np.int64)
        self.n_locations = L = N + int(self.flight_len.sum())
        self.loc_target = np.empty(L, dtype=np.int64)   # hover user or flight target
        self.loc_remaining = np.zeros(L, dtype=np.int64)
        self.loc_target[:N] = np.arange(N)
        for j in range(N):
            for r in range(1, self.flight_len[j] + 1):
                code = N + self.flight_base[j] + r - 1
                self.loc_target[code] = j
                self.loc_remaining[code] = r
        # configurations: sorted location tuples with at least one UAV hovering
        configs = [c for c in itertools.combinations_with_replacement(range(L), M) if min(c) < N]
        self.configs = np.array(configs, dtype=np.int64).reshape(len(configs), M)
        self.n_configs = C = len(configs)
        self.config_key = self._keys(self.configs)
        assert np.all(np.diff(self.config_key) > 0)
        self.nH = np.zeros(C, dtype=np.int64)
        self.nU = np.zeros(C, dtype=np.int64)
        self.H = np.zeros((C, M), dtype=np.int64)
        self.U = np.zeros((C, N), dtype=np.int64)
        self.U_stride = np.zeros((C, N), dtype=np.int64)   # stride of each axis (0 on padding)
        self.axis_of = np.full((C, N), -1, dtype=np.int64)  # user -> its axis in U_c, -1 if covered
        self.hidx = np.full((C, N), -1, dtype=np.int64)     # user -> its bit in xbits, -1 if uncovered
        self.mem_size = np.zeros(C, dtype=np.int64)
        for c, locs in enumerate(configs):
            hov = sorted({int(x) for x in locs if x < N})
            unc = [i for i in range(N) if i not in hov]
            self.nH[c], self.nU[c] = len(hov), len(unc)
            self.H[c, :len(hov)] = hov
            self.U[c, :len(unc)] = unc
            strides = D ** np.arange(len(unc) - 1, -1, -1, dtype=np.int64)
            self.U_stride[c, :len(unc)] = strides
            self.axis_of[c, unc] = np.arange(len(unc))
            self.hidx[c, hov] = np.arange(len(hov))
            self.mem_size[c] = D ** len(unc)
        self.block = (2 ** self.nH) * self.mem_size
        self.offset = np.concatenate([[0], np.cumsum(self.block)[:-1]]).astype(np.int64)
        self.n_states = int(self.block.sum())
        self._build_actions()

    # ------------------------------------------------------------------ tables
    def _keys(self, codes: np.ndarray) -> np.ndarray:
        L = self.n_locations
        return (np.asarray(codes, dtype=np.int64) * (L ** np.arange(codes.shape[-1] - 1, -1, -1))).sum(axis=-1)

    def _step_location(self, code: int, action: int) -> int:
        """Location one slot later: ``action`` 0 = stay, ``1 + a`` = fly to neighbour ``a`` (hovering only)."""
        N = self.world.n_users
        if code < N:
            if action == 0:
                return code
            j = int(self.single.neighbours[code, action - 1])
            n = int(self.single.travel[code, j])
            return j if n == 1 else N + int(self.flight_base[j]) + n - 2
        j, r = int(self.loc_target[code]), int(self.loc_remaining[code])
        return j if r == 1 else code - 1

    def _build_actions(self) -> None:
        """Joint actions of every configuration: successor configuration, slots elapsed, stay bits, and
        where each user's aged memory goes (a stride in the successor's frame, or an observed bit)."""
        N, M = self.world.n_users, self.world.n_uavs
        C = self.n_configs
        degree = self.single.degree
        n_opts = np.array([[degree[x] + 1 if x < N else 1 for x in cfg] for cfg in self.configs])  # [C, M]
        self.n_actions = n_opts.prod(axis=1)
        A = int(self.n_actions.max())
        self.max_actions = A
        self.act_opts = n_opts
        self.act_next = np.zeros((C, A), dtype=np.int64)
        self.act_slots = np.ones((C, A), dtype=np.int64)
        self.act_stay = np.zeros((C, A), dtype=np.int64)
        self.act_dest = np.zeros((C, A, N), dtype=np.int64)  # >= 0: stride in c'; < 0: -1 - observed bit
        self.act_uav = np.zeros((C, A, M), dtype=np.int64)    # per-UAV action index (0 = stay / continue)
        for c in range(C):
            cfg = self.configs[c]
            for a, combo in enumerate(itertools.product(*[range(k) for k in n_opts[c]])):
                self.act_uav[c, a] = combo
                locs = [self._step_location(int(x), int(u)) for x, u in zip(cfg, combo, strict=True)]
                s = 1
                while min(locs) >= N:  # every UAV in flight: follow to the first arrival
                    locs = [self._step_location(x, 0) for x in locs]
                    s += 1
                c2 = int(np.searchsorted(self.config_key, self._keys(np.array(sorted(locs)))))
                assert self.config_key[c2] == self._keys(np.array(sorted(locs)))
                self.act_next[c, a] = c2
                self.act_slots[c, a] = s
                stay = 0
                for x, u in zip(cfg, combo, strict=True):
                    if x < N and u == 0:
                        stay |= 1 << int(self.hidx[c, x])
                self.act_stay[c, a] = stay
                for i in range(N):
                    h2 = self.hidx[c2, i]
                    self.act_dest[c, a, i] = -1 - h2 if h2 >= 0 else self.U_stride[c2, self.axis_of[c2, i]]
        # prob_x[i, x, s]: belief that covered user i (state x now) is active s slots later, T^s(x) (eq. 3)
        act = self.world.activity
        s = np.arange(self.single.n_max + 1)
        self.prob_x = np.stack([act.forward(np.full((len(s), N), x, dtype=float), s[:, None]).T
                                for x in (0, 1)], axis=1)  # [N, 2, S]

    # ------------------------------------------------------------------ indices
    def start_state(self) -> tuple[int, np.ndarray, np.ndarray]:
        """Standard start: ``(config, xbits [2^nH], probability of each xbits)``: UAV ``m`` over user
        ``floor(m N / M)``, covered users drawn from ``b_H``, every other user stationary."""
        start = np.sort(self.world.start_positions())
        c = int(np.searchsorted(self.config_key, self._keys(start[None, :])[0]))
        nh = int(self.nH[c])
        b = self.world.activity.b_H[self.H[c, :nh]]
        xb = np.arange(2 ** nh)
        bits = (xb[:, None] >> np.arange(nh)) & 1
        prob = np.prod(np.where(bits == 1, b, 1 - b), axis=1)
        mem = int(self.single.stationary * self.U_stride[c].sum())
        return c, self.offset[c] + xb * self.mem_size[c] + mem, prob

    def locations(self, position: np.ndarray, remaining: np.ndarray) -> np.ndarray:
        """Location codes ``[..., M]`` of the core's UAVs (hovering: the user; in flight: target and slots)."""
        position = np.asarray(position, dtype=np.int64)
        remaining = np.asarray(remaining, dtype=np.int64)
        N = self.world.n_users
        flight = N + self.flight_base[position] + remaining - 1
        return np.where(remaining > 0, flight, position)

    def state_index(self, position: np.ndarray, remaining: np.ndarray, last_seen: np.ndarray,
                    k_since_seen: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """From the core's arrays (``position, remaining [B, M]``, one team memory ``[B, N]``): the state
        index ``[B]``, the configuration ``[B]`` and the order ``[B, M]`` that sorts the UAVs into it.
        Copies with every UAV in flight (no decision to take, no stored state) get index -1."""
        loc = self.locations(position, remaining)
        order = np.argsort(loc, axis=1, kind="stable")
        key = self._keys(np.take_along_axis(loc, order, axis=1))
        c = np.minimum(np.searchsorted(self.config_key, key), self.n_configs - 1)
        stored = self.config_key[c] == key
        c = np.where(stored, c, 0)
        digits = digit_of(last_seen, k_since_seen, self.K).astype(np.int64)     # [B, N]
        mem = (np.take_along_axis(digits, self.U[c], axis=1) * self.U_stride[c]).sum(axis=1)
        M = self.H.shape[1]
        x = np.take_along_axis(np.maximum(last_seen, 0).astype(np.int64), self.H[c], axis=1)  # [B, M]
        valid = np.arange(M)[None, :] < self.nH[c][:, None]
        xbits = (np.where(valid, x, 0) << np.arange(M)).sum(axis=1)
        return np.where(stored, self.offset[c] + xbits * self.mem_size[c] + mem, -1), c, order


def team_state_count(world: WorldConfig, K: int) -> int:
    """States of the team belief MDP at cap ``K`` (counted from the configurations, nothing allocated)."""
    N, M = world.n_users, world.n_uavs
    D = 2 * int(K) - 1
    travel = world.topology.travel
    n_flight = int(sum(max(int(travel[:, j].max()) - 1, 0) for j in range(N)))
    L = N + n_flight
    total = 0
    for cfg in itertools.combinations_with_replacement(range(L), M):
        if min(cfg) >= N:
            continue
        nh = len({x for x in cfg if x < N})
        total += 2 ** nh * D ** (N - nh)
    return total


def team_state_bytes(world: WorldConfig, K: int) -> int:
    """Estimated peak memory of team value iteration: V (float64) and the policy (int16) per state."""
    return team_state_count(world, K) * BYTES_PER_STATE


def check_team_solvable(world: WorldConfig, K: int, memory_limit_bytes: float = DEFAULT_TEAM_MEMORY_BYTES) -> None:
    """Refuse, before allocating anything, a world the team solver cannot hold (one line, with the memory)."""
    if not world.share_observations and world.n_uavs > 1:
        raise ConfigError("share_observations must be True for the exact team optimum with n_uavs > 1: the "
                         "belief MDP holds one team memory (decentralised memories are not a state it can hold)")
    if world.n_users > MAX_TEAM_USERS:
        raise ConfigError(f"n_users={world.n_users} is too large for the exact team optimum (at most "
                         f"{MAX_TEAM_USERS}); use fleet baselines or a learner")
    n_max = int(world.topology.travel.max())
    check_int("memory_cap", K, n_max + 1)
    need = team_state_bytes(world, K)
    if need > memory_limit_bytes:
        raise ConfigError(
            f"memory_cap K={K} with n_users={world.n_users}, n_uavs={world.n_uavs} needs about "
            f"{need / 2**30:.1f} GiB ({team_state_count(world, K):,} states), over the team solver's limit of "
            f"{memory_limit_bytes / 2**30:.1f} GiB: lower --memory-cap, fewer users or fewer UAVs")


# ------------------------------------------------------------------------------------------ kernels
@numba.njit(inline="always")
def _q_action(V, c, a, xbits, dig, offset, mem_size, nH, axis_of, hidx, act_next, act_slots, act_stay,
              act_dest, succ, prob_active, arrival_digit, prob_x, reward, gamma_pow, pr):  # pragma: no cover
    """Q-value of joint action ``a`` in state ``(c, xbits, digits dig)`` (the Bellman backup)."""
    N = axis_of.shape[1]
    c2 = act_next[c, a]
    s = act_slots[c, a]
    idx = offset[c2]
    for i in range(N):
        ax = axis_of[c, i]
        dest = act_dest[c, a, i]
        if ax >= 0:
            d = dig[ax]
            if dest >= 0:
                idx += succ[s, d] * dest
            else:
                pr[-1 - dest] = prob_active[i, d, s]
        else:
            x = (xbits >> hidx[c, i]) & 1
            if dest >= 0:
                idx += arrival_digit[x, s] * dest
            else:
                pr[-1 - dest] = prob_x[i, x, s]
    nh2 = nH[c2]
    ms2 = mem_size[c2]
    ev = 0.0
    for y in range(1 << nh2):
        w = 1.0
        for h in range(nh2):
            w *= pr[h] if (y >> h) & 1 else 1.0 - pr[h]
        ev += w * V[idx + y * ms2]
    served = 0
    both = xbits & act_stay[c, a]
    while both:
        served += both & 1
        both >>= 1
    return reward * served + gamma_pow[s] * ev


@numba.njit(cache=True)
def _team_sweep(V, policy, fixed, offset, mem_size, nH, nU, U, axis_of, hidx, n_actions, act_next, act_slots,
                act_stay, act_dest, succ, prob_active, arrival_digit, prob_x, reward, gamma_pow):  # pragma: no cover
    """One Gauss-Seidel sweep over every state (memory indices descending); returns max |change|.
    ``fixed``: evaluate ``policy`` instead of maximising (exact policy evaluation).

    The same backup as :func:`_q_action` (a test checks that they agree), computed incrementally: per block
    of the outer memory axes, each action's successor index and observation probabilities from every user
    but the innermost axis are computed once; the innermost digit then adds one term."""
    C = offset.shape[0]
    N = axis_of.shape[1]
    D = succ.shape[1]
    A = act_next.shape[1]
    dig = np.zeros(N, dtype=np.int64)
    pr = np.zeros(8)
    base_idx = np.zeros(A, dtype=np.int64)
    base_pr = np.zeros((A, 8))
    last_dest = np.zeros(A, dtype=np.int64)
    delta = 0.0
    for c in range(C):
        nu = nU[c]
        ms = mem_size[c]
        na = n_actions[c]
        inner = D if nu > 0 else 1
        n_outer = ms // inner
        last = U[c, nu - 1] if nu > 0 else -1
        for xbits in range(1 << nH[c]):
            base = offset[c] + xbits * ms
            for ax in range(nu):
                dig[ax] = D - 1
            for outer in range(n_outer - 1, -1, -1):
                # every user but the innermost axis: fixed for this block
                for a in range(na):
                    c2 = act_next[c, a]
                    s = act_slots[c, a]
                    idx = offset[c2]
                    for i in range(N):
                        if i == last:
                            continue
                        ax = axis_of[c, i]
                        dest = act_dest[c, a, i]
                        if ax >= 0:
                            d = dig[ax]
                            if dest >= 0:
                                idx += succ[s, d] * dest
                            else:
                                base_pr[a, -1 - dest] = prob_active[i, d, s]
                        else:
                            x = (xbits >> hidx[c, i]) & 1
                            if dest >= 0:
                                idx += arrival_digit[x, s] * dest
                            else:
                                base_pr[a, -1 - dest] = prob_x[i, x, s]
                    base_idx[a] = idx
                    last_dest[a] = act_dest[c, a, last] if last >= 0 else 0
                for d_last in range(inner - 1, -1, -1):
                    st = base + outer * inner + d_last
                    best = -1e300
                    arg = 0
                    lo = 0
                    hi = na
                    if fixed:
                        lo = policy[st]
                        hi = lo + 1
                    for a in range(lo, hi):
                        c2 = act_next[c, a]
                        s = act_slots[c, a]
                        nh2 = nH[c2]
                        idx = base_idx[a]
                        for h in range(nh2):
                            pr[h] = base_pr[a, h]
                        if last >= 0:
                            dest = last_dest[a]
                            if dest >= 0:
                                idx += succ[s, d_last] * dest
                            else:
                                pr[-1 - dest] = prob_active[last, d_last, s]
                        ms2 = mem_size[c2]
                        if nh2 == 1:
                            ev = (1.0 - pr[0]) * V[idx] + pr[0] * V[idx + ms2]
                        elif nh2 == 2:
                            p0 = pr[0]
                            p1 = pr[1]
                            ev = ((1.0 - p1) * ((1.0 - p0) * V[idx] + p0 * V[idx + ms2])
                                  + p1 * ((1.0 - p0) * V[idx + 2 * ms2] + p0 * V[idx + 3 * ms2]))
                        else:
                            ev = 0.0
                            for y in range(1 << nh2):
                                w = 1.0
                                for h in range(nh2):
                                    w *= pr[h] if (y >> h) & 1 else 1.0 - pr[h]
                                ev += w * V[idx + y * ms2]
                        served = 0
                        both = xbits & act_stay[c, a]
                        while both:
                            served += both & 1
                            both >>= 1
                        qa = reward * served + gamma_pow[s] * ev
                        if qa > best + 1e-13:
                            best = qa
                            arg = a
                    if not fixed:
                        policy[st] = arg
                    change = abs(best - V[st])
                    if change > delta:
                        delta = change
                    V[st] = best
                # odometer over the outer axes: the digits of outer - 1
                ax = nu - 2
                while ax >= 0:
                    if dig[ax] > 0:
                        dig[ax] -= 1
                        break
                    dig[ax] = D - 1
                    ax -= 1
    return delta


@numba.njit(cache=True)
def _team_q_at(V, states, cs, xbits_arr, digs, offset, mem_size, nH, axis_of, hidx, n_actions, act_next,
               act_slots, act_stay, act_dest, succ, prob_active, arrival_digit, prob_x, reward, gamma_pow,
               out):  # pragma: no cover
    pr = np.zeros(8)
    for r in range(states.shape[0]):
        c = cs[r]
        for a in range(out.shape[1]):
            if a < n_actions[c]:
                out[r, a] = _q_action(V, c, a, xbits_arr[r], digs[r], offset, mem_size, nH, axis_of, hidx,
                                      act_next, act_slots, act_stay, act_dest, succ, prob_active, arrival_digit,
                                      prob_x, reward, gamma_pow, pr)
            else:
                out[r, a] = -np.inf


# ------------------------------------------------------------------------------------------ solution
@dataclass
class TeamSolution:
    """``V [n_states]`` and the greedy joint ``policy`` (index into the configuration's joint actions)."""

    space: TeamStateSpace
    gamma: float
    V: np.ndarray
    policy: np.ndarray
    sweeps: int
    error_bound: float
    solve_seconds: float
    method: str = "team_value_iteration"
    extras: dict = field(default_factory=dict)

    @property
    def memory_cap(self) -> int:
        return self.space.K

    @property
    def cap_error(self) -> float:
        return cap_error(self.space.world, self.space.K)

    def _args(self) -> tuple:
        s = self.space
        return (s.offset, s.mem_size, s.nH, s.nU, s.U, s.axis_of, s.hidx, s.n_actions, s.act_next, s.act_slots,
                s.act_stay, s.act_dest, s.single.succ, s.single.prob_active, s.single.arrival_digit, s.prob_x,
                float(s.world.reward), float(self.gamma) ** np.arange(s.single.n_max + 1))

    def value_stationary(self) -> float:
        """Optimal expected discounted team return from the standard start (covered users from ``b_H``)."""
        _, states, prob = self.space.start_state()
        return float((prob * self.V[states]).sum())

    def joint_actions(self, position: np.ndarray, remaining: np.ndarray, last_seen: np.ndarray,
                      k_since_seen: np.ndarray, table: np.ndarray | None = None) -> np.ndarray:
        """``[B, M]`` targets of the greedy joint action (or of ``table``'s) in the core's states."""
        s = self.space
        pol = self.policy if table is None else table
        st, c, order = s.state_index(position, remaining, last_seen, k_since_seen)
        a = np.where(st >= 0, pol[np.maximum(st, 0)], 0).astype(np.int64)
        per_uav = s.act_uav[c, a] * (st >= 0)[:, None]               # [B, M] action index in sorted order
        sorted_pos = np.take_along_axis(np.asarray(position, dtype=np.int64), order, axis=1)
        idx = np.maximum(per_uav - 1, 0)
        nb = s.single.neighbours[sorted_pos, np.minimum(idx, s.single.neighbours.shape[1] - 1)]
        sorted_target = np.where(per_uav == 0, sorted_pos, nb)
        out = np.empty_like(sorted_target)
        np.put_along_axis(out, order, sorted_target, axis=1)
        return out

    def q_values(self, position: np.ndarray, remaining: np.ndarray, last_seen: np.ndarray,
                 k_since_seen: np.ndarray) -> np.ndarray:
        """``[B, max joint actions]`` Q-values of the core's states (``-inf`` past a state's actions; NaN
        for copies with every UAV in flight)."""
        s = self.space
        st, c, _ = s.state_index(position, remaining, last_seen, k_since_seen)
        stored = st >= 0
        st = np.maximum(st, 0)
        digits = digit_of(last_seen, k_since_seen, s.K).astype(np.int64)
        digs = np.take_along_axis(digits, s.U[c], axis=1)
        xbits = (st - s.offset[c]) // s.mem_size[c]
        out = np.empty((st.shape[0], s.max_actions))
        a = self._args()
        _team_q_at(self.V, st, c, xbits, np.ascontiguousarray(digs), a[0], a[1], a[2], *a[5:], out)
        out[~stored] = np.nan
        return out


def team_memory_cap(world: WorldConfig, tolerance: float = TEAM_CAP_ERROR) -> int:
    """Smallest ``K`` (> every travel time) with ``cap_error = max_j |q_j - p_j|^K <= tolerance``."""
    from cw_marl.solvers.belief_mdp import memory_cap_for

    return memory_cap_for(world, tolerance)


def solve_team(world: WorldConfig, gamma: float, memory_cap: int, tolerance: float = 1e-6,
               max_sweeps: int = 100_000, memory_limit_bytes: float = DEFAULT_TEAM_MEMORY_BYTES,
               policy: np.ndarray | None = None, progress: bool = False,
               evaluation_sweeps: int = 0) -> TeamSolution:
    """Value iteration (or, with ``policy``, exact evaluation of that joint policy) on the team belief MDP.

    Stops when the contraction bound on the distance to the fixed point, measured on a maximising sweep, is
    below ``tolerance``. ``evaluation_sweeps > 0``: modified policy iteration, that many sweeps of the
    greedy policy (one action per state, cheaper) after each maximising sweep; the bound stays valid.
    """
    check_team_solvable(world, memory_cap, memory_limit_bytes)
    t0 = time.perf_counter()
    space = TeamStateSpace(world, memory_cap)
    V = np.zeros(space.n_states)
    fixed = policy is not None
    if fixed:
        pol = np.ascontiguousarray(policy, dtype=np.int16)
        if pol.shape != V.shape:
            raise ValueError(f"policy must have shape {V.shape} (one joint action per state), got {pol.shape}")
        n_act = np.repeat(space.n_actions, space.block)
        if ((pol < 0) | (pol >= n_act)).any():
            raise ValueError("policy holds joint action indices outside [0, joint actions of the state)")
    else:
        pol = np.zeros(space.n_states, dtype=np.int16)
    sol = TeamSolution(space, gamma, V, pol, 0, math.inf, 0.0,
                       "team_policy_evaluation" if fixed else "team_value_iteration")
    args = sol._args()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(desc="team value iteration", unit="sweep", leave=False, disable=None)
    factor = gamma / (1.0 - gamma)
    sweeps = 0
    bound = math.inf
    while sweeps < max_sweeps:
        delta = _team_sweep(V, pol, fixed, *args)
        sweeps += 1
        bound = factor * delta
        if not fixed and bound >= tolerance:
            for _ in range(evaluation_sweeps):
                _team_sweep(V, pol, True, *args)
            sol.extras["evaluation_sweeps"] = sol.extras.get("evaluation_sweeps", 0) + evaluation_sweeps
        if bar is not None:
            bar.set_postfix(bound=f"{bound:.2e}")
            bar.update()
        if bound < tolerance:
            break
    if bar is not None:
        bar.close()
    sol.sweeps = sweeps
    sol.error_bound = float(bound)
    sol.solve_seconds = time.perf_counter() - t0
    return sol
