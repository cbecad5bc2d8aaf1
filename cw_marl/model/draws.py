"""Seeded draws of large untuned worlds (issue 14, "Untuned large worlds"; ``train/many_users.py``).

The design: every user count of :data:`DRAW_USERS` (8 to 128) on each of :data:`DRAW_TOPOLOGIES` (ring,
line, random geometric graph), 15 worlds in all, each with a discount from :data:`DRAW_GAMMAS` such that
every user count and every topology meets all three discounts (``gamma`` index ``(a + b) mod 3`` for user
count ``a`` and topology ``b``). Draw ``i >= 15`` repeats the design with fresh random users and graphs.

Users come from a mixture of three kinds (:data:`MIXTURE`; ``p = P(0 -> 1)``, ``q = P(1 -> 1)``, eq. 1):

- **hot** (a minority, ``max(1, floor(0.15 N))`` users): often active and correlated,
  ``p ~ U(0.30, 0.50)``, ``q ~ U(0.80, 0.90)``: active about 60-83% of the time (``p / (1 - q + p)``);
- **sticky** (half of the rest, rounded down): long spells, ``p ~ U(0.01, 0.05)``, ``q ~ U(0.95, 0.99)``
  (``q >= 0.95``; the chain's memory ``q - p`` is 0.90-0.98);
- **fast** (the others): fast mixing, ``p ~ U(0.15, 0.35)``, ``q = p + U(0.02, 0.12)`` (the model needs
  ``q > p``; the chain's memory ``q - p`` is at most 0.12, so what was seen of them is forgotten within a
  slot or two).

The kinds are shuffled over the users. Travel: a ring or line has one travel time for all edges,
``travel_slots ~ U{1, 2, 3}``; a geometric graph has travel slots from distance (1..4,
:func:`cw_marl.model.topology.geometric`, its own ``graph_seed``). All of it is deterministic from the
study seed: draw ``i`` uses ``numpy.random.default_rng([seed, i])``.

**Complete graphs** (draws :data:`COMPLETE_FIRST_ID` and on, :func:`complete_draws`): every pair of users
joined by one edge of ``U{1, 2, 3}`` travel slots (its own ``travel_seed``), N in :data:`COMPLETE_USERS`,
the same users' recipe, and the discount the design gives a fourth topology (index 3). There any good user
is one short flight from any other, so the upper bounds are tight (docs/theory.md, 6.4) and a policy is
measured against a certificate, not only against other policies.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cw_marl.model import topology
from cw_marl.model.config import WorldConfig, make_world
from cw_marl.model.topology import Topology
from cw_marl.model.validation import check_int

DRAW_USERS = (8, 16, 32, 64, 128)
DRAW_TOPOLOGIES = ("ring", "line", "geometric")
DRAW_GAMMAS = (0.9, 0.95, 0.99)
#: draws in one pass of the design (every user count x every topology)
DESIGN_SIZE = len(DRAW_USERS) * len(DRAW_TOPOLOGIES)
#: the default study seed of ``train/many_users.py``
STUDY_SEED = 2026
#: fraction of hot users (at least one)
HOT_FRACTION = 0.15
#: ring / line travel slots are drawn uniformly from these
RING_TRAVEL_SLOTS = (1, 2, 3)
#: user counts of the complete-graph family, and the id of its first draw
COMPLETE_USERS = (32, 64, 128)
COMPLETE_FIRST_ID = 100
#: travel slots of each complete-graph edge are drawn uniformly from these
COMPLETE_TRAVEL_SLOTS = (1, 2, 3)


@dataclass(frozen=True)
class UserKind:
    """One kind of user of the mixture: ``p ~ U(p_range)``; ``q ~ U(q_range)``, or where ``q_minus_p``
    is given, ``q = p + U(q_minus_p)``."""

    name: str
    p_range: tuple[float, float]
    q_range: tuple[float, float] | None = None
    q_minus_p: tuple[float, float] | None = None


MIXTURE = (UserKind("hot", (0.30, 0.50), q_range=(0.80, 0.90)),
           UserKind("sticky", (0.01, 0.05), q_range=(0.95, 0.99)),
           UserKind("fast", (0.15, 0.35), q_minus_p=(0.02, 0.12)))


def kind_counts(n_users: int) -> dict[str, int]:
    """How many users of each kind a world of ``n_users`` has: a hot minority of
    ``max(1, floor(HOT_FRACTION N))``, then half the rest sticky (rounded down), the others fast."""
    n_users = check_int("n_users", n_users, 2)
    hot = max(1, int(np.floor(HOT_FRACTION * n_users)))
    sticky = (n_users - hot) // 2
    return {"hot": hot, "sticky": sticky, "fast": n_users - hot - sticky}


def draw_users(n_users: int, rng: np.random.Generator) -> tuple[list[str], list[float], list[float]]:
    """The kinds, ``p`` and ``q`` of ``n_users`` users from :data:`MIXTURE` (rounded to 4 decimals)."""
    counts = kind_counts(n_users)
    kinds = np.array([k.name for k in MIXTURE for _ in range(counts[k.name])])
    kinds = kinds[rng.permutation(n_users)]
    p = np.empty(n_users)
    q = np.empty(n_users)
    for k in MIXTURE:
        sel = kinds == k.name
        m = int(sel.sum())
        p[sel] = rng.uniform(*k.p_range, m)
        q[sel] = rng.uniform(*k.q_range, m) if k.q_range is not None else p[sel] + rng.uniform(*k.q_minus_p, m)
    return kinds.tolist(), p.round(4).tolist(), q.round(4).tolist()


def draw(i: int, seed: int = STUDY_SEED) -> dict:
    """Draw ``i`` of the study with seed ``seed``: a JSON-able dict (``id``, ``topology``, ``n_users``,
    ``gamma``, ``travel_slots`` or ``graph_seed``, ``kinds``, ``p``, ``q``). :func:`world` builds it."""
    i = check_int("draw", i, 0)
    seed = check_int("seed", seed, 0)
    rng = np.random.default_rng([seed, i])
    if i >= COMPLETE_FIRST_ID:
        n_users = COMPLETE_USERS[(i - COMPLETE_FIRST_ID) % len(COMPLETE_USERS)]
        a = DRAW_USERS.index(n_users)
        out = {"id": i, "seed": seed, "topology": "complete", "n_users": n_users,
               "gamma": DRAW_GAMMAS[(a + len(DRAW_TOPOLOGIES)) % len(DRAW_GAMMAS)],
               "travel_seed": int(rng.integers(0, 2**31 - 1))}
        out["kinds"], out["p"], out["q"] = draw_users(n_users, rng)
        return out
    a, b = divmod(i % DESIGN_SIZE, len(DRAW_TOPOLOGIES))
    topology = DRAW_TOPOLOGIES[b]
    n_users = DRAW_USERS[a]
    out: dict = {"id": i, "seed": seed, "topology": topology, "n_users": n_users,
                 "gamma": DRAW_GAMMAS[(a + b) % len(DRAW_GAMMAS)]}
    if topology == "geometric":
        out["graph_seed"] = int(rng.integers(0, 2**31 - 1))
    else:
        out["travel_slots"] = int(rng.choice(RING_TRAVEL_SLOTS))
    out["kinds"], out["p"], out["q"] = draw_users(n_users, rng)
    return out


def draws(n: int = DESIGN_SIZE, seed: int = STUDY_SEED) -> list[dict]:
    """The first ``n`` draws of the study (default: one pass of the design, 15 worlds)."""
    return [draw(i, seed) for i in range(check_int("draws", n, 1))]


def complete_draws(n: int = len(COMPLETE_USERS), seed: int = STUDY_SEED) -> list[dict]:
    """The first ``n`` complete-graph draws (ids from :data:`COMPLETE_FIRST_ID`; default: N = 32, 64, 128)."""
    return [draw(COMPLETE_FIRST_ID + i, seed) for i in range(check_int("complete_draws", n, 0))]


def complete_graph(n_users: int, travel_seed: int) -> Topology:
    """Every pair of ``n_users`` users joined by an edge of ``U{1, 2, 3}`` travel slots (seeded)."""
    n_users = check_int("n_users", n_users, 2)
    rng = np.random.default_rng(check_int("travel_seed", travel_seed, 0))
    slots = rng.choice(COMPLETE_TRAVEL_SLOTS, size=n_users * (n_users - 1) // 2)
    return topology.complete(n_users, [int(n) for n in slots])


def world(d: dict, max_slots: int = 200) -> WorldConfig:
    """The world of a draw (one UAV, reward 1, local observations)."""
    if d["topology"] == "complete":
        return make_world(complete_graph(d["n_users"], d["travel_seed"]), p=d["p"], q=d["q"], max_slots=max_slots)
    graph = {"graph_seed": d["graph_seed"]} if d["topology"] == "geometric" else {"travel_slots": d["travel_slots"]}
    return make_world(d["topology"], d["n_users"], p=d["p"], q=d["q"], max_slots=max_slots, **graph)
