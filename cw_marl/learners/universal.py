"""One belief network for any world: trained over a distribution of worlds, used on a new one untrained.

The ``belief`` network (:mod:`cw_marl.learners.networks`) scores every target with one set of weights
from what the UAV may know of it: its belief (eqs. 2-3, from the exactly kept ``u`` and ``k``), its model
(``b_H``, eq. 5, and ``lambda = q - p``), the travel to it and the discount (``gamma``, ``gamma ** n``,
the travel-discounted index). No weight is sized by ``N`` or the graph, so the same weights run on any
world; the world (travel, ``p``, ``q``, ``R``) and ``gamma`` are inputs (:meth:`QNetwork.on_world`).
With ``value_unit`` its head learns ``Q`` in units of ``R / (1 - gamma)``, one scale for every
discount and reward, and the TD loss is measured in those units.

:class:`UniversalAlgorithm` trains it with the shared off-policy loop (:func:`cw_marl.learners.offpolicy.run`)
on a **pool** of ``pool_worlds`` worlds drawn from :class:`WorldRange`, each with its own env copies
(``batch_envs / pool_worlds``), collector and slice replay (slices of one world share its ``N``). A world
is trained on for ``world_frames`` decisions, then replaced by a fresh draw; the pool starts staggered, so
one world at a time is new. Each gradient step takes its batch from one world of the pool with enough
data, drawn uniformly. The training-time evaluation is the mean, over ``validation_worlds`` worlds of
the range drawn with a seed the training never uses, of the return in units of ``R / (1 - gamma)``.

The checkpoint is an ordinary ``cw-marl-dqn`` one (:func:`cw_marl.learners.dqn_policy.save_checkpoint`):
its ``world`` is the first validation world (what it flies where no world is given), its ``learner`` the
:class:`~cw_marl.learners.dqn.DQNConfig` part, and ``universal`` the whole :class:`UniversalConfig`, which
marks it as trained for a range: loaded for another world it acts for the discount it is given
(:func:`cw_marl.learners.dqn_policy.network_from_checkpoint`), and warns where the world lies outside
the range it was trained on (:func:`outside_range`).
"""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch

from cw_marl.envs.torchrl_env import ChaseOrWaitTorchEnv
from cw_marl.evaluate import evaluate
from cw_marl.learners.dqn import (
    Collector,
    DQNConfig,
    QNetwork,
    epsilon_at,
    make_opening_replay,
    make_replay,
    n_max_of,
    td_loss,
    training_batch,
)
from cw_marl.learners.dqn_policy import DQNBatchedPolicy, read_checkpoint, save_checkpoint
from cw_marl.model import topology
from cw_marl.model.config import WorldConfig, make_world
from cw_marl.model.draws import draw_users
from cw_marl.model.validation import ConfigError, check_choice, check_int, check_real

#: the topologies a universal network is trained on
TOPOLOGIES = ("line", "ring", "grid", "geometric", "complete")
#: the users' recipes: the many-users study's hot/sticky/fast mixture (cw_marl/model/draws.py), and
#: uniform draws with p < q
RECIPES = ("mixture", "uniform")
#: seeds of the validation worlds (the training-time evaluation) and of the zero-shot study's worlds
#: (train/universal.py): the training's own draws use ``[seed, frames, ...]`` streams, never these
VALIDATION_SEED, ZERO_SHOT_SEED = 31_337, 4_242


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


@dataclass(frozen=True)
class UniversalConfig(DQNConfig):
    """The universal network's learner: :class:`~cw_marl.learners.dqn.DQNConfig` (the belief network in
    value units) plus the range of worlds and the pool. ``gamma`` is the discount it acts for where none
    is given; each training world has its own."""

    network: str = "belief"
    value_unit: bool = True
    updates_per_collect: int | None = 4     # gradient steps per collection of the whole pool
    eval_every_frames: int = 500_000
    eval_episodes: int = 500                # per validation world
    total_frames: int = 200_000_000         # --minutes stops earlier
    pool_worlds: int = 8                    # worlds trained on at once (batch_envs / pool_worlds copies each)
    world_frames: int = 60_000              # decisions of one world before a fresh draw replaces it
    validation_worlds: int = 6
    validation_max_users: int = 32          # the validation worlds' N is at most this (evaluations stay cheap)
    n_min: int = 3
    n_max: int = 128
    topologies: tuple[str, ...] = TOPOLOGIES
    travel_max: int = 4
    gammas: tuple[float, ...] = (0.9, 0.95, 0.99)
    recipes: tuple[str, ...] = RECIPES

    def validated(self) -> UniversalConfig:
        super().validated()
        if self.network != "belief" or not self.value_unit:
            raise ConfigError("the universal learner trains network = 'belief' with value_unit = true")
        check_int("pool_worlds", self.pool_worlds, 1, self.batch_envs)
        if self.batch_envs % self.pool_worlds:
            raise ConfigError(f"batch_envs must be a multiple of pool_worlds = {self.pool_worlds}, "
                              f"got {self.batch_envs}")
        check_int("world_frames", self.world_frames, self.batch_envs // self.pool_worlds * self.slice_len * 2)
        first = self.batch_envs * (self.slice_len + self.steps_per_collect)
        if self.learning_starts < first:  # every world of the first pool then holds a slice
            raise ConfigError(f"learning_starts must be >= batch_envs x (slice_len + steps_per_collect) = {first} "
                              f"for the universal learner, got {self.learning_starts}")
        check_int("validation_worlds", self.validation_worlds, 1)
        check_int("validation_max_users", self.validation_max_users, 3)
        self.world_range().validated()
        return self

    def world_range(self) -> WorldRange:
        return WorldRange(self.n_min, self.n_max, tuple(self.topologies), self.travel_max, tuple(self.gammas),
                          tuple(self.recipes))

    def dqn_config(self, gamma: float | None = None) -> DQNConfig:
        """The :class:`DQNConfig` part (what a checkpoint's ``learner`` holds), at ``gamma`` if given."""
        names = {f.name for f in fields(DQNConfig)}
        d = {k: v for k, v in self.to_dict().items() if k in names}
        if gamma is not None:
            d["gamma"] = float(gamma)
        return DQNConfig(**d)

    @classmethod
    def from_dict(cls, d: dict) -> UniversalConfig:
        d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return super().from_dict(d)


def validation_set(cfg: UniversalConfig, seed: int = VALIDATION_SEED) -> list[tuple[WorldConfig, float, dict]]:
    """``validation_worlds`` worlds of the range with ``N <= validation_max_users``, from ``seed``; the
    topologies and discounts go round in turn, so a few worlds already cover them."""
    rng = np.random.default_rng(seed)
    base = cfg.world_range()
    out = []
    for i in range(cfg.validation_worlds):
        r = replace(base, n_max=min(base.n_max, max(base.n_min, cfg.validation_max_users)),
                    topologies=(base.topologies[i % len(base.topologies)],),
                    gammas=(base.gammas[i % len(base.gammas)],))
        out.append(r.draw(rng, cfg.max_slots))
    return out


@dataclass
class PoolWorld:
    """One world of the training pool: its env copies, collector, replay and the network's view of it."""

    world: WorldConfig
    gamma: float
    about: dict
    cfg: DQNConfig          # the learner at this world's gamma
    online: QNetwork        # the online network's layers on this world
    egreedy: object
    collector: Collector
    replay: object
    openings: object
    frames: int = 0         # decisions collected here
    steps: int = 0          # decisions per copy
    target: QNetwork | None = None
    target_of: object = None


class UniversalAlgorithm:
    """The universal learner as an :class:`~cw_marl.learners.offpolicy.Algorithm` (module docstring).
    ``world`` is the checkpoint's own world (the first validation world; :func:`representative_world`)."""

    kind = "universal"

    def __init__(self, world: WorldConfig, cfg: UniversalConfig):
        self.cfg = cfg.validated()
        self.world = world
        self.validation = validation_set(self.cfg)
        self.online = QNetwork(world.n_users, self.cfg.dqn_config(), world.obs_mode, travel=world.topology.travel,
                               activity=(world.activity.p, world.activity.q), reward=world.reward)
        self.pool: list[PoolWorld] = []
        self.drawn: list[dict] = []  # every world trained on, in order (run.json's "worlds": the run's record)

    # --------------------------------------------------------------------------------- the pool
    def start(self, env_seed: int, frames: int) -> None:
        cfg = self.cfg
        logging.getLogger("torchrl").setLevel(logging.WARNING)  # a line per new world's replay otherwise
        self.rng = np.random.default_rng([cfg.seed, frames])      # a resumed run draws worlds of its own
        self.gen = torch.Generator().manual_seed(int(self.rng.integers(0, 2**62)))
        self.env_seed = env_seed
        self.pool = []
        for i in range(cfg.pool_worlds):
            slot = self._new_world(frames)
            slot.frames = i * cfg.world_frames // cfg.pool_worlds  # staggered: one world at a time is replaced
            self.pool.append(slot)

    def _new_world(self, frames: int) -> PoolWorld:
        cfg = self.cfg
        world, gamma, about = cfg.world_range().draw(self.rng, cfg.max_slots)
        self.drawn.append(about)
        copies = cfg.batch_envs // cfg.pool_worlds
        dcfg = replace(cfg.dqn_config(gamma), batch_envs=copies,
                       replay_frames=max(cfg.replay_frames // cfg.pool_worlds, copies * cfg.slice_len * 4),
                       opening_replay=max(1, cfg.opening_replay // cfg.pool_worlds))
        view = self.online.on_world(world, gamma)
        env = ChaseOrWaitTorchEnv(batch_size=copies, seed=int(self.rng.integers(0, 2**31 - 1)), world=world,
                                  decision_level=True, random_start=cfg.random_start)
        policy, egreedy = view.exploring(dcfg)
        egreedy.eps.fill_(epsilon_at(cfg, frames))
        collector = Collector(env, view, policy, cfg.hidden, n_max_of(world), world.obs_mode,
                              opening_len=cfg.slice_len if cfg.opening_slices else 0)
        return PoolWorld(world, gamma, about, dcfg, view, egreedy, collector, make_replay(dcfg),
                         make_opening_replay(dcfg) if cfg.opening_slices else None)

    def collect(self, frames: int) -> tuple[int, int]:
        cfg = self.cfg
        got = slots = 0
        for i, slot in enumerate(self.pool):
            if slot.frames >= cfg.world_frames:
                slot = self.pool[i] = self._new_world(frames)
            slot.egreedy.eps.fill_(epsilon_at(cfg, frames))
            batch = slot.collector.collect(cfg.steps_per_collect)
            slot.replay.extend(batch)
            opening = slot.collector.take_openings()
            if slot.openings is not None and opening is not None:
                slot.openings.extend(opening)
            n = slot.cfg.batch_envs * cfg.steps_per_collect
            slot.frames += n
            slot.steps += cfg.steps_per_collect
            got += n
            slots += int(batch["slots"].sum())
        self._epsilon = epsilon_at(cfg, frames + got)
        return got, slots

    @property
    def epsilon(self) -> float:
        return float(getattr(self, "_epsilon", self.cfg.eps_start))

    def loss(self, target: QNetwork) -> tuple[torch.Tensor, dict]:
        ready = [s for s in self.pool if s.steps >= self.cfg.slice_len + self.cfg.steps_per_collect]
        if not ready:
            raise ConfigError("no world of the pool holds a slice yet: raise learning_starts")
        slot = ready[int(torch.randint(len(ready), (1,), generator=self.gen))]
        if slot.target_of is not target:
            slot.target, slot.target_of = target.on_world(slot.world, slot.gamma), target
        return td_loss(slot.online, slot.target, training_batch(slot.replay, slot.openings, slot.cfg), slot.cfg)

    # ---------------------------------------------------------------------------- evaluation, files
    def score(self, module: QNetwork, episodes: int, seed: int) -> tuple[float, float]:
        """Mean return over the validation worlds, in units of ``R / (1 - gamma)`` (each world's return
        times ``(1 - gamma) / R``), and its 95% CI (the worlds' CIs, independent, combined)."""
        means, cis = [], []
        for world, gamma, _ in self.validation:
            ev = evaluate(world, DQNBatchedPolicy(world, module.on_world(world, gamma)), gamma, episodes=episodes,
                          seed=seed, batch_size=min(episodes, 4096))
            unit = (1.0 - gamma) / world.reward
            means.append(ev.mean_return * unit)
            cis.append(ev.ci95 * unit)
        k = len(means)
        return float(np.mean(means)), float(math.sqrt(sum(c * c for c in cis)) / k)

    def greedy_policy(self, module: QNetwork) -> DQNBatchedPolicy:
        return DQNBatchedPolicy(self.world, module)

    def save(self, path: Path, module: QNetwork, **extra) -> Path:
        return save_checkpoint(path, self.world, self.cfg.dqn_config(), module, universal=self.cfg.to_dict(),
                               worlds_trained=len(self.drawn), **extra)

    def read_last(self, path: Path) -> dict:
        blob = read_checkpoint(path)
        if "universal" not in blob:
            raise ConfigError(f"--resume: {path} is not a universal network's checkpoint")
        return {**blob, "learner": dict(blob["universal"])}


def representative_world(cfg: UniversalConfig) -> WorldConfig:
    """The world a universal checkpoint names as its own: the first validation world."""
    return validation_set(cfg)[0][0]


def train_universal(cfg: UniversalConfig, run: str = "universal", logs_dir: str | Path = "logs",
                    minutes: float | None = None, resume: bool | str | Path = False, progress: bool = True,
                    out: str | Path | None = None, force: bool = False, clock: str = "wall"):
    """Train the universal network (:func:`cw_marl.learners.offpolicy.run` with :class:`UniversalAlgorithm`)."""
    from cw_marl.learners import offpolicy

    cfg = cfg.validated()
    return offpolicy.run(UniversalAlgorithm, representative_world(cfg), cfg, run, logs_dir=logs_dir, minutes=minutes,
                         resume=resume, progress=progress, out=out, force=force, clock=clock)
