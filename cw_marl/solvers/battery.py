"""The exact optimum of one UAV with a battery (and a finite mission) on a small graph.

The belief MDP of :mod:`cw_marl.solvers.belief_mdp` gains the battery left ``e`` (docs/theory.md section 8).
A decision slot in the air uses one unit, a flight of ``n`` slots ``n`` units, so a value ``i + 1`` slots
ahead is always a value at ``e - i - 1``: value iteration's backup (:func:`cw_marl.solvers.value_iteration.
_backup`) applies unchanged to the layers ``V(e - 1), V(e - 2), ...``. With ``d(z)`` the fewest slots from
``z`` to the base:

    Q_S(e, z, x, m) = R x + gamma E V(e - 1, z, x', m + 1)                       legal iff e - 1 >= d(z)
    Q_j(e, z, x, m) = gamma^n E V(e - n, j, x', m')                              legal iff e - n >= d(j)
    Q_L(e, b, x, m) = gamma^C [(1 - T_b^C(x)) V(E, b, 0, m + C) + T_b^C(x) V(E, b, 1, m + C)]   at the base b

(``E`` a full battery, ``C`` the recharge). ``V(e)`` reads only lower levels and ``V(E)`` (through a
landing), so one sweep over ``e = 0 .. E`` in increasing order is an exact backup given ``V(E)``: value
iteration is on ``V(E)`` alone, and the sweep is a ``gamma``-contraction, so the same stopping rule holds.

With a finite mission of ``T`` slots the values also carry the slots left ``t`` (docs/theory.md section 7):
a stay reads ``V^{t-1}(e - 1)``, a flight ``V^{t-n}(e - n)`` and a landing ``V^{t-C}(E)`` (zero past the
end), which is backward induction with no iteration.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numba
import numpy as np

from cw_marl.model.config import WorldConfig
from cw_marl.model.validation import ConfigError, check_int, check_real
from cw_marl.solvers.belief_mdp import BeliefStateSpace, cap_error, check_solvable, digit_of
from cw_marl.solvers.value_iteration import _backup, sweep_to_tolerance

#: the battery solver's worlds: at most this many users (the issue's N <= 4; the tables grow as E (2K-1)^(N-1))
MAX_BATTERY_USERS = 4
#: states per task of a layer's parallel loop
_CHUNK = 256


@numba.njit(cache=True, parallel=True)
def _battery_layer(layers, full, out, policy, e, base, to_base, land_index, land_prob, gamma_land, sp_digits, succ,
                   prob_active, arrival_digit, others, frame_stride, axis_stride, neighbours, degree, travel, p, q,
                   reward, gamma, gamma_pow):  # pragma: no cover - compiled
    """``V(e)`` into ``out [N, S, 2]`` and its best action into ``policy`` (0 stay, ``1 + a`` fly to
    ``neighbours[z, a]``, ``1 + max_degree`` land; -1 where no state with this battery is reachable).

    ``layers[i]``: the values ``i + 1`` slots ahead at battery ``e - i - 1``; ``full [N, S, 2]``: the values
    after a landing (a full battery, ``C`` slots ahead)."""
    N = out.shape[0]
    S = out.shape[1]
    land_code = neighbours.shape[1] + 1
    n_chunks = (S + _CHUNK - 1) // _CHUNK
    for z in range(N):
        for c in numba.prange(n_chunks):
            q_buf = np.empty((2, neighbours.shape[1] + 1))
            for flat in range(c * _CHUNK, min(S, (c + 1) * _CHUNK)):
                if e < to_base[z]:  # unreachable: no legal action led here
                    for x in range(2):
                        out[z, flat, x] = 0.0
                        policy[z, flat, x] = -1
                    continue
                _backup(layers, z, flat, sp_digits, succ, prob_active, arrival_digit, others, frame_stride,
                        axis_stride, neighbours, degree, travel, p, q, reward, gamma, gamma_pow, q_buf)
                for x in range(2):
                    best = -np.inf
                    arg = -1
                    if e - 1 >= to_base[z]:
                        best = q_buf[x, 0]
                        arg = 0
                    for ai in range(degree[z]):
                        j = neighbours[z, ai]
                        if e - travel[z, j] >= to_base[j] and q_buf[x, 1 + ai] > best:
                            best = q_buf[x, 1 + ai]
                            arg = 1 + ai
                    if z == base:
                        li = land_index[flat]
                        b = land_prob[x]
                        v = gamma_land * ((1.0 - b) * full[base, li, 0] + b * full[base, li, 1])
                        if v > best:
                            best = v
                            arg = land_code
                    out[z, flat, x] = best
                    policy[z, flat, x] = arg


@dataclass
class BatterySolution:
    """The optimum with a battery: ``V [E + 1, N, S, 2]`` by battery left, position, memory index and
    covered state, and its ``policy`` (same shape; 0 stay, ``1 + a`` move, :attr:`land_code` land, -1
    unreachable). With a finite mission, ``start_values[t]`` is the optimum from the standard start with
    ``t`` slots left and ``V``/``policy`` are those of ``t = T``; without one, ``start_values`` is empty."""

    space: BeliefStateSpace
    gamma: float
    V: np.ndarray
    policy: np.ndarray
    sweeps: int
    error_bound: float
    solve_seconds: float
    horizon: int | None = None
    start_values: np.ndarray | None = None

    @property
    def world(self) -> WorldConfig:
        return self.space.world

    @property
    def land_code(self) -> int:
        return self.space.neighbours.shape[1] + 1

    @property
    def memory_cap(self) -> int:
        return self.space.K

    @property
    def cap_error(self) -> float:
        return cap_error(self.world, self.space.K)

    def value_stationary(self, t: int | None = None) -> float:
        """From the standard start: a full battery, the UAV over its start user, ``x ~ b_H``; with a finite
        mission, ``t`` slots left (default ``T``)."""
        if self.horizon is not None:
            t = self.horizon if t is None else check_int("t", t, 0, self.horizon)
            return float(self.start_values[t])
        if t is not None:
            raise ValueError("t is for a finite mission; this solution has no horizon")
        z, flat = self.space.start_index()
        b = float(self.world.activity.b_H[z])
        full = self.world.battery_slots
        return float((1 - b) * self.V[full, z, flat, 0] + b * self.V[full, z, flat, 1])

    def actions(self, battery: np.ndarray, position: np.ndarray, covered: np.ndarray, last_seen: np.ndarray,
                k_since_seen: np.ndarray) -> np.ndarray:
        """Core actions (targets, :attr:`WorldConfig.land_action`) of hovering UAVs from the core's arrays."""
        s = self.space
        digits = digit_of(last_seen, k_since_seen, s.K)
        pos = np.asarray(position)
        flat = np.empty(pos.shape, dtype=np.int64)
        for z in range(self.world.n_users):
            sel = pos == z
            if sel.any():
                flat[sel] = s.memory_index(z, digits[sel])
        code = self.policy[np.asarray(battery), pos, flat, np.maximum(covered, 0)]
        if (code < 0).any():
            raise RuntimeError("the battery policy met a state it holds as unreachable (a core/solver mismatch)")
        land = code == self.land_code
        target = self.world.topology.action_targets[pos, np.where(land, 0, code)]
        return np.where(land, self.world.land_action, target)


def battery_bytes(world: WorldConfig, K: int, horizon: int | None = None) -> int:
    """Estimated peak memory of :func:`solve_battery`: the value tables by battery level (float64, with the
    finite mission's ring of past slots), the policy (int8) and the digit table."""
    from cw_marl.solvers.memory import belief_digits, memory_count

    N = world.n_users
    s_mem = memory_count(N, belief_digits(K))
    n_max = int(world.topology.travel.max())
    levels = int(world.battery_slots) + 1 + n_max
    rings = 1 if horizon is None else max(n_max, int(world.recharge_slots)) + 1
    return rings * levels * N * 2 * s_mem * 8 + levels * N * 2 * s_mem + s_mem * (N - 1) * 2


def check_battery_solvable(world: WorldConfig, K: int, memory_limit_bytes: float, horizon: int | None) -> None:
    if not world.has_battery:
        raise ConfigError("battery_slots must be set to solve with a battery (use cw_marl.solvers.value_iteration "
                          "or solve_mission without one)")
    if world.n_users > MAX_BATTERY_USERS:
        raise ConfigError(f"n_users={world.n_users} is too large for the exact battery solver (at most "
                          f"{MAX_BATTERY_USERS}): its tables grow with the battery times (2K - 1)^(N - 1)")
    check_solvable(world, K, math.inf)
    need = battery_bytes(world, K, horizon)
    if need > memory_limit_bytes:
        raise ConfigError(f"battery_slots={world.battery_slots}, memory_cap={K} on {world.n_users} users needs about "
                          f"{need / 2**30:.1f} GiB, over the limit of {memory_limit_bytes / 2**30:.1f} GiB: lower "
                          "--memory-cap or --battery-slots")


class _Tables:
    """What every layer needs: the belief MDP's tables, the distances to the base and the landing's
    successor memory and take-off belief."""

    def __init__(self, world: WorldConfig, K: int, gamma: float):
        self.space = s = BeliefStateSpace(world, K)
        act = world.activity
        C = int(world.recharge_slots)
        self.base = int(world.base)
        self.to_base = np.ascontiguousarray(world.slots_to_base())
        d = np.arange(s.D)
        k = d // 2 + 1
        u = d % 2
        succ_c = np.where((d == s.stationary) | (k + C >= K), s.stationary, 2 * (k + C - 1) + u)
        self.land_index = np.ascontiguousarray((succ_c[s.digits.astype(np.int64)] * s.axis_stride).sum(axis=1))
        self.land_prob = act.forward(np.array([0.0, 1.0]), C, user=self.base)
        self.gamma_land = float(gamma) ** C
        self.args = (s.digits, s.succ, s.prob_active, s.arrival_digit, s.others, s.frame_stride, s.axis_stride,
                     s.neighbours, s.degree, s.travel, act.p, act.q, float(world.reward), float(gamma),
                     float(gamma) ** np.arange(s.n_max + 1))

    def layer(self, layers, full, out, policy, e) -> None:
        _battery_layer(layers, full, out, policy, e, self.base, self.to_base, self.land_index, self.land_prob,
                       self.gamma_land, *self.args)


def solve_battery(world: WorldConfig, gamma: float, memory_cap: int, horizon: int | None = None,
                  tolerance: float = 1e-9, max_sweeps: int = 100_000, memory_limit_bytes: float = 8 * 2**30,
                  progress: bool = False) -> BatterySolution:
    """The optimum of ``world`` (one UAV, a battery, ``n_users <= 4``) on the belief MDP capped at
    ``memory_cap``; ``horizon`` (default: the world's own, None: endless) solves the finite mission by
    backward induction instead of value iteration to ``tolerance``."""
    horizon = world.horizon if horizon is None else check_int("horizon", horizon, 1)
    check_real("gamma", gamma, 0.0, 1.0, low_open=True, high_open=True)
    check_battery_solvable(world, memory_cap, memory_limit_bytes, horizon)
    t0 = time.perf_counter()
    tab = _Tables(world, memory_cap, gamma)
    s = tab.space
    N, S, E, pad = world.n_users, s.s_mem, int(world.battery_slots), s.n_max
    if horizon is not None:
        return _backward(world, tab, gamma, horizon, progress, t0)
    # level e lives at W[e + pad]; the pad levels below 0 are read only by illegal actions
    W = np.zeros((E + 1 + pad, N, S, 2))
    policy = np.full((E + 1, N, S, 2), -1, dtype=np.int8)
    out = np.empty((N, S, 2))

    def sweep() -> float:
        full = W[E + pad].copy()
        delta = 0.0
        for e in range(E + 1):
            layers = W[e + pad - 1::-1][:s.n_max]  # V(e - 1), V(e - 2), ...: a view, newest first
            tab.layer(layers, full, out, policy[e], e)
            delta = max(delta, float(np.abs(out - W[e + pad]).max()))
            W[e + pad] = out
        return delta

    sweeps, bound = sweep_to_tolerance(sweep, gamma, tolerance, max_sweeps, progress, "battery value iteration")
    return BatterySolution(s, float(gamma), W[pad:].copy(), policy, sweeps, bound, time.perf_counter() - t0)


def _backward(world: WorldConfig, tab: _Tables, gamma: float, horizon: int, progress: bool,
              t0: float) -> BatterySolution:
    """Backward induction over the slots left: ``V^t(e)`` from ``V^{t-1-i}(e-1-i)`` and ``V^{t-C}(E)``."""
    s = tab.space
    N, S, E, pad = world.n_users, s.s_mem, int(world.battery_slots), s.n_max
    C = int(world.recharge_slots)
    R = max(s.n_max, C) + 1  # the ring of slots kept: t, t - 1, ..., t - R + 1
    ring = np.zeros((R, E + 1 + pad, N, S, 2))
    zero = np.zeros((N, S, 2))
    policy = np.full((E + 1, N, S, 2), -1, dtype=np.int8)
    out = np.empty((N, S, 2))
    layers = np.empty((s.n_max, N, S, 2))
    z0, f0 = s.start_index()
    b0 = float(world.activity.b_H[z0])
    start = np.zeros(horizon + 1)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=horizon, desc="battery backward induction", unit="slot", leave=False, disable=None)
    for t in range(1, horizon + 1):
        now = ring[t % R]
        full = ring[(t - C) % R, E + pad] if t - C >= 1 else zero
        for e in range(E + 1):
            for i in range(s.n_max):  # i + 1 slots ahead: V^{t-1-i}(e - 1 - i), zero past the end
                layers[i] = ring[(t - 1 - i) % R, e + pad - 1 - i] if t - 1 - i >= 1 else 0.0
            tab.layer(layers, full, out, policy[e], e)
            now[e + pad] = out
        start[t] = (1 - b0) * now[E + pad, z0, f0, 0] + b0 * now[E + pad, z0, f0, 1]
        if bar is not None:
            bar.update()
    if bar is not None:
        bar.close()
    V = ring[horizon % R, pad:].copy()
    return BatterySolution(s, float(gamma), V, policy, 0, 0.0, time.perf_counter() - t0, int(horizon), start)
