"""The range of worlds a universal network is trained on, and the check of a world against it.

Kept apart from :mod:`cw_marl.learners.universal` (the learner) so that loading a checkpoint
(:func:`cw_marl.learners.dqn_policy.network_from_checkpoint`) can warn about a world outside the range
without importing the learner.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from cw_marl.model import topology
from cw_marl.model.config import WorldConfig, make_world
from cw_marl.model.draws import draw_users
from cw_marl.model.validation import ConfigError, check_choice, check_int, check_real

#: the topologies a universal network is trained on
TOPOLOGIES = ("line", "ring", "grid", "geometric", "complete")
#: the users' recipes: the many-users study's hot/sticky/fast mixture (cw_marl/model/draws.py), and
#: uniform draws with p < q
RECIPES = ("mixture", "uniform")
#: seeds of the validation worlds (the training-time evaluation), of the zero-shot study's worlds
#: (train/universal.py) and of the final selection's worlds (``UniversalConfig.selection_worlds``): the
#: training's own draws use ``[seed, frames, ...]`` streams, never these
VALIDATION_SEED, ZERO_SHOT_SEED, SELECTION_SEED = 31_337, 4_242, 27_182


@dataclass(frozen=True)
class WorldRange:
    """The worlds a universal network is trained on: ``N`` log-uniform in ``[n_min, n_max]``, a topology
    of ``topologies``, travel of ``1 .. travel_max`` slots an edge, users of ``recipes`` and a discount of
    ``gammas`` (each uniformly)."""

    n_min: int = 3
    n_max: int = 128
    topologies: tuple[str, ...] = TOPOLOGIES
    travel_max: int = 4
    gammas: tuple[float, ...] = (0.9, 0.95, 0.99)
    recipes: tuple[str, ...] = RECIPES

    def validated(self) -> WorldRange:
        check_int("n_min", self.n_min, 3)
        check_int("n_max", self.n_max, self.n_min)
        check_int("travel_max", self.travel_max, 1)
        for name, values, allowed in (("topologies", self.topologies, TOPOLOGIES), ("recipes", self.recipes, RECIPES)):
            if not values:
                raise ConfigError(f"{name} must name at least one of {list(allowed)}")
            for v in values:
                check_choice(name, v, allowed)
        if not self.gammas:
            raise ConfigError("gammas must hold at least one discount in (0, 1)")
        for g in self.gammas:
            check_real("gammas", g, 0.0, 1.0, low_open=True, high_open=True)
        return self

    def draw(self, rng: np.random.Generator, max_slots: int = 200) -> tuple[WorldConfig, float, dict]:
        """One world of the range, its discount and a JSON-able description of it."""
        n = int(round(math.exp(rng.uniform(math.log(self.n_min), math.log(self.n_max + 0.5)))))
        n = min(max(n, self.n_min), self.n_max)
        kind = str(rng.choice(self.topologies))
        slots = int(rng.integers(1, self.travel_max + 1))
        if kind in ("line", "ring"):
            graph = getattr(topology, kind)(n, slots)
        elif kind == "grid":
            rows = int(rng.integers(2, max(2, math.isqrt(n)) + 1))
            cols = max(2, n // rows)
            while rows * cols > self.n_max or rows * cols < self.n_min:
                rows, cols = (rows - 1, cols) if rows * cols > self.n_max else (rows, cols + 1)
            n = rows * cols
            n_edges = rows * (cols - 1) + (rows - 1) * cols
            graph = topology.grid(rows, cols, [int(v) for v in rng.integers(1, slots + 1, n_edges)])
        elif kind == "geometric":
            graph = topology.geometric(n, int(rng.integers(0, 2**31 - 1)), travel_slots=slots)
        else:
            graph = topology.complete(n, [int(v) for v in rng.integers(1, slots + 1, n * (n - 1) // 2)])
        recipe = str(rng.choice(self.recipes))
        if recipe == "mixture":
            _, p, q = draw_users(n, rng)
        else:  # uniform with p < q (the model needs q > p): two sorted uniforms at least 0.01 apart
            a = rng.uniform(0.01, 0.98, n)
            b = rng.uniform(0.01, 0.98, n)
            p = np.round(np.minimum(a, b), 4)
            q = np.round(np.maximum(np.maximum(a, b), p + 0.01), 4)
            p, q = p.tolist(), q.tolist()
        gamma = float(rng.choice(self.gammas))
        world = make_world(graph, p=p, q=q, max_slots=max_slots)
        return world, gamma, {"topology": kind, "n_users": n, "travel_max": int(world.topology.travel.max()),
                              "recipe": recipe, "gamma": gamma}


def outside_range(trained: dict, world: WorldConfig, gamma: float) -> list[str]:
    """The one-line notes ``"field: value outside the trained range [lo, hi]"`` for each of ``N``, the
    travel and ``gamma`` of ``world`` that lies outside the universal config ``trained`` (a checkpoint's
    ``universal`` entry); empty inside it."""
    out = []
    n_lo, n_hi = int(trained["n_min"]), int(trained["n_max"])
    if not n_lo <= world.n_users <= n_hi:
        out.append(f"n_users: {world.n_users} outside the trained range [{n_lo}, {n_hi}]")
    travel = int(world.topology.travel.max())
    if travel > int(trained["travel_max"]):
        out.append(f"travel_slots: {travel} outside the trained range [1, {trained['travel_max']}]")
    g_lo, g_hi = min(trained["gammas"]), max(trained["gammas"])
    if not g_lo - 1e-12 <= gamma <= g_hi + 1e-12:
        out.append(f"gamma: {gamma} outside the trained range [{g_lo}, {g_hi}]")
    return out


def warn_outside_range(path: object, trained: dict, world: WorldConfig, gamma: float) -> None:
    """A one-line ``UserWarning`` per field of :func:`outside_range`: the model runs, and says so."""
    for note in outside_range(trained, world, gamma):
        warnings.warn(f"{path}: {note}; the universal network runs there but was measured only inside it "
                      "(docs/dqn.md, 'The universal network')", UserWarning, stacklevel=3)
