"""Families of worlds by pattern, and the key that says two worlds are the same decision problem.

Shared by ``cw-marl compare``, sweeps (``sweeps/*.toml``), the demo and the figures, so none of them has
to import another for it.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence

import numpy as np

from cw_marl.model.config import WorldConfig, make_world
from cw_marl.model.topology import make_topology
from cw_marl.model.validation import ConfigError

#: the user counts of the comparison rings (docs/RESULTS.md, ``cw-marl demo``, sweeps/compare_rings.toml)
RING_USERS = (3, 4, 5, 8, 16, 32)
#: p and q per user pattern; a list is repeated around the ring (the hot/cold pattern of ring5_hotcold)
RING_PATTERNS: dict[str, tuple] = {"homogeneous": (0.2, 0.8), "hotcold": ([0.3, 0.05], [0.9, 0.6])}


def expand_pattern(values: float | Sequence[float], n_users: int, name: str, repeat: bool) -> float | list[float]:
    """A scalar stays a scalar; a list must have ``n_users`` entries, or with ``repeat`` is repeated cyclically."""
    if np.isscalar(values):
        return float(values)
    values = [float(v) for v in values]
    if len(values) == n_users:
        return values
    if not repeat:
        raise ConfigError(f"{name} has {len(values)} values for {n_users} users: give one per user, one value, "
                         f"or --repeat to repeat the list as a pattern")
    return [values[i % len(values)] for i in range(n_users)]


def worlds_for(topology: str, n_users: Sequence[int | None], travel_slots=None, p=0.2, q=0.8, reward: float = 1.0,
               repeat: bool = False, n_uavs: int | Sequence[int] = 1, share_observations: bool = False,
               edges=None, graph_seed: int | None = None, grid=None) -> list[WorldConfig]:
    """One world per user count and fleet size (``n_uavs``: one count or a list, e.g. ``(1, 2, 3, 4)``; the
    worlds ordered by user count, then fleet size), ``p`` / ``q`` expanded by :func:`expand_pattern`.

    ``edges``, ``graph_seed`` and ``grid`` name a general graph as in :func:`make_world`; a user count of
    ``None`` is the graph's own (an edge file's or a grid's users). ``travel_slots=None``: the topology's
    default."""
    fleets = [n_uavs] if np.isscalar(n_uavs) else list(n_uavs)
    if not fleets:
        raise ConfigError("n_uavs: give one or more fleet sizes, e.g. --n-uavs 1,2,3,4")
    graph = {k: v for k, v in (("edges", edges), ("graph_seed", graph_seed), ("grid", grid)) if v is not None}
    out = []
    for N in n_users:
        topo = make_topology(topology, N, travel_slots, **graph)
        N = topo.n_users
        out += [make_world(topo, N, None, expand_pattern(p, N, "p", repeat), expand_pattern(q, N, "q", repeat),
                           reward=reward, n_uavs=M, share_observations=share_observations) for M in fleets]
    return out


def refuse_fleet_checkpoint(path, checkpoint_world: dict, n_uavs: int | Sequence[int] | None) -> None:
    """ConfigError (one line naming ``n_uavs``) where a checkpoint trained for ``checkpoint_world["n_uavs"]``
    UAVs (one for every DQN checkpoint so far) is asked to fly another fleet size; ``None``: not asked."""
    if n_uavs is None:
        return
    asked = [n_uavs] if np.isscalar(n_uavs) else list(n_uavs)
    trained = int(checkpoint_world.get("n_uavs", 1))
    wrong = [int(m) for m in asked if int(m) != trained]
    if wrong:
        raise ConfigError(f"n_uavs: the checkpoint {path} flies {trained} UAV{'s' if trained != 1 else ''} "
                          f"(its n_uavs = {trained}), got --n-uavs {','.join(map(str, asked))}; train a fleet "
                          f"checkpoint with cw-marl train --n-uavs M (compare --n-uavs M runs the fleet rules)")


def ring_worlds(pattern: str, users: Sequence[int] = RING_USERS, travel_slots: int = 2) -> list[WorldConfig]:
    """The comparison rings of one of :data:`RING_PATTERNS` (the pattern repeated around each ring)."""
    if pattern not in RING_PATTERNS:
        raise ConfigError(f"pattern must be one of {', '.join(RING_PATTERNS)}, got {pattern!r}")
    p, q = RING_PATTERNS[pattern]
    return worlds_for("ring", users, travel_slots, p, q, repeat=True)


def world_key(world: WorldConfig) -> dict:
    """The part of the env config that defines the decision problem (not obs_mode / max_slots)."""
    kw = world.env_kwargs()
    kw.pop("obs_mode")
    kw.pop("max_slots")
    return kw


def world_label(world: WorldConfig) -> str:
    """``<topology><N>_<6 hex digits of world_key>``: short, and equal only for the same decision problem."""
    digest = hashlib.sha1(json.dumps(world_key(world), sort_keys=True).encode()).hexdigest()[:6]
    return f"{world.topology.name}{world.n_users}_{digest}"


def same_key(a: dict, b: dict) -> bool:
    """Two :func:`world_key` dicts equal up to 1e-12 in their float lists."""
    if set(a) != set(b):
        return False
    for k in a:
        x, y = a[k], b[k]
        if isinstance(x, list) and isinstance(y, list):
            if len(x) != len(y) or not np.allclose(x, y, rtol=0, atol=1e-12):
                return False
        elif x != y:
            return False
    return True
