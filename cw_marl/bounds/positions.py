"""The UAV's position, slot by slot, as a deterministic graph (the shared state of the coupled bound).

A one-UAV world's position in a slot is either *hovering* over user ``i`` (``hover(i)``, index ``i``) or
*on an edge* ``i -> k`` with ``s`` slots left before it hovers over ``k`` (``edge(i, k, s)``, ``1 <= s <
n_ik``; no mid-flight turn). Successors, one slot later: ``hover(i) -> hover(i)`` (stay) or the first slot
of a move over an edge ``(i, k)`` (``edge(i, k, n_ik - 1)``, or ``hover(k)`` when ``n_ik = 1``);
``edge(i, k, s) -> edge(i, k, s - 1)``, and ``edge(i, k, 1) -> hover(k)``. A move over an edge of ``n``
slots thus takes ``n`` dead slots (the departure slot and ``n - 1`` flight slots) and the UAV hovers over
``k`` in slot ``t + n`` (eqs. 9, 11: ``Q_j = gamma^n E V``).

:func:`time_to_reach` gives, for every user ``j`` and position, the fewest slots before the UAV can hover
over ``j``: ``dist(i, j)`` from ``hover(i)`` and ``s + dist(k, j)`` from ``edge(i, k, s)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cw_marl.model.topology import Topology, shortest_travel


@dataclass(frozen=True)
class PositionGraph:
    """``n_users`` hover positions first (index = user), then the edge slots.

    ``edge_from``, ``edge_to``, ``slots_left`` ``[Z]``: for an edge slot its move and the slots left
    (``-1``, ``-1``, ``0`` for a hover position). ``succ_from``, ``succ_to`` ``[E]``: every one-slot
    transition ``z -> z'`` (a hover position's stay is ``z -> z``)."""

    n_users: int
    edge_from: np.ndarray
    edge_to: np.ndarray
    slots_left: np.ndarray
    succ_from: np.ndarray
    succ_to: np.ndarray

    @property
    def n_positions(self) -> int:
        return int(self.slots_left.size)

    @property
    def is_hover(self) -> np.ndarray:
        return self.slots_left == 0


def position_graph(topology: Topology) -> PositionGraph:
    """The positions and one-slot transitions of one UAV on ``topology``."""
    N = topology.n_users
    edge_from, edge_to, left = [-1] * N, [-1] * N, [0] * N
    first: dict[tuple[int, int], int] = {}  # the move's first position after the departure slot
    succ: list[tuple[int, int]] = [(i, i) for i in range(N)]
    for a, b, n in topology.edges:
        for i, k in ((a, b), (b, a)):
            prev = None
            for s in range(n - 1, 0, -1):
                z = len(left)
                edge_from.append(i)
                edge_to.append(k)
                left.append(s)
                if prev is None:
                    first[(i, k)] = z
                else:
                    succ.append((prev, z))
                prev = z
            if prev is None:
                first[(i, k)] = k
            else:
                succ.append((prev, k))
            succ.append((i, first[(i, k)]))
    s_from, s_to = np.array(succ, dtype=np.int64).T
    return PositionGraph(N, np.array(edge_from), np.array(edge_to), np.array(left), s_from, s_to)


def time_to_reach(graph: PositionGraph, topology: Topology) -> np.ndarray:
    """``[N, Z]`` int64: the fewest slots from each position until the UAV hovers over each user."""
    dist = shortest_travel(topology.travel)
    if not np.isfinite(dist).all():
        raise ValueError("the topology must be connected for the position-coupled bound")
    dist = dist.astype(np.int64)
    hover = graph.is_hover
    out = np.empty((graph.n_users, graph.n_positions), dtype=np.int64)
    out[:, hover] = dist[:, :graph.n_users][:, np.flatnonzero(hover)]
    edge = ~hover
    out[:, edge] = graph.slots_left[edge][None, :] + dist[:, graph.edge_to[edge]]
    return out
