"""Where the users are: a connected undirected graph whose edges carry integer travel slots.

``two_user`` is Fig. 1 (users A and B, ``n`` slots apart); ``line`` and ``ring`` are Section 5.2. A UAV
hovering over user ``i`` may stay or fly to any neighbour ``j``; the flight takes ``travel[i, j]`` slots.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from cw_marl.model.validation import ConfigError, check_int

TOPOLOGY_NAMES = ("two_user", "line", "ring")


@dataclass(frozen=True)
class Topology:
    """A connected undirected graph on ``n_users`` users.

    ``edges`` holds ``(i, j, travel_slots)`` with ``i < j``. ``positions`` gives 2-D drawing coordinates.
    """

    name: str
    n_users: int
    edges: tuple[tuple[int, int, int], ...]
    positions: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        travel = np.zeros((self.n_users, self.n_users), dtype=np.int64)
        for i, j, n in self.edges:
            travel[i, j] = travel[j, i] = n
        travel.setflags(write=False)
        object.__setattr__(self, "travel", travel)
        mask = (travel > 0) | np.eye(self.n_users, dtype=bool)
        mask = mask.astype(np.int8)
        mask.setflags(write=False)
        object.__setattr__(self, "stay_or_neighbour", mask)
        degree = (travel > 0).sum(axis=1)
        targets = np.repeat(np.arange(self.n_users)[:, None], 1 + int(degree.max()), axis=1)
        for z in range(self.n_users):
            targets[z, 1:1 + degree[z]] = np.flatnonzero(travel[z] > 0)
        targets.setflags(write=False)
        object.__setattr__(self, "action_targets", targets)

    travel: np.ndarray = field(init=False, repr=False, compare=False)
    """``[N, N]`` travel slots of each edge (0 where there is no edge and on the diagonal)."""
    stay_or_neighbour: np.ndarray = field(init=False, repr=False, compare=False)
    """``[N, N]`` int8: the legal actions (targets) of a UAV hovering over each user."""
    action_targets: np.ndarray = field(init=False, repr=False, compare=False)
    """``[N, 1 + max_degree]``: the target user of action index ``a`` at user ``z`` in the solver's and the
    tables' numbering (0 = stay, ``1 + i`` = the ``i``-th neighbour in increasing order; padding = stay)."""

    def neighbours(self, user: int) -> np.ndarray:
        return np.flatnonzero(self.travel[user] > 0)

    @property
    def max_degree(self) -> int:
        return int((self.travel > 0).sum(axis=1).max())

    def to_dict(self) -> dict:
        """A JSON-able description, enough to rebuild the topology with :func:`from_dict`."""
        return {"name": self.name, "n_users": self.n_users, "edges": [list(e) for e in self.edges]}


def _circle(n: int) -> np.ndarray:
    angle = np.pi / 2 - 2 * np.pi * np.arange(n) / n
    return np.stack([np.cos(angle), np.sin(angle)], axis=1)


def two_user(travel_slots: int = 3) -> Topology:
    """Fig. 1: users A (0) and B (1), ``travel_slots`` apart."""
    n = check_int("travel_slots", travel_slots, 1)
    return Topology("two_user", 2, ((0, 1, n),), np.array([[0.0, 0.0], [1.0, 0.0]]))


def line(n_users: int, travel_slots: int | Sequence[int] = 2) -> Topology:
    """Users ``0 - 1 - ... - (N-1)`` in a line (Section 5.2.1); per-edge travel slots allowed."""
    n_users = check_int("n_users", n_users, 2)
    slots = _edge_slots(travel_slots, n_users - 1)
    edges = tuple((i, i + 1, slots[i]) for i in range(n_users - 1))
    pos = np.stack([np.linspace(0.0, 1.0, n_users), np.zeros(n_users)], axis=1)
    return Topology("line", n_users, edges, pos)


def ring(n_users: int, travel_slots: int | Sequence[int] = 2) -> Topology:
    """Users on a ring (Section 5.2.2): user ``i`` neighbours ``i +- 1 mod N``. ``ring(2)`` is ``two_user``."""
    n_users = check_int("n_users", n_users, 2)
    if n_users == 2:
        return two_user(_edge_slots(travel_slots, 1)[0])
    slots = _edge_slots(travel_slots, n_users)
    edges = tuple(sorted((min(i, (i + 1) % n_users), max(i, (i + 1) % n_users), slots[i])
                         for i in range(n_users)))
    return Topology("ring", n_users, edges, _circle(n_users))


def graph(n_users: int, edges: Iterable[Sequence[int]], travel_slots: int = 2,
          positions: np.ndarray | None = None, name: str = "graph") -> Topology:
    """A general connected undirected graph. ``edges`` holds ``(i, j)`` or ``(i, j, travel_slots)``."""
    n_users = check_int("n_users", n_users, 2)
    default = check_int("travel_slots", travel_slots, 1)
    seen: dict[tuple[int, int], int] = {}
    for e in edges:
        e = list(e)
        if len(e) not in (2, 3):
            raise ConfigError(f"edges: each edge is (i, j) or (i, j, travel_slots), got {e!r}")
        i = check_int("edge endpoint", e[0], 0, n_users - 1)
        j = check_int("edge endpoint", e[1], 0, n_users - 1)
        if i == j:
            raise ConfigError(f"edges: a self-loop ({i}, {j}) is not an edge; staying is always allowed")
        n = check_int(f"travel_slots of edge ({i}, {j})", e[2], 1) if len(e) == 3 else default
        seen[(min(i, j), max(i, j))] = n
    if not seen:
        raise ConfigError("edges: a graph needs at least one edge")
    topo = Topology(name, n_users, tuple((i, j, n) for (i, j), n in sorted(seen.items())),
                    _circle(n_users) if positions is None else np.asarray(positions, dtype=float))
    _check_connected(topo)
    return topo


def from_dict(d: dict) -> Topology:
    """Inverse of :meth:`Topology.to_dict`."""
    name = d.get("name", "graph")
    topo = graph(int(d["n_users"]), d["edges"], name=name)
    if name == "ring":
        return Topology(name, topo.n_users, topo.edges, _circle(topo.n_users))
    if name in ("line", "two_user"):
        n = topo.n_users
        return Topology(name, n, topo.edges,
                        np.stack([np.linspace(0.0, 1.0, n), np.zeros(n)], axis=1))
    return topo


def make_topology(topology: str | Topology, n_users: int | None = None,
                  travel_slots: int | Sequence[int] = 2) -> Topology:
    """Build a topology from its name (``"two_user" | "line" | "ring"``) or pass a Topology through."""
    if isinstance(topology, Topology):
        if n_users is not None and n_users != topology.n_users:
            raise ConfigError(f"n_users={n_users} does not match the topology's {topology.n_users} users")
        return topology
    if topology == "two_user":
        if n_users not in (None, 2):
            raise ConfigError(f"n_users must be 2 for topology 'two_user', got {n_users}")
        return two_user(_edge_slots(travel_slots, 1)[0])
    if topology in ("line", "ring"):
        if n_users is None:
            raise ConfigError(f"n_users is required for topology {topology!r} (an integer >= 2)")
        return (line if topology == "line" else ring)(n_users, travel_slots)
    raise ConfigError(f"topology must be one of {', '.join(map(repr, TOPOLOGY_NAMES))} or a Topology "
                     f"object, got {topology!r}")


def _edge_slots(travel_slots: int | Sequence[int], n_edges: int) -> list[int]:
    if isinstance(travel_slots, (list, tuple, np.ndarray)):
        if len(travel_slots) != n_edges:
            raise ConfigError(f"travel_slots has {len(travel_slots)} values but the topology has "
                             f"{n_edges} edges: give one integer or a list of length {n_edges}")
        return [check_int(f"travel_slots[{i}]", n, 1) for i, n in enumerate(travel_slots)]
    return [check_int("travel_slots", travel_slots, 1)] * n_edges


def _check_connected(topo: Topology) -> None:
    reached = {0}
    frontier = [0]
    while frontier:
        i = frontier.pop()
        for j in topo.neighbours(i):
            if int(j) not in reached:
                reached.add(int(j))
                frontier.append(int(j))
    if len(reached) != topo.n_users:
        missing = sorted(set(range(topo.n_users)) - reached)
        raise ConfigError(f"edges: the graph must be connected; users {missing} cannot be reached from user 0")
