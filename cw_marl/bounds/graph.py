"""Travel facts of a topology that the bounds use: the cheapest edge at each user, shortest travel times."""

from __future__ import annotations

import numpy as np

from cw_marl.model.topology import Topology, shortest_travel


def cheapest_edge(topology: Topology) -> np.ndarray:
    """``n_min [N]``: the fewest travel slots of any edge at each user (every arrival at or departure from
    user ``j`` crosses one of its edges)."""
    t = topology.travel
    return np.where(t > 0, t, np.iinfo(np.int64).max).min(axis=1).astype(np.int64)


def distance_from(topology: Topology, sources) -> np.ndarray:
    """``[N]`` shortest travel slots from the nearest of ``sources`` to each user (:func:`shortest_travel`; 0 at the
    sources). A UAV that starts at a source cannot hover over user ``j`` before."""
    return shortest_travel(topology.travel)[np.asarray(sources)].min(axis=0)
