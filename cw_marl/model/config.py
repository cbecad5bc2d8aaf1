"""One validated description of a chase-or-wait world, shared by the core, the adapters and the solvers."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cw_marl.model.activity import Activity
from cw_marl.model.topology import Topology, from_dict, make_topology
from cw_marl.model.validation import ConfigError, check_choice, check_int, check_real

OBS_MODES = ("local", "memory")


@dataclass(frozen=True)
class WorldConfig:
    """Topology, per-user activity, reward ``R`` (eq. 6), number of UAVs, observation mode, episode length.

    ``share_observations``: what the UAVs know of each other (``docs/model.md``, "Several UAVs"). False
    (decentralised): each UAV remembers only what it saw itself. True (shared): one team memory, every
    UAV knows the most recent observation of every user by any UAV.
    """

    topology: Topology
    activity: Activity
    reward: float = 1.0
    n_uavs: int = 1
    obs_mode: str = "local"
    max_slots: int = 200
    share_observations: bool = False

    @property
    def n_users(self) -> int:
        return self.topology.n_users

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
        return out


def make_world(topology: str | Topology | dict = "ring", n_users: int | None = None,
               travel_slots: int | Sequence[int] | None = None, p: float | Sequence[float] = 0.2,
               q: float | Sequence[float] = 0.8, reward: float = 1.0, n_uavs: int = 1,
               obs_mode: str = "local", max_slots: int = 200, share_observations: bool = False,
               edges=None, graph_seed: int | None = None, grid: str | Sequence[int] | None = None) -> WorldConfig:
    """Validate every field and build a :class:`WorldConfig`. Errors name the field and its range.

    ``n_uavs`` lies in ``[1, n_users]``: more UAVs than users would leave a UAV with no user of its own.
    ``travel_slots=None`` is the topology's default (2; a geometric graph's longest edge: 4). ``edges``
    (topology ``"graph"``), ``graph_seed`` (``"geometric"``) and ``grid`` (``"grid"``) name a general graph:
    :func:`cw_marl.model.topology.make_topology`. :meth:`WorldConfig.env_kwargs` records such a graph by
    its edges and positions, so those keywords never appear there.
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
    return WorldConfig(topo, activity, reward, n_uavs, obs_mode, max_slots, bool(share_observations))
