"""Policies on a battery world: the exact optimum's table, and a safe return-to-base rule around any policy.

A battery world (docs/model.md, "A battery and a charging base") adds the landing action ``N`` and keeps
only the actions after which the base stays in reach (:meth:`cw_marl.core.BatchedCore.action_mask`).
"""

from __future__ import annotations

import numpy as np

from cw_marl.core import BatchedCore
from cw_marl.model.config import WorldConfig
from cw_marl.model.topology import shortest_travel
from cw_marl.model.validation import check_int


def home_hops(world: WorldConfig) -> np.ndarray:
    """``[N]``: from each user, the neighbour that starts a shortest way to the base (the base itself at
    the base): ``travel[z, h] + d(h) = d(z)``, the lowest such ``h``."""
    d = shortest_travel(world.topology.travel)[:, world.base]
    travel = world.topology.travel
    out = np.empty(world.n_users, dtype=np.int64)
    for z in range(world.n_users):
        if z == world.base:
            out[z] = z
            continue
        nb = np.flatnonzero(travel[z] > 0)
        out[z] = nb[np.argmin(travel[z, nb] + d[nb])]
    return out


class ReturnToBase:
    """Any policy made safe on a battery world: it acts as ``inner`` while the battery allows, and flies
    back to the base, lands and recharges when it does not.

    A hovering UAV with battery ``e`` over ``z`` takes ``inner``'s action ``a`` if, after it, the battery
    left still covers the way back plus ``margin`` (``e - cost(a) >= d(a) + margin``; ``cost`` is 1 for a
    stay and the edge's slots for a move; landing at the base is always taken). Otherwise it turns home:
    the next hop of a shortest way to the base, and at the base it lands; once turned home it keeps going
    until it has recharged. ``margin = 0`` turns home only when ``inner``'s action would strand the UAV;
    every action it takes is in the core's mask, so it is never stranded."""

    respects_battery = True

    def __init__(self, inner, world: WorldConfig, margin: int = 0):
        if not world.has_battery:
            raise ValueError("ReturnToBase is for battery worlds (battery_slots set)")
        self.inner = inner
        self.world = world
        self.margin = check_int("margin", margin, 0)
        self.name = getattr(inner, "name", "policy")
        self._to_base = world.slots_to_base()
        self._hop = home_hops(world)
        travel = world.topology.travel.astype(np.int64)
        self._cost = np.where(np.eye(world.n_users, dtype=bool), 1, travel)  # slots of battery an action uses
        # which copies are on their way home, per core: the episode's core (from reset) and, in a planner's
        # rollouts, the simulated cores it is also asked to act on (each starts with nobody on the way home)
        self._homeward: dict[int, np.ndarray] = {}
        self._episode_core: int | None = None

    def reset(self, core: BatchedCore) -> None:
        self.inner.reset(core)
        self._episode_core = id(core)
        self._homeward = {id(core): np.zeros((core.batch_size, core.world.n_uavs), dtype=bool)}

    def _homeward_of(self, core: BatchedCore) -> np.ndarray:
        shape = (core.batch_size, core.world.n_uavs)
        h = self._homeward.get(id(core))
        if h is None or h.shape != shape:
            if len(self._homeward) > 4:  # simulated cores come and go: keep only the episode's
                self._homeward = {k: v for k, v in self._homeward.items() if k == self._episode_core}
            h = self._homeward[id(core)] = np.zeros(shape, dtype=bool)
        return h

    def act(self, core: BatchedCore) -> np.ndarray:
        a = np.asarray(self.inner.act(core), dtype=np.int64).reshape(core.batch_size, core.world.n_uavs)
        N = self.world.n_users
        z = core.position
        e = core.battery
        charging = core.charging != 0
        hovering = (core.remaining == 0) & ~charging
        homeward = self._homeward_of(core)
        homeward &= ~charging  # a recharge ends the way home
        target = np.clip(a, 0, N - 1)
        landing = (a == N) & (z == self.world.base)
        fits = e - self._cost[z, target] >= self._to_base[target] + self.margin
        ok = landing | ((a >= 0) & (a < N) & fits & self.world.topology.stay_or_neighbour[z, target].astype(bool))
        homeward |= hovering & ~ok
        home = np.where(z == self.world.base, N, self._hop[z])
        out = np.where(homeward, home, a)
        out = np.where(hovering, out, z)
        return np.where(charging, N, out)


def battery_safe(world: WorldConfig, policy):
    """``policy`` inside :class:`ReturnToBase` on a battery world, unless it plans with the battery itself
    (``respects_battery``); ``policy`` unchanged elsewhere."""
    if world.has_battery and not getattr(policy, "respects_battery", False):
        return ReturnToBase(policy, world)
    return policy


class ReturnToBaseBank:
    """A :class:`~cw_marl.policies.base.CandidateBank` whose candidates each run inside :class:`ReturnToBase`
    (a search on a battery world scores the rules as they will run)."""

    def __init__(self, bank, world: WorldConfig, margin: int = 0):
        self.bank = bank
        self.world = world
        self.margin = margin
        self.names = bank.names

    def subset(self, candidates: np.ndarray) -> ReturnToBase:
        return ReturnToBase(self.bank.subset(candidates), self.world, self.margin)


class BatteryTablePolicy:
    """The exact optimum of a battery world (:func:`cw_marl.solvers.battery.solve_battery`) as a policy."""

    respects_battery = True

    def __init__(self, solution, name: str = "optimal"):
        if solution.horizon is not None:
            raise ValueError("BatteryTablePolicy acts on the endless mission's table (its policy does not "
                             "depend on the slots left)")
        self.solution = solution
        self.name = name

    def reset(self, core: BatchedCore) -> None:
        w = self.solution.world
        if (core.world.n_users, core.world.battery_slots) != (w.n_users, w.battery_slots):
            raise ValueError("the policy was solved for another world")

    def act(self, core: BatchedCore) -> np.ndarray:
        N = core.world.n_users
        charging = core.charging[:, 0] != 0
        hovering = (core.remaining[:, 0] == 0) & ~charging
        out = np.where(charging, N, core.position[:, 0])
        if hovering.any():
            h = np.flatnonzero(hovering)
            out[h] = self.solution.actions(core.battery[h, 0], core.position[h, 0], core.covered[h, 0],
                                           core.last_seen[h, 0], core.k_since_seen[h, 0])
        return out[:, None]
