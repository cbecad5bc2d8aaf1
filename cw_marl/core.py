"""The batched dynamics core: ``B`` environment copies x ``N`` users x ``M`` UAVs, one slot per step.

This module is the only place the transition rules live; every adapter, solver check and evaluator calls it.

Timing of one slot ``t`` (Section 2.2):

1. Each UAV hovering over user ``z`` has observed ``x_t`` of ``z``. Its action is a target user: ``z``
   (stay) or a neighbour ``j`` (move). A UAV in flight must "continue": its action is its target.
2. Reward (eq. 6): ``R`` to a UAV that stays over an active user. If several UAVs stay over the same active
   user, the user is served once and the UAV with the lowest index gets ``R`` (the others get 0).
3. A move toward ``j`` over an edge of ``n`` slots starts now: slots ``t .. t+n-1`` carry no reward and,
   after ``t``, no observation; the UAV hovers over ``j`` from slot ``t + n`` on.
4. Users' chains advance to ``t + 1`` (``P(0->1) = p_j``, ``P(1->1) = q_j``).
5. Memory: every UAV's ``k_since_seen`` grows by one for users it has seen; a hovering UAV then observes
   its covered user (``last_seen = x_{t+1}``, ``k_since_seen = 0``). ``-1`` in both means "never observed".
   With ``share_observations`` the memories are then merged: every UAV's ``(last_seen, k_since_seen)`` of
   each user becomes the most recent observation of that user by any UAV (one team memory).

Randomness: each copy has its own SplitMix64 stream, seeded at reset by one raw 64-bit draw from a
``numpy.random.Generator`` (so the PettingZoo adapter can use its ``np_random``). A copy's users' states
depend only on its seed and its slot count, never on the actions or on other copies: policies evaluated
with one seed see the same user trajectories, and slot-level and decision-level stepping agree. A numba
kernel does all the per-slot work (numpy alone measured ~17M env-slots/s here, below the 20M target).
Throughput on this 2-core machine (``cw-marl bench env``): see ``docs/PERFORMANCE.md``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from types import SimpleNamespace

import numba
import numpy as np

from cw_marl.model.config import WorldConfig

NEVER = -1  # last_seen / k_since_seen value for a user a UAV has never observed


@numba.njit(cache=True)
def _first_illegal(actions, position, remaining, legal):  # pragma: no cover - compiled
    """Index ``b * M + m`` of the first illegal action, or -1."""
    B, M = actions.shape
    N = legal.shape[0]
    for b in range(B):
        for m in range(M):
            a = actions[b, m]
            if remaining[b, m] > 0:
                if a != position[b, m]:
                    return b * M + m
            elif a < 0 or a >= N or legal[position[b, m], a] == 0:
                return b * M + m
    return -1


@numba.njit(cache=True)
def _first_illegal_battery(actions, position, remaining, charging, battery, legal, travel, to_base,
                           base):  # pragma: no cover - compiled
    """:func:`_first_illegal` on a battery world: charging, only the landing action ``N`` continues; in
    flight, only the target; hovering, a stay or a move only if the base stays in reach afterwards, and
    landing only at the base."""
    B, M = actions.shape
    N = legal.shape[0]
    for b in range(B):
        for m in range(M):
            a = actions[b, m]
            z = position[b, m]
            if charging[b, m] != 0:
                if a != N:
                    return b * M + m
            elif remaining[b, m] > 0:
                if a != z:
                    return b * M + m
            elif a == N:
                if z != base:
                    return b * M + m
            elif a < 0 or a > N or legal[z, a] == 0:
                return b * M + m
            elif battery[b, m] - (1 if a == z else travel[z, a]) < to_base[a]:
                return b * M + m
    return -1


@numba.njit(inline="always")
def _splitmix64(state):  # pragma: no cover - compiled
    """One SplitMix64 step: returns (new state, 53-bit uniform in [0, 1))."""
    state = state + np.uint64(0x9E3779B97F4A7C15)
    z = state
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    # the top 53 bits as a signed integer convert to float in one instruction (unsigned ones do not)
    return state, np.int64(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


def stable_id(dispatcher, name: str) -> None:
    """Give a numba dispatcher a fixed id, so that the kernels that close over it pickle alike in every
    process and their disk cache hits (numba keys a closure's cache on its pickled cells; a dispatcher
    pickles with an id that is otherwise random per process)."""
    try:
        dispatcher._set_uuid(name)
    except (AttributeError, AssertionError):  # another numba, or an id already drawn: compile per process
        pass


stable_id(_splitmix64, "cw_marl.core._splitmix64")
# referenced by a closure of transition_kernels (first_illegal), so pickled into its kernels' cache keys
stable_id(_first_illegal, "cw_marl.core._first_illegal")
stable_id(_first_illegal_battery, "cw_marl.core._first_illegal_battery")


@functools.cache
def transition_kernels(n_users: int, n_uavs: int, share_observations: bool = False,
                       battery: bool = False) -> SimpleNamespace:
    """The transition rules compiled for ``n_users`` users and ``n_uavs`` UAVs.

    ``N``, ``M``, ``share_observations`` (one team memory, step 5) and ``battery`` (the battery rules,
    :class:`BatchedCore`) are compile-time constants of the returned kernels: numba then unrolls the tiny
    per-user and per-UAV loops, which measured 2.5x faster than loops with run-time bounds, and a world
    without a battery runs none of its code. Each ``(N, M, share, battery)`` compiles once and is cached on
    disk (its
    dispatchers get fixed ids: :func:`stable_id`). Returns
    ``advance_copy`` (one copy, one slot: *the* rules, also called by the tabular learner's fused kernel),
    ``step`` (validate, then advance every active copy one slot), ``decision`` (one UAV: advance each copy
    through one whole decision) and ``initial`` (first states).
    """
    N = int(n_users)
    M = int(n_uavs)
    SHARE = bool(share_observations) and M > 1
    BATTERY = bool(battery)

    @numba.njit(inline="always")
    def advance_copy(b, actions, rng_state, user_state, position, origin, remaining, edge_slots, last_seen,
                     k_since_seen, covered, slot, p, q, travel, reward, uav_reward, user_service, charging,
                     battery_left, battery_full, recharge_slots):  # pragma: no cover
        """The transition rules: advance copy ``b`` one slot under legal ``actions[b]``.

        ``rng_state`` seeds the copy's SplitMix64 stream for this slot; the advanced state is returned so a
        caller (the tabular learner's fused kernel) can keep drawing from the same stream. With the battery
        rules, landing (action ``N``) is a "flight" of ``recharge_slots`` slots from the base to itself that
        uses no battery and ends with a full one; every other slot uses one unit.
        """
        for j in range(N):
            user_service[b, j] = 0.0
        # 1-3: rewards and departures, decided on the state of slot t (branch-light: outcomes are random)
        for m in range(M):
            uav_reward[b, m] = 0.0
            if remaining[b, m] > 0:
                continue
            z = position[b, m]
            a = actions[b, m]
            if a == z:
                served = (user_state[b, z] == 1) & (user_service[b, z] == 0.0)
                r = reward * served
                uav_reward[b, m] = r
                user_service[b, z] += r
            elif BATTERY and a == N:
                charging[b, m] = 1
                origin[b, m] = z
                remaining[b, m] = recharge_slots
                edge_slots[b, m] = recharge_slots
            else:
                n = travel[z, a]
                origin[b, m] = z
                position[b, m] = a
                remaining[b, m] = n
                edge_slots[b, m] = n
        # 4: users' chains advance to t + 1: P(active next) = p + (q - p) x
        state = rng_state
        for j in range(N):
            state, u = _splitmix64(state)
            threshold = p[j] + (q[j] - p[j]) * user_state[b, j]
            user_state[b, j] = u < threshold
        # 5: flight progress and memory
        for m in range(M):
            if BATTERY:
                battery_left[b, m] -= 1 - charging[b, m]
            flying = remaining[b, m] > 0
            remaining[b, m] -= flying
            for j in range(N):
                k = k_since_seen[b, m, j]
                k_since_seen[b, m, j] = k + (k >= 0)
            if remaining[b, m] == 0:
                if BATTERY and charging[b, m] != 0:
                    charging[b, m] = 0
                    battery_left[b, m] = battery_full
                z = position[b, m]
                origin[b, m] = z
                x = user_state[b, z]
                last_seen[b, m, z] = x
                k_since_seen[b, m, z] = 0
                covered[b, m] = x
            else:
                covered[b, m] = -1
        if SHARE:  # one team memory: each user's most recent observation by any UAV, for every UAV
            for j in range(N):
                best = 0
                best_k = k_since_seen[b, 0, j]
                for m in range(1, M):
                    k = k_since_seen[b, m, j]
                    if k >= 0 and (best_k < 0 or k < best_k):
                        best = m
                        best_k = k
                u = last_seen[b, best, j]
                for m in range(M):
                    last_seen[b, m, j] = u
                    k_since_seen[b, m, j] = best_k
        slot[b] += 1
        return state

    stable_id(advance_copy, f"cw_marl.core.advance_copy[{N},{M},{SHARE},{BATTERY}]")

    @numba.njit(inline="always")
    def first_illegal(actions, position, remaining, legal, travel, charging, battery_left, to_base,
                      base):  # pragma: no cover - compiled
        if BATTERY:
            return _first_illegal_battery(actions, position, remaining, charging, battery_left, legal, travel,
                                          to_base, base)
        return _first_illegal(actions, position, remaining, legal)

    stable_id(first_illegal, f"cw_marl.core.first_illegal[{N},{M},{SHARE},{BATTERY}]")

    @numba.njit(cache=True)
    def step_kernel(actions, stream, user_state, position, origin, remaining, edge_slots, last_seen,
                    k_since_seen, covered, slot, p, q, travel, legal, reward, uav_reward,
                    user_service, charging, battery_left, to_base, base, battery_full,
                    recharge_slots, horizon):  # pragma: no cover
        """Validate every action first (returns the flat index of the first illegal one, changing nothing),
        then advance every copy one slot on its own random stream and return -1."""
        bad = first_illegal(actions, position, remaining, legal, travel, charging, battery_left, to_base, base)
        if bad >= 0:
            return bad
        for b in range(user_state.shape[0]):
            stream[b] = advance_copy(b, actions, stream[b], user_state, position, origin, remaining, edge_slots,
                                     last_seen, k_since_seen, covered, slot, p, q, travel, reward, uav_reward,
                                     user_service, charging, battery_left, battery_full, recharge_slots)
        return -1

    @numba.njit(cache=True)
    def decision_kernel(actions, stream, user_state, position, origin, remaining, edge_slots, last_seen,
                        k_since_seen, covered, slot, p, q, travel, legal, reward, uav_reward, user_service,
                        charging, battery_left, to_base, base, battery_full, recharge_slots, horizon,
                        slots_out):  # pragma: no cover
        """One decision per copy (one UAV): the slot of the action, then the rest of a flight or recharge,
        cut at the mission's end (``horizon`` slots; 0: none). Returns the first illegal action's index or
        -1; ``slots_out[b]`` gets the slots the decision took (1, n, the recharge, or fewer at the end)."""
        bad = first_illegal(actions, position, remaining, legal, travel, charging, battery_left, to_base, base)
        if bad >= 0:
            return bad
        for b in range(user_state.shape[0]):
            state = advance_copy(b, actions, stream[b], user_state, position, origin, remaining, edge_slots,
                                 last_seen, k_since_seen, covered, slot, p, q, travel, reward, uav_reward,
                                 user_service, charging, battery_left, battery_full, recharge_slots)
            r = uav_reward[b, 0]
            n = 1
            while remaining[b, 0] > 0 and (horizon == 0 or slot[b] < horizon):
                actions[b, 0] = N if (BATTERY and charging[b, 0] != 0) else position[b, 0]
                state = advance_copy(b, actions, state, user_state, position, origin, remaining, edge_slots,
                                     last_seen, k_since_seen, covered, slot, p, q, travel, reward, uav_reward,
                                     user_service, charging, battery_left, battery_full, recharge_slots)
                n += 1
            uav_reward[b, 0] = r
            stream[b] = state
            slots_out[b] = n
        return -1

    @numba.njit(cache=True)
    def initial_kernel(stream, selected, b_h, user_state):  # pragma: no cover - compiled
        """Seeded streams of the selected copies draw their users' first states from ``b_H``."""
        for b in range(user_state.shape[0]):
            if selected[b]:
                state = stream[b]
                for j in range(N):
                    state, u = _splitmix64(state)
                    user_state[b, j] = u < b_h[j]
                stream[b] = state

    return SimpleNamespace(advance_copy=advance_copy, step=step_kernel, decision=decision_kernel,
                           initial=initial_kernel)


@numba.njit(cache=True)
def _mask_kernel(position, remaining, legal, out):  # pragma: no cover - compiled
    B, M = position.shape
    N = legal.shape[0]
    for b in range(B):
        for m in range(M):
            z = position[b, m]
            flying = remaining[b, m] > 0
            for j in range(N):
                out[b, m, j] = (j == z) if flying else legal[z, j]


@numba.njit(cache=True)
def _battery_mask_kernel(position, remaining, charging, battery, legal, travel, to_base, base,
                         out):  # pragma: no cover - compiled
    """``out [B, M, N + 1]``: :func:`_first_illegal_battery`'s legal actions."""
    B, M = position.shape
    N = legal.shape[0]
    for b in range(B):
        for m in range(M):
            z = position[b, m]
            hovering = remaining[b, m] == 0
            for j in range(N):
                if not hovering:
                    out[b, m, j] = (j == z) and charging[b, m] == 0
                else:
                    cost = 1 if j == z else travel[z, j]
                    out[b, m, j] = legal[z, j] != 0 and battery[b, m] - cost >= to_base[j]
            out[b, m, N] = charging[b, m] != 0 or (hovering and z == base)


@numba.njit(cache=True)
def _mission_observe_kernel(charging, remaining, battery, slot, horizon, out, o_flight, o_arrival, o_slots_left,
                            o_battery, o_recharge):  # pragma: no cover - compiled
    """The mission block of a finite-mission or battery observation (:class:`ObservationLayout`; offset -1:
    no such entry). A charging UAV reads as over the base in the local block, not in flight."""
    B, M = remaining.shape
    for b in range(B):
        for m in range(M):
            if o_slots_left >= 0:
                out[b, m, o_slots_left] = horizon - slot[b]
            if o_battery >= 0:
                c = charging[b, m] != 0
                out[b, m, o_battery] = battery[b, m]
                out[b, m, o_recharge] = remaining[b, m] if c else 0.0
                if c:
                    out[b, m, o_flight] = 0.0
                    out[b, m, o_arrival] = 0.0


@numba.njit(cache=True)
def _observe_kernel(position, remaining, covered, last_seen, k_since_seen, memory, out, o_flight, o_slots, o_active,
                    o_seen, o_last, o_k):  # pragma: no cover
    """Fill ``out [B, M, D]`` at the offsets of an :class:`ObservationLayout` (the one-hot position at 0)."""
    B, M = position.shape
    N = last_seen.shape[2]
    for b in range(B):
        for m in range(M):
            z = position[b, m]
            for j in range(N):
                out[b, m, j] = 1.0 if j == z else 0.0
            flying = remaining[b, m] > 0
            out[b, m, o_flight] = 1.0 if flying else 0.0
            out[b, m, o_slots] = remaining[b, m]
            out[b, m, o_active] = 1.0 if covered[b, m] == 1 else 0.0
            if memory:
                for j in range(N):
                    k = k_since_seen[b, m, j]
                    seen = k >= 0
                    out[b, m, o_seen + j] = 1.0 if seen else 0.0
                    out[b, m, o_last + j] = last_seen[b, m, j] if seen else 0.0
                    out[b, m, o_k + j] = k if seen else 0.0


#: the core's attributes the step and decision kernels take after ``(actions, stream)``, in their order
_STATE_ARGS = ("user_state", "position", "origin", "remaining", "edge_slots", "last_seen", "k_since_seen", "covered",
               "slot", "_p", "_q", "_travel", "_legal", "_reward32", "_uav_reward", "_user_service", "charging",
               "battery", "_to_base", "_base", "_battery_full", "_recharge_slots", "_horizon")
_KERNEL_ARRAYS = frozenset((*_STATE_ARGS, "stream"))


def _compiled_entry(dispatcher, args: tuple):
    """The compiled overload ``dispatcher`` chose for arguments of exactly these numba types, called without
    the dispatcher's per-call type resolution (~0.7 us of 18 arguments, a tenth of a PettingZoo slot).

    Safe only for arguments of the same types: :meth:`BatchedCore.advance` passes its own arrays (fixed
    dtypes, replaced only through ``__setattr__``, which drops this entry) and actions it made int64 and
    C-contiguous. Falls back to the dispatcher where the overload is not found.
    """
    compiled = getattr(dispatcher, "overloads", {}).get(tuple(numba.typeof(a) for a in args))
    entry = getattr(compiled, "entry_point", None)  # numba internals: absent in another version -> dispatcher
    return dispatcher if entry is None else entry


@dataclass
class StepResult:
    """What one slot produced: ``uav_reward [B, M]`` and ``user_service [B, N]`` (float32)."""

    uav_reward: np.ndarray
    user_service: np.ndarray


class BatchedCore:
    """State of ``batch_size`` copies of one world, advanced in place by :meth:`step`.

    State arrays (batch dimension first):

    - ``user_state [B, N]`` int8: ``x`` of every user in the current slot (hidden from the UAVs);
    - ``position [B, M]``: the user a UAV hovers over, or its flight target while in flight;
    - ``origin [B, M]``: the user it left (equal to ``position`` while hovering);
    - ``remaining [B, M]``: slots until arrival (0 = hovering); ``edge_slots [B, M]``: length of the flight;
    - ``last_seen [B, M, N]`` int8 and ``k_since_seen [B, M, N]`` int32: each UAV's memory ``(u, k)``
      of each user, ``-1`` = never observed;
    - ``covered [B, M]`` int8: state of the user under each hovering UAV (what it observes), -1 in flight;
    - ``slot [B]``: slots since reset;
    - ``battery [B, M]``: slots of flight or hover left in each UAV's battery (``battery_slots`` at reset;
      ``battery_slots`` on a world without a battery, where it never changes); ``charging [B, M]`` int8: 1
      while a UAV recharges at the base, ``remaining`` then counts the recharge's slots left.

    A battery world (``WorldConfig.battery_slots``) follows the rules of docs/model.md, "A battery and a
    charging base": each slot in the air, hovering or flying, uses one unit; action ``N`` at the base lands
    for ``recharge_slots`` slots (no service, no observation; then a full battery and the base user
    observed, as on arrival); while charging the only legal action is ``N``. A hovering UAV's stay or move
    is legal only if the battery left afterwards reaches the base. A finite mission (``horizon``) changes
    no rule: adapters end the episode at slot ``horizon`` and the observation shows the slots left.
    """

    def __init__(self, world: WorldConfig, batch_size: int, rng: np.random.Generator | None = None):
        if batch_size < 1:
            raise ValueError(f"batch_size must be an integer >= 1, got {batch_size}")
        self._args: tuple | None = None  # the kernels' state arguments, cached (rebuilt if an array is replaced)
        self._step_entry = None  # the step kernel's compiled overload for exactly these argument types
        self.world = world
        self.batch_size = B = int(batch_size)
        N, M = world.n_users, world.n_uavs
        self.rng = rng if rng is not None else np.random.default_rng()
        self._action_shape = (B, M)
        self._action_buffer = np.zeros((B, M), dtype=np.int64)
        self._kernels = transition_kernels(N, M, world.share_observations, world.has_battery)
        self._reward32 = np.float32(world.reward)
        self._p = np.ascontiguousarray(world.activity.p)
        self._q = np.ascontiguousarray(world.activity.q)
        self._travel = np.ascontiguousarray(world.topology.travel)
        self._legal = np.ascontiguousarray(world.topology.stay_or_neighbour)
        self.user_state = np.zeros((B, N), dtype=np.int8)
        self.position = np.zeros((B, M), dtype=np.int64)
        self.origin = np.zeros((B, M), dtype=np.int64)
        self.remaining = np.zeros((B, M), dtype=np.int64)
        self.edge_slots = np.zeros((B, M), dtype=np.int64)
        self.last_seen = np.full((B, M, N), NEVER, dtype=np.int8)
        self.k_since_seen = np.full((B, M, N), NEVER, dtype=np.int32)
        self.covered = np.full((B, M), -1, dtype=np.int8)
        self.stream = np.zeros(B, dtype=np.uint64)  # each copy's SplitMix64 state
        self._slots = np.zeros(B, dtype=np.int64)
        self.slot = np.zeros(B, dtype=np.int64)
        self._uav_reward = np.zeros((B, M), dtype=np.float32)
        self._user_service = np.zeros((B, N), dtype=np.float32)
        self._to_base = np.ascontiguousarray(world.slots_to_base())
        self._base = int(world.base or 0)
        self._battery_full = int(world.battery_slots or 0)
        self._recharge_slots = int(world.recharge_slots or 0)
        self._horizon = int(world.horizon or 0)
        self.battery = np.full((B, M), self._battery_full, dtype=np.int64)
        self.charging = np.zeros((B, M), dtype=np.int8)
        self.reset()

    @property
    def rng(self) -> np.random.Generator:
        """The generator behind the users' chains (assign a new one to reseed)."""
        return self._rng

    @rng.setter
    def rng(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._raw = rng.bit_generator.random_raw

    # ------------------------------------------------------------------ reset
    def reset(self, mask: np.ndarray | None = None, user_state: np.ndarray | None = None,
              position: np.ndarray | None = None) -> None:
        """Standard start for the copies in ``mask`` (all if None).

        Slot 0, UAV ``m`` over user ``floor(m N / M)``, users drawn from ``b_H`` (eq. 5), no memory but the
        covered users (each UAV's own; with ``share_observations`` every UAV knows every covered user).
        Each reset copy gets a fresh 64-bit seed from :attr:`rng` for its own SplitMix64 stream, from which
        its users' first states and all later transitions are drawn. ``user_state`` (``[B, N]`` of 0/1)
        overrides the first states, e.g. for evaluators that start from a given belief. ``position``
        (``[B, M]`` users) overrides where the UAVs start, e.g. exploring starts in training
        (``DQNConfig.random_start``); the users' draws do not depend on it.
        """
        B, N, M = self.batch_size, self.world.n_users, self.world.n_uavs
        sel = np.ones(B, dtype=bool) if mask is None else np.asarray(mask, dtype=bool).reshape(B)
        seeds = self._raw(B)  # B draws whatever the mask: the Generator's stream does not depend on it
        self.stream[sel] = seeds[sel]
        drawn = self.user_state.copy()
        self._kernels.initial(self.stream, sel, self.world.activity.b_H, drawn)
        if user_state is not None:
            drawn = np.asarray(user_state, dtype=np.int8).reshape(B, N)
        if position is None:
            start = np.broadcast_to(self.world.start_positions(), (B, M))
        else:
            start = np.asarray(position).reshape(B, M)
            if not np.issubdtype(start.dtype, np.integer) or start.min() < 0 or start.max() >= N:
                raise ValueError(f"position must be users 0..{N - 1}, got {position!r}")
            if self.world.has_battery and (self._to_base[start[sel]] > self._battery_full).any():
                raise ValueError(f"position: a start farther than battery_slots={self._battery_full} from the base "
                                 f"(user {self._base}) would strand the UAV")
        st, first = start[sel], drawn[sel]                # [S, M] start users, [S, N] first states
        rows = np.arange(st.shape[0])[:, None]
        seen_states = first[rows, st]                     # [S, M] the covered users' first states
        self.user_state[sel] = first
        self.position[sel] = st
        self.origin[sel] = st
        self.remaining[sel] = 0
        self.edge_slots[sel] = 0
        self.slot[sel] = 0
        last = np.full((st.shape[0], M, N), NEVER, dtype=np.int8)
        k = np.full(last.shape, NEVER, dtype=np.int32)
        if self.world.share_observations:  # one team memory: every UAV knows every covered user
            r3, m3 = rows[:, :, None], np.arange(M)[None, :, None]
            last[r3, m3, st[:, None, :]] = seen_states[:, None, :]
            k[r3, m3, st[:, None, :]] = 0
        else:
            m_idx = np.arange(M)[None, :]
            last[rows, m_idx, st] = seen_states
            k[rows, m_idx, st] = 0
        self.last_seen[sel] = last
        self.k_since_seen[sel] = k
        self.covered[sel] = seen_states
        self.battery[sel] = self._battery_full
        self.charging[sel] = 0

    # ------------------------------------------------------------------- step
    def action_mask(self) -> np.ndarray:
        """``[B, M, A]`` int8: legal actions, ``A = world.n_actions``. Hovering: stay or a neighbour; in
        flight: only the target. On a battery world (``A = N + 1``) only the stays and moves that keep the
        base in reach, landing (action ``N``) at the base, and while charging only ``N``."""
        out = np.empty((self.batch_size, self.world.n_uavs, self.world.n_actions), dtype=np.int8)
        if self.world.has_battery:
            _battery_mask_kernel(self.position, self.remaining, self.charging, self.battery, self._legal,
                                 self._travel, self._to_base, self._base, out)
        else:
            _mask_kernel(self.position, self.remaining, self._legal, out)
        return out

    def terminated(self) -> np.ndarray:
        """``[B]`` bool: the copies whose mission has ended (slot ``horizon`` reached; never without one)."""
        if not self._horizon:
            return np.zeros(self.batch_size, dtype=bool)
        return self.slot >= self._horizon

    def step(self, actions: np.ndarray) -> StepResult:
        """Advance every copy one slot. ``actions [B, M]``: the target user of each UAV.

        Raises ``ValueError`` (and changes nothing) if any action is outside its action mask.
        """
        self.advance(actions)
        return StepResult(self._uav_reward.copy(), self._user_service.copy())

    def advance(self, actions: np.ndarray | None = None) -> None:
        """:meth:`step` without copying what the slot produced: it stays readable in :attr:`last_uav_reward`
        and :attr:`last_user_service` until the next slot (for per-slot adapters such as the PettingZoo env).

        ``actions=None`` steps with the targets written into :attr:`action_buffer` (no conversion: the
        per-slot adapters' path)."""
        if actions is None:
            actions = self._action_buffer
        else:
            actions = np.asarray(actions)
            if actions.dtype != np.int64 or actions.shape != self._action_shape or not actions.flags.c_contiguous:
                actions = np.ascontiguousarray(actions, dtype=np.int64).reshape(self._action_shape)
        args = self._state_args()
        step = self._step_entry
        if step is None:  # first slot on these arrays: the dispatcher picks (compiles or loads) the overload
            bad = self._kernels.step(actions, self.stream, *args)
            self._step_entry = _compiled_entry(self._kernels.step, (actions, self.stream, *args))
        else:
            bad = step(actions, self.stream, *args)
        if bad >= 0:
            self._raise_if_illegal(bad, actions)

    @property
    def action_buffer(self) -> np.ndarray:
        """``[B, M]`` int64 targets that :meth:`advance` steps with when called without actions (the core's
        own buffer: write into it, do not replace it)."""
        return self._action_buffer

    def __setattr__(self, name: str, value) -> None:
        object.__setattr__(self, name, value)
        if name in _KERNEL_ARRAYS:  # a state array replaced: the cached argument tuple and entry are stale
            object.__setattr__(self, "_args", None)
            object.__setattr__(self, "_step_entry", None)

    @property
    def last_uav_reward(self) -> np.ndarray:
        """``[B, M]`` float32 rewards of the last slot: the core's own buffer, overwritten by the next slot
        (copy it to keep it; do not write to it)."""
        return self._uav_reward

    @property
    def last_user_service(self) -> np.ndarray:
        """``[B, N]`` float32 service of each user in the last slot: the core's own buffer, overwritten by
        the next slot (copy it to keep it; do not write to it)."""
        return self._user_service

    def step_decision(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One UAV: advance each copy through one whole decision (the action's slot and, for a move, the
        flight; for a landing, the recharge). Returns ``(uav_reward [B], slots [B])``: the decision's reward
        (only a stay earns one) and the slots it took, 1, the edge's ``n`` or ``recharge_slots``, for
        ``gamma ** slots`` discounting (eq. 12); a finite mission cuts a decision at its end."""
        if self.world.n_uavs != 1:
            raise ValueError(f"decision-level steps need n_uavs = 1 (got {self.world.n_uavs}): with several "
                             "UAVs decisions fall in different slots")
        actions = np.ascontiguousarray(actions, dtype=np.int64).reshape(self._action_shape).copy()
        bad = self._kernels.decision(actions, self.stream, *self._state_args(), self._slots)
        self._raise_if_illegal(bad, actions)
        return self._uav_reward[:, 0].copy(), self._slots.copy()

    def _state_args(self) -> tuple:
        """The kernels' :data:`_STATE_ARGS`, cached until one of them (or ``stream``) is assigned anew."""
        if self._args is None:
            self._args = tuple(getattr(self, name) for name in _STATE_ARGS)
        return self._args

    def _raise_if_illegal(self, bad: int, actions: np.ndarray) -> None:
        if bad >= 0:
            b, m = divmod(int(bad), self.world.n_uavs)
            legal = np.flatnonzero(self.action_mask()[b, m]).tolist()
            where = f"copy {b}, " if self.batch_size > 1 else ""
            land = ""
            if self.world.has_battery:
                land = (f" ({self.world.n_users} = land at the base; battery left {int(self.battery[b, m])}, "
                        f"{int(self._to_base[self.position[b, m]])} slots from the base)")
            raise ValueError(f"action of uav_{m} ({where}slot {int(self.slot[b])}) is {int(actions[b, m])}, "
                             f"outside its action mask: allowed targets are {legal}{land}")

    # ----------------------------------------------------------- observations
    def covered_state(self) -> np.ndarray:
        """``[B, M]`` int8: state of the user under each hovering UAV, -1 in flight (a copy)."""
        return self.covered.copy()

    def observations(self, mode: str | None = None) -> np.ndarray:
        """``[B, M, D]`` float32 observation vectors (layout: :class:`ObservationLayout`).

        ``"local"``: one-hot of the hovered user (the target in flight), in-flight flag, slots to arrival,
        covered user active. ``"memory"`` appends, per user, seen-ever flag, last observed state ``u`` and
        slots since observed ``k`` (0 for never-seen users): the paper's refined state (Section 5.1).
        """
        w = self.world
        size, memory, *offsets, mission = _observe_offsets(w.n_users, mode or w.obs_mode, bool(w.horizon),
                                                           w.has_battery)
        out = np.empty((self.batch_size, w.n_uavs, size), dtype=np.float32)
        _observe_kernel(self.position, self.remaining, self.covered, self.last_seen, self.k_since_seen, memory, out,
                        *offsets)
        if mission is not None:
            _mission_observe_kernel(self.charging, self.remaining, self.battery, self.slot, self._horizon, out,
                                    offsets[0], offsets[1], *mission)
        return out


@dataclass(frozen=True)
class ObservationLayout:
    """The one description of a UAV's observation vector (:meth:`BatchedCore.observations`), used by the
    core's kernel, the env adapters' spaces, the DQN's features, ``load_policy``'s checks and the service.

    ``"local"``: one-hot of the hovered user (the flight target in flight) ``[0, N)``, in-flight flag ``N``,
    slots to arrival ``N + 1``, covered user active ``N + 2``. ``"memory"`` appends per user the seen-ever
    flag, the last observed state ``u`` and the slots since observed ``k`` (0 for never-seen users): the
    paper's refined state (Section 5.1).

    The mission block comes last, only on worlds that have it (so every other layout is unchanged): with
    a finite mission (``horizon``) the slots left, ``horizon - t``; with a battery the battery left and the
    recharge's slots left (0 unless charging; a charging UAV shows the base as its position, not in flight).
    """

    n_users: int
    mode: str = "local"
    horizon: bool = False
    battery: bool = False

    def __post_init__(self) -> None:
        from cw_marl.model.config import OBS_MODES
        from cw_marl.model.validation import check_choice, check_int

        check_int("n_users", self.n_users, 1)
        check_choice("obs_mode", self.mode, OBS_MODES)

    @classmethod
    def of(cls, world: WorldConfig, mode: str | None = None) -> ObservationLayout:
        return cls(world.n_users, mode or world.obs_mode, bool(world.horizon), world.has_battery)

    @classmethod
    def from_size(cls, size: int, mode: str) -> ObservationLayout:
        """The layout whose vectors have ``size`` entries in ``mode`` (``ValueError`` if there is none)."""
        per_user = 4 if mode == "memory" else 1
        n, rest = divmod(int(size) - 3, per_user)
        if rest or n < 1:
            raise ValueError(f"no {mode!r} observation has {size} entries")
        return cls(n, mode)

    @property
    def memory(self) -> bool:
        return self.mode == "memory"

    @property
    def position(self) -> slice:
        return slice(0, self.n_users)

    @property
    def in_flight(self) -> int:
        return self.n_users

    @property
    def slots_to_arrival(self) -> int:
        return self.n_users + 1

    @property
    def covered_active(self) -> int:
        return self.n_users + 2

    @property
    def local_size(self) -> int:
        return self.n_users + 3

    def _block(self, i: int) -> slice:
        if not self.memory:
            raise ValueError(f"the {self.mode!r} observation has no memory block")
        start = self.local_size + i * self.n_users
        return slice(start, start + self.n_users)

    @property
    def seen(self) -> slice:
        return self._block(0)

    @property
    def last_seen(self) -> slice:
        return self._block(1)

    @property
    def k_since_seen(self) -> slice:
        return self._block(2)

    @property
    def base_size(self) -> int:
        """Entries before the mission block: the local block and the memory blocks."""
        return self.local_size + (3 * self.n_users if self.memory else 0)

    @property
    def slots_left(self) -> int | None:
        """Index of ``horizon - t`` (None without a finite mission)."""
        return self.base_size if self.horizon else None

    @property
    def battery_left(self) -> int | None:
        """Index of the battery left (None without a battery); the recharge's slots left follow it."""
        return self.base_size + int(self.horizon) if self.battery else None

    @property
    def recharge_left(self) -> int | None:
        return None if self.battery_left is None else self.battery_left + 1

    @property
    def size(self) -> int:
        return self.base_size + int(self.horizon) + 2 * int(self.battery)

    def slices(self) -> dict[str, slice]:
        """Named slices of the vector (for policies and for docs)."""
        one = lambda i: slice(i, i + 1)  # noqa: E731
        out = {"position": self.position, "in_flight": one(self.in_flight),
               "slots_to_arrival": one(self.slots_to_arrival), "covered_active": one(self.covered_active)}
        if self.memory:
            out.update(seen=self.seen, last_seen=self.last_seen, k_since_seen=self.k_since_seen)
        if self.horizon:
            out["slots_left"] = one(self.slots_left)
        if self.battery:
            out.update(battery_left=one(self.battery_left), recharge_left=one(self.recharge_left))
        return out

    def bounds(self, world: WorldConfig) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of every entry on ``world`` (for the Box spaces)."""
        low = np.zeros(self.size, dtype=np.float32)
        high = np.ones(self.size, dtype=np.float32)
        high[self.slots_to_arrival] = max(1, int(world.topology.travel.max()))
        if self.memory:
            high[self.k_since_seen] = max(world.max_slots, world.horizon or 0)
        if self.horizon:
            high[self.slots_left] = world.horizon
        if self.battery:
            high[self.battery_left] = world.battery_slots
            high[self.recharge_left] = world.recharge_slots
        return low, high


@functools.lru_cache(maxsize=256)
def _observe_offsets(n_users: int, mode: str, horizon: bool = False, battery: bool = False) -> tuple:
    """What the observation kernels need from an :class:`ObservationLayout`, built once per layout
    (observations() runs every slot of the PettingZoo env: no layout object and no validation per call).
    The last entry is the mission kernel's offsets, or None where the layout has no mission block."""
    L = ObservationLayout(n_users, mode, horizon, battery)
    blocks = (L.seen.start, L.last_seen.start, L.k_since_seen.start) if L.memory else (0, 0, 0)
    mission = None
    if horizon or battery:
        mission = (-1 if L.slots_left is None else L.slots_left, -1 if L.battery_left is None else L.battery_left,
                   -1 if L.recharge_left is None else L.recharge_left)
    return (L.size, L.memory, L.in_flight, L.slots_to_arrival, L.covered_active, *blocks, mission)


def observation_size(n_users: int, mode: str) -> int:
    return ObservationLayout(n_users, mode).size


def observation_layout(n_users: int, mode: str) -> dict[str, slice]:
    """Named slices of the observation vector (:meth:`ObservationLayout.slices`)."""
    return ObservationLayout(n_users, mode).slices()


def observation_bounds(world: WorldConfig, mode: str) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of every observation entry on ``world`` (for the Box spaces)."""
    return ObservationLayout.of(world, mode).bounds(world)
