"""Where the users are: a connected undirected graph whose edges carry integer travel slots.

``two_user`` is Fig. 1 (users A and B, ``n`` slots apart); ``line`` and ``ring`` are Section 5.2. A UAV
hovering over user ``i`` may stay or fly to any neighbour ``j``; the flight takes ``travel[i, j]`` slots.

General graphs (docs/model.md, "Topologies"): ``graph`` (an edge list ``(i, j, travel_slots)``, inline or
read from a CSV/JSON/TOML file by :func:`read_edges`), ``geometric`` (a seeded random geometric graph,
travel slots from distance) and ``grid`` (a street grid of ``rows x cols`` users).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import tomllib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cw_marl.model.validation import ConfigError, check_int, check_real

TOPOLOGY_NAMES = ("two_user", "line", "ring", "graph", "geometric", "grid", "complete")
#: travel slots of an edge where none is given (line, ring, two_user, grid, a graph's ``(i, j)`` edges)
DEFAULT_TRAVEL_SLOTS = 2
#: ``geometric``: the travel slots of an edge as long as the connection radius, so slots lie in 1..4
GEOMETRIC_TRAVEL_SLOTS = 4
#: the names whose drawing is rebuilt from the name alone (the others record their positions)
_DRAWN_BY_NAME = ("two_user", "line", "ring")


@dataclass(frozen=True)
class Topology:
    """A connected undirected graph on ``n_users`` users.

    ``edges`` holds ``(i, j, travel_slots)`` with ``i < j``. ``positions`` gives 2-D drawing coordinates.
    """

    name: str
    n_users: int
    edges: tuple[tuple[int, int, int], ...]
    positions: np.ndarray = field(repr=False, compare=False)  # a drawing, not part of the decision problem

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
        targets = action_targets_of(travel)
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
        """A JSON-able description, enough to rebuild the topology with :func:`from_dict`.

        A general graph (``graph``, ``geometric``, ``grid``) is recorded by its edges and its drawing
        ``positions`` (rounded to 6 decimals), never by a generator and seed: a checkpoint then names its
        world whatever later versions of the generator (or of numpy's random streams) do.
        """
        out: dict = {"name": self.name, "n_users": self.n_users, "edges": [list(e) for e in self.edges]}
        if self.name not in _DRAWN_BY_NAME:
            out["positions"] = np.round(np.asarray(self.positions, dtype=float), 6).tolist()
        return out


def action_targets_of(travel: np.ndarray) -> np.ndarray:
    """``[N, 1 + max_degree]`` int64 from the ``[N, N]`` travel slots: row ``z`` is ``z`` (stay), then its
    neighbours in increasing order, padded with ``z`` (:attr:`Topology.action_targets`)."""
    edge = np.asarray(travel) > 0
    degree = edge.sum(axis=1)
    targets = np.repeat(np.arange(len(edge))[:, None], 1 + int(degree.max()), axis=1)
    for z in range(len(edge)):
        targets[z, 1:1 + degree[z]] = np.flatnonzero(edge[z])
    return targets


def shortest_travel(travel: np.ndarray) -> np.ndarray:
    """``[N, N]`` float64 shortest travel slots between every two users (Floyd-Warshall on the ``[N, N]``
    travel slots of the edges; 0 on the diagonal, ``inf`` between users of different components)."""
    t = np.asarray(travel, dtype=np.float64)
    d = np.where(t > 0, t, np.inf)
    np.fill_diagonal(d, 0.0)
    for k in range(len(d)):
        d = np.minimum(d, d[:, k:k + 1] + d[k:k + 1, :])
    return d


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


def graph(n_users: int, edges: Iterable[Sequence[int]], travel_slots: int = DEFAULT_TRAVEL_SLOTS,
          positions: np.ndarray | Sequence | None = None, name: str = "graph") -> Topology:
    """A general connected undirected graph. ``edges`` holds ``(i, j)`` or ``(i, j, travel_slots)``
    (``travel_slots`` is the default of a two-entry edge). ``positions``: ``[N, 2]`` drawing coordinates
    (default: the users on a circle)."""
    n_users = check_int("n_users", n_users, 2)
    default = check_int("travel_slots", travel_slots, 1)
    seen: dict[tuple[int, int], int] = {}
    for e in edges:
        e = list(e)
        if len(e) not in (2, 3):
            raise ConfigError(f"edges: each edge is (i, j) or (i, j, travel_slots), got {e!r}")
        i = check_int(f"edges: edge endpoint of {e!r}", e[0], 0, n_users - 1)
        j = check_int(f"edges: edge endpoint of {e!r}", e[1], 0, n_users - 1)
        if i == j:
            raise ConfigError(f"edges: a self-loop ({i}, {j}) is not an edge; staying is always allowed")
        n = check_int(f"travel_slots of edge ({i}, {j})", e[2], 1) if len(e) == 3 else default
        key = (min(i, j), max(i, j))
        if seen.get(key, n) != n:
            raise ConfigError(f"edges: edge {key} is listed twice with travel slots {seen[key]} and {n}")
        seen[key] = n
    if not seen:
        raise ConfigError("edges: a graph needs at least one edge")
    topo = Topology(name, n_users, tuple((i, j, n) for (i, j), n in sorted(seen.items())),
                    _circle(n_users) if positions is None else _check_positions(positions, n_users))
    _check_connected(topo)
    return topo


def complete(n_users: int, travel_slots: int | Sequence[int] = DEFAULT_TRAVEL_SLOTS) -> Topology:
    """Every pair of users joined by one edge; ``travel_slots``: one for all edges or one per edge, in the
    order ``(0, 1), (0, 2), ..., (N - 2, N - 1)``. Drawn with the users on a circle."""
    n_users = check_int("n_users", n_users, 2)
    pairs = [(i, j) for i in range(n_users) for j in range(i + 1, n_users)]
    slots = _edge_slots(travel_slots, len(pairs))
    return graph(n_users, [(i, j, n) for (i, j), n in zip(pairs, slots, strict=True)], name="complete")


def _check_positions(positions, n_users: int) -> np.ndarray:
    try:
        pos = np.asarray(positions, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"positions must be {n_users} pairs of numbers (x, y), got {positions!r}") from None
    if pos.shape != (n_users, 2) or not np.isfinite(pos).all():
        raise ConfigError(f"positions must be {n_users} pairs of finite numbers (x, y), got shape {pos.shape}")
    return pos


def _pairwise_distances(pos: np.ndarray) -> np.ndarray:
    diff = pos[:, None, :] - pos[None, :, :]
    return np.sqrt((diff ** 2).sum(axis=-1))


def connecting_radius(dist: np.ndarray) -> float:
    """The smallest radius ``r`` at which "``i`` and ``j`` are neighbours when ``d(i, j) <= r``" gives a
    connected graph: the longest edge of a minimum spanning tree (Prim, ``O(N^2)``)."""
    n = dist.shape[0]
    in_tree = np.zeros(n, dtype=bool)
    in_tree[0] = True
    best = dist[0].copy()
    longest = 0.0
    for _ in range(n - 1):
        j = int(np.argmin(np.where(in_tree, np.inf, best)))
        longest = max(longest, float(best[j]))
        in_tree[j] = True
        best = np.minimum(best, dist[j])
    return longest


def geometric(n_users: int, graph_seed: int = 0, travel_slots: int = GEOMETRIC_TRAVEL_SLOTS,
              radius: float | None = None) -> Topology:
    """A random geometric graph, deterministic from ``graph_seed``.

    Users lie uniformly in the unit square (``numpy.random.default_rng(graph_seed)``, coordinates rounded
    to 6 decimals, kept as the drawing). Two users are neighbours when they are at most ``radius`` apart;
    the default radius is the smallest that connects the graph (:func:`connecting_radius`: "grow the
    radius until connected", computed exactly). An edge of length ``d`` takes
    ``ceil(travel_slots * d / radius)`` slots: the UAV flies ``radius / travel_slots`` per slot, so slots
    lie in ``1 .. travel_slots`` (default :data:`GEOMETRIC_TRAVEL_SLOTS` = 4), the longest edge taking
    ``travel_slots``.
    """
    n_users = check_int("n_users", n_users, 2)
    seed = check_int("graph_seed", graph_seed, 0)
    slots = check_int("travel_slots", travel_slots, 1)
    pos = np.random.default_rng(seed).random((n_users, 2)).round(6)
    dist = _pairwise_distances(pos)
    r_min = connecting_radius(dist)
    if radius is None:
        r = r_min
    else:
        r = check_real("radius", radius, 0.0, math.sqrt(2.0), low_open=True)
        if r < r_min:
            raise ConfigError(f"radius must be >= {r_min:.6f} (the smallest that connects graph_seed {seed}'s "
                              f"{n_users} users), got {r:g}")
    i, j = np.nonzero(np.triu(dist <= r * (1 + 1e-12), k=1))
    n = np.clip(np.ceil(slots * dist[i, j] / r - 1e-9), 1, slots).astype(int)
    return graph(n_users, zip(i.tolist(), j.tolist(), n.tolist(), strict=True), positions=pos, name="geometric")


def parse_grid(value) -> tuple[int, int]:
    """``rows x cols`` from ``"4x8"`` or ``[4, 8]``."""
    if isinstance(value, str):
        parts = value.lower().replace("*", "x").split("x")
        try:
            value = [int(v) for v in parts]
        except ValueError:
            raise ConfigError(f"grid must be ROWSxCOLS (e.g. 4x8), got {value!r}") from None
    if not isinstance(value, (list, tuple, np.ndarray)) or len(value) != 2:
        raise ConfigError(f"grid must be ROWSxCOLS (e.g. 4x8) or [rows, cols], got {value!r}")
    rows, cols = check_int("grid rows", value[0], 1), check_int("grid cols", value[1], 1)
    if rows * cols < 2:
        raise ConfigError(f"grid must have at least 2 users (rows x cols), got {rows}x{cols}")
    return rows, cols


def grid(rows: int, cols: int, travel_slots: int | Sequence[int] = DEFAULT_TRAVEL_SLOTS) -> Topology:
    """A street grid: user ``r * cols + c`` at row ``r``, column ``c``, neighbours up, down, left and right.
    ``travel_slots``: one integer, or one per edge in the order of :attr:`Topology.edges`."""
    rows, cols = parse_grid([rows, cols])
    pairs = sorted([(r * cols + c, r * cols + c + 1) for r in range(rows) for c in range(cols - 1)]
                   + [(r * cols + c, (r + 1) * cols + c) for r in range(rows - 1) for c in range(cols)])
    slots = _edge_slots(travel_slots, len(pairs))
    r, c = np.divmod(np.arange(rows * cols), cols)
    pos = np.stack([c / max(cols - 1, 1), -r / max(rows - 1, 1)], axis=1)
    return graph(rows * cols, [(i, j, n) for (i, j), n in zip(pairs, slots, strict=True)], positions=pos, name="grid")


_grid_topology = grid  # make_topology's keyword ``grid`` shadows the function's name there


def read_edges(path: str | os.PathLike) -> dict:
    """An edge list from a file: ``{"edges": [[i, j, travel_slots], ...]}`` plus ``n_users`` and
    ``positions`` where the file gives them.

    - ``.csv`` / ``.txt``: one edge ``i,j[,travel_slots]`` a line; ``#`` comments, blank lines and a
      header line (``i,j,travel_slots``) are skipped;
    - ``.json``: a list of edges, or an object with ``edges`` and optionally ``n_users``, ``positions``;
    - ``.toml``: top-level ``edges = [[0, 1, 2], ...]`` and optionally ``n_users``, ``positions``.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"edges: {path}: no such file") from None
    except OSError as exc:
        raise ConfigError(f"edges: {path}: cannot read ({exc.strerror})") from None
    suffix = path.suffix.lower()
    if suffix in (".json", ".toml"):
        try:
            raw = json.loads(text) if suffix == ".json" else tomllib.loads(text)
        except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"edges: {path}: not valid {suffix[1:].upper()} ({exc})") from None
        if isinstance(raw, list):
            raw = {"edges": raw}
        if not isinstance(raw, dict) or "edges" not in raw:
            raise ConfigError(f"edges: {path}: expected a list of edges or a table with 'edges'")
        unknown = sorted(set(raw) - {"edges", "n_users", "positions"})
        if unknown:
            raise ConfigError(f"edges: {path}: unknown key(s) {unknown}; allowed: edges, n_users, positions")
        return dict(raw)
    if suffix not in (".csv", ".txt"):
        raise ConfigError(f"edges: {path}: the file must end in .csv, .txt, .json or .toml")
    edges = []
    for k, row in enumerate(csv.reader(io.StringIO(text)), 1):
        cells = [c.strip() for c in row]
        if not cells or not cells[0] or cells[0].startswith("#"):
            continue
        try:
            edges.append([int(c) for c in cells if c != ""])
        except ValueError:
            if not edges and all(not c.lstrip("-").isdigit() for c in cells):
                continue  # a header line before the first edge
            raise ConfigError(f"edges: {path} line {k}: expected integers i,j[,travel_slots], got {row!r}") from None
    return {"edges": edges}


def from_dict(d: dict) -> Topology:
    """Inverse of :meth:`Topology.to_dict`."""
    name = d.get("name", "graph")
    if name not in TOPOLOGY_NAMES:
        raise ConfigError(f"topology name must be one of {', '.join(map(repr, TOPOLOGY_NAMES))}, got {name!r}")
    topo = graph(int(d["n_users"]), d["edges"], name=name, positions=d.get("positions"))
    if name == "ring":
        return Topology(name, topo.n_users, topo.edges, _circle(topo.n_users))
    if name in ("line", "two_user"):
        n = topo.n_users
        return Topology(name, n, topo.edges,
                        np.stack([np.linspace(0.0, 1.0, n), np.zeros(n)], axis=1))
    return topo


def make_topology(topology: str | Topology, n_users: int | None = None,
                  travel_slots: int | Sequence[int] | None = None, *, edges=None, graph_seed: int | None = None,
                  grid: str | Sequence[int] | None = None) -> Topology:
    """Build a topology from its name (one of :data:`TOPOLOGY_NAMES`) or pass a Topology through.

    - ``"two_user" | "line" | "ring"``: ``n_users`` (two_user: 2) and ``travel_slots`` (one or one per edge;
      default :data:`DEFAULT_TRAVEL_SLOTS`);
    - ``"graph"``: ``edges`` (a list of ``(i, j[, travel_slots])`` or a file for :func:`read_edges`);
      ``n_users`` defaults to the file's, else to the largest endpoint + 1; ``travel_slots`` (one integer)
      is the slots of a two-entry edge;
    - ``"geometric"``: ``n_users``, ``graph_seed`` (default 0), ``travel_slots`` = the slots of the longest
      edge (default :data:`GEOMETRIC_TRAVEL_SLOTS`); see :func:`geometric`;
    - ``"grid"``: ``grid`` = ``"ROWSxCOLS"`` or ``[rows, cols]`` (``n_users``, if given, must be rows x cols);
    - ``"complete"``: ``n_users`` and ``travel_slots`` (one, or one per edge in :func:`complete`'s order).
    """
    given = {"edges": edges, "graph_seed": graph_seed, "grid": grid}
    owner = {"edges": "graph", "graph_seed": "geometric", "grid": "grid"}
    for key, value in given.items():
        if value is not None and topology != owner[key]:
            what = "a Topology object" if isinstance(topology, Topology) else f"topology {topology!r}"
            raise ConfigError(f"{key} applies to topology {owner[key]!r} only, got {what}")
    if isinstance(topology, Topology):
        if n_users is not None and n_users != topology.n_users:
            raise ConfigError(f"n_users={n_users} does not match the topology's {topology.n_users} users")
        return topology
    if topology == "two_user":
        if n_users not in (None, 2):
            raise ConfigError(f"n_users must be 2 for topology 'two_user', got {n_users}")
        return two_user(_edge_slots(_default_slots(travel_slots), 1)[0])
    if topology in ("line", "ring"):
        if n_users is None:
            raise ConfigError(f"n_users is required for topology {topology!r} (an integer >= 2)")
        return (line if topology == "line" else ring)(n_users, _default_slots(travel_slots))
    if topology == "graph":
        return _graph_from_edges(edges, n_users, travel_slots)
    if topology == "geometric":
        if n_users is None:
            raise ConfigError("n_users is required for topology 'geometric' (an integer >= 2)")
        slots = GEOMETRIC_TRAVEL_SLOTS if travel_slots is None else travel_slots
        if isinstance(slots, (list, tuple, np.ndarray)):
            raise ConfigError("travel_slots of topology 'geometric' is one integer (the slots of its longest edge), "
                              f"got a list of {len(slots)}")
        return geometric(n_users, 0 if graph_seed is None else graph_seed, slots)
    if topology == "complete":
        if n_users is None:
            raise ConfigError("n_users is required for topology 'complete' (an integer >= 2)")
        return complete(n_users, _default_slots(travel_slots))
    if topology == "grid":
        if grid is None:
            raise ConfigError("grid is required for topology 'grid': ROWSxCOLS, e.g. 4x8")
        rows, cols = parse_grid(grid)
        if n_users is not None and n_users != rows * cols:
            raise ConfigError(f"n_users={n_users} does not match grid {rows}x{cols} ({rows * cols} users)")
        return _grid_topology(rows, cols, _default_slots(travel_slots))
    raise ConfigError(f"topology must be one of {', '.join(map(repr, TOPOLOGY_NAMES))} or a Topology "
                      f"object, got {topology!r}")


def _default_slots(travel_slots):
    return DEFAULT_TRAVEL_SLOTS if travel_slots is None else travel_slots


def _graph_from_edges(edges, n_users: int | None, travel_slots) -> Topology:
    if edges is None:
        raise ConfigError("edges is required for topology 'graph': --edges FILE (i,j,travel_slots a line) or "
                          "edges = [[i, j, travel_slots], ...]")
    positions = None
    if isinstance(edges, (str, os.PathLike)):
        spec = read_edges(edges)
        edges, positions = spec["edges"], spec.get("positions")
        if n_users is None and spec.get("n_users") is not None:
            n_users = spec["n_users"]
    if not isinstance(edges, (list, tuple)) or not all(isinstance(e, (list, tuple)) for e in edges):
        raise ConfigError(f"edges must be a list of [i, j] or [i, j, travel_slots], got {edges!r}")
    if n_users is None:
        ends = [v for e in edges for v in e[:2] if isinstance(v, int) and not isinstance(v, bool)]
        n_users = max(ends) + 1 if ends else 0
    slots = _default_slots(travel_slots)
    if isinstance(slots, (list, tuple, np.ndarray)):
        raise ConfigError("travel_slots of topology 'graph' is one integer (the slots of an edge given as "
                          "[i, j]); per-edge slots go in the edge list as [i, j, travel_slots]")
    return graph(n_users, edges, slots, positions=positions)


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
