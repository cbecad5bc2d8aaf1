"""One validated description of a chase-or-wait world, shared by the core, the adapters and the solvers."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from cw_marl.model.activity import Activity
from cw_marl.model.topology import Topology, from_dict, make_topology, shortest_travel
from cw_marl.model.validation import ConfigError, check_choice, check_int, check_real

OBS_MODES = ("local", "memory")
#: the mission's keywords of :func:`make_world` (None: an endless mission, no battery)
MISSION_FIELDS = ("horizon", "battery_slots", "base", "recharge_slots")
#: a recharge when ``battery_slots`` is given and ``recharge_slots`` is not
DEFAULT_RECHARGE_SLOTS = 5


@dataclass(frozen=True)
class WorldConfig:
    """Topology, per-user activity, reward ``R`` (eq. 6), number of UAVs, observation mode, episode length.

    ``share_observations``: what the UAVs know of each other (``docs/model.md``, "Several UAVs"). False
    (decentralised): each UAV remembers only what it saw itself. True (shared): one team memory, every
    UAV knows the most recent observation of every user by any UAV.

    A finite mission and a battery (``docs/model.md``, "A battery and a charging base"; the paper's
    Remark 2): ``horizon`` ends the mission after that many slots (None: never). ``battery_slots`` is a
    full battery in slots in the air (None: no battery); ``base`` the user whose site holds the charging
    pad; ``recharge_slots`` how long a recharge takes. On a battery world action ``n_users``
    (:attr:`land_action`) lands at the base, and an action is legal only if the UAV can still reach the
    base afterwards (:meth:`cw_marl.core.BatchedCore.action_mask`).
    """

    topology: Topology
    activity: Activity
    reward: float = 1.0
    n_uavs: int = 1
    obs_mode: str = "local"
    max_slots: int = 200
    share_observations: bool = False
    horizon: int | None = None
    battery_slots: int | None = None
    base: int | None = None
    recharge_slots: int | None = None

    @property
    def n_users(self) -> int:
        return self.topology.n_users

    @property
    def has_battery(self) -> bool:
        return self.battery_slots is not None

    @property
    def n_actions(self) -> int:
        """Targets ``0 .. N-1``, and on a battery world the landing action ``N``."""
        return self.n_users + (1 if self.has_battery else 0)

    @property
    def land_action(self) -> int | None:
        """The action that lands at the base and recharges (``n_users``), None without a battery."""
        return self.n_users if self.has_battery else None

    def slots_to_base(self) -> np.ndarray:
        """``[N]`` int64: the fewest slots in the air from each user to the base (0 without a battery)."""
        if not self.has_battery:
            return np.zeros(self.n_users, dtype=np.int64)
        return shortest_travel(self.topology.travel)[:, self.base].astype(np.int64)

    def start_positions(self) -> np.ndarray:
        """Standard start: UAV ``m`` hovers over user ``floor(m * N / M)``."""
        return (np.arange(self.n_uavs) * self.n_users) // self.n_uavs

    def env_kwargs(self) -> dict:
        """Keywords that rebuild this world with :class:`cw_marl.ChaseOrWaitEnv` (JSON-able)."""
        topo = self.topology
        simple = topo.name in ("two_user", "line", "ring") and len({n for *_, n in topo.edges}) == 1
        out: dict = {"topology": topo.name if simple else topo.to_dict(), "n_users": topo.n_users}
        out["travel_slots"] = int(topo.edges[0][2]) if simple else None
        out.update(p=[float(x) for x in self.activity.p], q=[float(x) for x in self.activity.q],
                   reward=self.reward, n_uavs=self.n_uavs, obs_mode=self.obs_mode, max_slots=self.max_slots)
        if out["travel_slots"] is None:
            del out["travel_slots"]
        if self.share_observations:  # only when on: decentralised worlds keep the keywords they always had
            out["share_observations"] = True
        for key in MISSION_FIELDS:  # likewise: only a finite mission or a battery world names them
            if getattr(self, key) is not None:
                out[key] = int(getattr(self, key))
        return out


def make_world(topology: str | Topology | dict = "ring", n_users: int | None = None,
               travel_slots: int | Sequence[int] | None = None, p: float | Sequence[float] = 0.2,
               q: float | Sequence[float] = 0.8, reward: float = 1.0, n_uavs: int = 1,
               obs_mode: str = "local", max_slots: int = 200, share_observations: bool = False,
               edges=None, graph_seed: int | None = None, grid: str | Sequence[int] | None = None,
               horizon: int | None = None, battery_slots: int | None = None, base: int | None = None,
               recharge_slots: int | None = None) -> WorldConfig:
    """Validate every field and build a :class:`WorldConfig`. Errors name the field and its range.

    ``n_uavs`` lies in ``[1, n_users]``: more UAVs than users would leave a UAV with no user of its own.
    ``travel_slots=None`` is the topology's default (2; a geometric graph's longest edge: 4). ``edges``
    (topology ``"graph"``), ``graph_seed`` (``"geometric"``) and ``grid`` (``"grid"``) name a general graph:
    :func:`cw_marl.model.topology.make_topology`. :meth:`WorldConfig.env_kwargs` records such a graph by
    its edges and positions, so those keywords never appear there.

    ``horizon`` is an integer >= 1 or None. ``battery_slots`` (None: no battery) must hold the round trip
    from the base to every UAV's start and at least one slot; ``base`` lies in ``[0, n_users - 1]``
    (default 0) and ``recharge_slots`` >= 1 (default :data:`DEFAULT_RECHARGE_SLOTS`). ``base`` or
    ``recharge_slots`` without ``battery_slots`` is an error: they would mean nothing.
    """
    if isinstance(topology, dict):
        topology = from_dict(topology)
    if topology in ("line", "ring") and n_users is None:
        n_users = 4
    topo = make_topology(topology, n_users, travel_slots, edges=edges, graph_seed=graph_seed, grid=grid)
    activity = Activity.from_values(p, q, topo.n_users)
    reward = check_real("reward", reward, 0.0, float("inf"), low_open=True, high_open=True)
    n_uavs = check_int("n_uavs", n_uavs, 1, topo.n_users)
    obs_mode = check_choice("obs_mode", obs_mode, OBS_MODES)
    max_slots = check_int("max_slots", max_slots, 1)
    if not isinstance(share_observations, (bool, np.bool_)):
        raise ConfigError(f"share_observations must be True or False, got {share_observations!r}")
    world = WorldConfig(topo, activity, reward, n_uavs, obs_mode, max_slots, bool(share_observations))
    return with_mission(world, horizon, battery_slots, base, recharge_slots)


def with_mission(world: WorldConfig, horizon: int | None = None, battery_slots: int | None = None,
                 base: int | None = None, recharge_slots: int | None = None) -> WorldConfig:
    """``world`` with a finite mission and/or a battery (validated; the Nones leave a field off)."""
    N = world.n_users
    if horizon is not None:
        horizon = check_int("horizon", horizon, 1)
    if battery_slots is None:
        for name, value in (("base", base), ("recharge_slots", recharge_slots)):
            if value is not None:
                raise ConfigError(f"{name} needs battery_slots: without a battery there is no base to recharge at")
        return replace(world, horizon=horizon, battery_slots=None, base=None, recharge_slots=None)
    base = check_int("base", 0 if base is None else base, 0, N - 1)
    recharge_slots = check_int("recharge_slots", DEFAULT_RECHARGE_SLOTS if recharge_slots is None
                               else recharge_slots, 1)
    to_base = shortest_travel(world.topology.travel)[:, base]
    trip = int(to_base[world.start_positions()].max())
    need = max(1, 2 * trip)
    if isinstance(battery_slots, bool) or not isinstance(battery_slots, (int, np.integer)) or battery_slots < need:
        raise ConfigError(f"battery_slots must be an integer >= {need} (the round trip from the base, user {base}, "
                          f"to the farthest start: 2 x {trip} slots), got {battery_slots!r}")
    return replace(world, horizon=horizon, battery_slots=int(battery_slots), base=base,
                   recharge_slots=recharge_slots)
