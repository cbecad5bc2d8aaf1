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
the range drawn with a seed the training never uses, of the return as a fraction of the best baseline's.

With ``exact_target_states = S`` a drawn world whose capped belief MDP has at most ``S`` states (at most
:data:`~cw_marl.solvers.belief_mdp.MAX_EXACT_USERS` users) is solved by value iteration when drawn
(:func:`exact_solution`), every decision collected there keeps the optimal Q of each target
(``exact_q``) and that world's batches regress the network's Q of every legal target on it
(:func:`~cw_marl.learners.dqn.exact_q_loss`) instead of the TD target: the solver teaches the small
worlds, where two targets' values differ by less than the TD targets' noise.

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
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numba
import numpy as np
import torch

from cw_marl.envs.torchrl_env import ChaseOrWaitTorchEnv
from cw_marl.evaluate import evaluate
from cw_marl.learners.dqn import (
    EXACT_SLICE_KEYS,
    Collector,
    DQNConfig,
    QNetwork,
    epsilon_at,
    exact_q_loss,
    make_opening_replay,
    make_replay,
    n_max_of,
    td_loss,
    training_batch,
)
from cw_marl.learners.dqn_policy import DQNBatchedPolicy, read_checkpoint, save_checkpoint
from cw_marl.learners.world_range import (  # noqa: F401 - the range's names, re-exported for the learner's users
    RECIPES,
    SELECTION_SEED,
    TOPOLOGIES,
    VALIDATION_SEED,
    ZERO_SHOT_SEED,
    WorldRange,
    outside_range,
    warn_outside_range,
)
from cw_marl.model.config import WorldConfig, make_world
from cw_marl.model.validation import ConfigError, check_int
from cw_marl.solvers.belief_mdp import MAX_EXACT_USERS, cap_error, memory_cap_for
from cw_marl.solvers.memory import belief_state_count
from cw_marl.solvers.value_iteration import solve

#: balance_gammas: the weight of a new batch in its discount's running mean loss is 1 - this
LOSS_LEVEL_DECAY = 0.99
#: exact_target_states: the memory cap of a world solved for its targets is cw-marl solve's (cap error
#: <= 1e-3), lowered to fit the states allowed while its cap error stays <= EXACT_CAP_ERROR (a belief off
#: by at most that for a user unseen longer than the cap); the value-iteration tolerance; the largest
#: setting (the solve blocks the collection of the local path while it runs)
EXACT_CAP_ERROR = 0.05
EXACT_TOLERANCE = 1e-4
EXACT_MAX_STATES = 2_000_000


@dataclass(frozen=True)
class UniversalConfig(DQNConfig):
    """The universal network's learner: :class:`~cw_marl.learners.dqn.DQNConfig` (the belief network in
    value units) plus the range of worlds and the pool. ``gamma`` is the discount it acts for where none
    is given; each training world has its own."""

    network: str = "belief"
    value_unit: bool = True
    dueling: bool = True
    route_value: bool = True
    balance_gammas: bool = True             # each discount's TD loss divided by its own running mean
    updates_per_collect: int | None = 4     # gradient steps per collection of the whole pool
    eval_every_frames: int = 500_000
    eval_episodes: int = 500                # per validation world
    total_frames: int = 200_000_000         # --minutes stops earlier
    pool_worlds: int = 8                    # worlds trained on at once (batch_envs / pool_worlds copies each)
    world_frames: int = 60_000              # decisions of one world before a fresh draw replaces it
    validation_worlds: int = 6
    validation_max_users: int = 32          # the validation worlds' N is at most this (evaluations stay cheap)
    selection_worlds: int = 0               # select_top: 0 re-scores the candidates on the validation worlds;
                                            # k > 0 on k worlds of SELECTION_SEED by the capped score (score)
    # a drawn world whose capped belief MDP (the oracle's, cap_error <= EXACT_CAP_ERROR) has at most this many
    # states is solved by value iteration when drawn, and its batches regress every legal target's Q on
    # the exact Q* (exact_q_loss) instead of the TD target; 0: every world learns by TD
    exact_target_states: int = 0
    # the range of worlds (WorldRange's fields, its defaults)
    n_min: int = WorldRange.n_min
    n_max: int = WorldRange.n_max
    topologies: tuple[str, ...] = WorldRange.topologies
    travel_max: int = WorldRange.travel_max
    gammas: tuple[float, ...] = WorldRange.gammas
    recipes: tuple[str, ...] = WorldRange.recipes

    def validated(self) -> UniversalConfig:
        super().validated()
        if not isinstance(self.balance_gammas, bool):
            raise ConfigError(f"balance_gammas must be true or false, got {self.balance_gammas!r}")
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
        check_int("selection_worlds", self.selection_worlds, 0)
        check_int("exact_target_states", self.exact_target_states, 0, EXACT_MAX_STATES)
        check_int("validation_max_users", self.validation_max_users, 3)
        self.world_range().validated()
        return self

    def world_range(self) -> WorldRange:
        return WorldRange(**{f.name: getattr(self, f.name) for f in fields(WorldRange)})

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


def exact_solution(world: WorldConfig, gamma: float, max_states: int):
    """The world's exact solution (value iteration on the capped belief MDP, ``cap_error <= 1e-3`` or, to
    fit ``max_states`` states, ``<=`` :data:`EXACT_CAP_ERROR`), or None where none fits
    (``exact_target_states``)."""
    if (max_states <= 0 or world.n_uavs != 1 or world.horizon or world.has_battery
            or world.n_users > MAX_EXACT_USERS):
        return None
    K, shortest = memory_cap_for(world, 1e-3), int(world.topology.travel.max()) + 1
    while K > shortest and belief_state_count(world.n_users, K) > max_states:
        K -= 1
    if belief_state_count(world.n_users, K) > max_states or cap_error(world, K) > EXACT_CAP_ERROR:
        return None
    # on one thread: the sweeps' parallel loops beside the training processes' own threads oversubscribe
    # the cores, and OpenMP workers that wait on each other make a solve of seconds take minutes. numba's
    # OpenMP layer and torch share one runtime, and numba's first use starts it with every core: torch's
    # count is read before and put back after
    torch_threads = torch.get_num_threads()
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        return solve(world, gamma, K, tolerance=EXACT_TOLERANCE)
    finally:
        numba.set_num_threads(threads)
        torch.set_num_threads(torch_threads)


def world_config(cfg: UniversalConfig, gamma: float) -> DQNConfig:
    """The learner of one pool world: ``batch_envs / pool_worlds`` copies, its share of the replay and of
    the episode openings, at the world's own discount."""
    copies = cfg.batch_envs // cfg.pool_worlds
    return replace(cfg.dqn_config(gamma), batch_envs=copies,
                   replay_frames=max(cfg.replay_frames // cfg.pool_worlds, copies * cfg.slice_len * 4),
                   opening_replay=max(1, cfg.opening_replay // cfg.pool_worlds))


@dataclass
class CollectedWorld:
    """The collection side of one pool world: its env copies and collector (the exploring policy on a view
    of the collecting network)."""

    key: str
    world: WorldConfig
    gamma: float
    about: dict
    egreedy: object
    collector: Collector
    frames: int = 0         # decisions collected here
    announced: bool = False  # the learner was told of this world (``new`` in a collection)


class WorldCollector:
    """The collection side of (part of) the pool: ``n_worlds`` worlds drawn from the range with ``seed``,
    each replaced by a fresh draw after ``world_frames`` decisions, collected with ``network``'s exploring
    policy. ``network`` is the learner's own (the local path: no copy of the weights) or a Ray actor's copy
    (:class:`RayWorldCollector`). :meth:`collect` hands back what the learner's replays need."""

    def __init__(self, cfg: UniversalConfig, network: QNetwork, seed: tuple[int, ...], n_worlds: int,
                 name: str = "local", stagger: int = 0):
        logging.getLogger("torchrl").setLevel(logging.WARNING)  # a line per new world's replay otherwise
        self.cfg, self.network, self.name = cfg, network, name
        self.rng = np.random.default_rng(list(seed))
        self.count = 0
        self.worlds = []
        for i in range(n_worlds):
            w = self._new_world(0)
            # staggered: one world of the whole pool at a time is replaced
            w.frames = (stagger + i) * cfg.world_frames // cfg.pool_worlds
            self.worlds.append(w)

    def _new_world(self, frames: int) -> CollectedWorld:
        cfg = self.cfg
        world, gamma, about = cfg.world_range().draw(self.rng, cfg.max_slots)
        exact = exact_solution(world, gamma, cfg.exact_target_states)
        about = {**about, "exact": exact is not None}
        if exact is not None:  # the cap its targets were solved with, to audit
            about.update(memory_cap=exact.memory_cap, cap_error=float(exact.cap_error))
        dcfg = world_config(cfg, gamma)
        view = self.network.on_world(world, gamma)
        env = ChaseOrWaitTorchEnv(batch_size=dcfg.batch_envs, seed=int(self.rng.integers(0, 2**31 - 1)),
                                  world=world, decision_level=True, random_start=cfg.random_start)
        policy, egreedy = view.exploring(dcfg)
        egreedy.eps.fill_(epsilon_at(cfg, frames))
        collector = Collector(env, view, policy, cfg.hidden, n_max_of(world), world.obs_mode,
                              opening_len=cfg.slice_len if cfg.opening_slices else 0, exact=exact)
        self.count += 1
        return CollectedWorld(f"{self.name}:{self.count}", world, gamma, about, egreedy, collector)

    def collect(self, frames: int) -> list[dict]:
        """One collection of ``steps_per_collect`` decisions a copy in every world, exploring as at
        ``frames``: per world its ``key``, the rows (``batch``), the completed episode openings, and where
        the world is new, ``new = (env keywords, gamma, about)`` and the key it replaced (``retired``)."""
        cfg = self.cfg
        out = []
        for i, w in enumerate(self.worlds):
            new = retired = None
            if w.frames >= cfg.world_frames:
                retired = w.key
                w = self.worlds[i] = self._new_world(frames)
            if not w.announced:
                new, w.announced = (w.world.env_kwargs(), w.gamma, w.about), True
            w.egreedy.eps.fill_(epsilon_at(cfg, frames))
            batch = w.collector.collect(cfg.steps_per_collect)
            w.frames += batch.numel()
            out.append({"key": w.key, "batch": batch, "openings": w.collector.take_openings(), "new": new,
                        "retired": retired, "frames": batch.numel(), "slots": int(batch["slots"].sum())})
        return out


class RayWorldCollector:
    """A :class:`WorldCollector` in a Ray actor (``ray.remote(RayWorldCollector)``): its own copy of the
    network, whose weights the learner sends with every collection."""

    def __init__(self, cfg_dict: dict, world_kwargs: dict, seed: tuple[int, ...], n_worlds: int, name: str,
                 stagger: int):
        torch.set_num_threads(1)
        cfg = UniversalConfig.from_dict(cfg_dict)
        world = make_world(**world_kwargs)
        self.network = QNetwork(world.n_users, cfg.dqn_config(), world.obs_mode, travel=world.topology.travel,
                                activity=(world.activity.p, world.activity.q), reward=world.reward)
        self.inner = WorldCollector(cfg, self.network, seed, n_worlds, name, stagger)

    def collect(self, weights: dict, frames: int) -> list[dict]:
        self.network.load_state_dict(weights)
        with torch.no_grad():
            return self.inner.collect(frames)


@dataclass
class ReplayWorld:
    """The learning side of one pool world: its replay and the online and target networks' views of it."""

    world: WorldConfig
    gamma: float
    about: dict
    cfg: DQNConfig          # the learner at this world's gamma
    online: QNetwork        # the online network's layers on this world
    replay: object
    openings: object
    steps: int = 0          # decisions per copy in the replay
    target: QNetwork | None = None
    target_of: object = None
    exact: bool = False     # its rows hold exact_q (exact_target_states): trained by exact_q_loss


class UniversalAlgorithm:
    """The universal learner as an :class:`~cw_marl.learners.offpolicy.Algorithm` (module docstring).
    ``world`` is the checkpoint's own world (the first validation world; :func:`representative_world`).

    ``collectors``: 0 collects in this process (the default); ``k >= 1`` runs the pool's worlds on ``k``
    Ray actors (:class:`RayWorldCollector`, each ``pool_worlds / k`` of them), at ``address`` (``"auto"``,
    ``HOST:PORT``, or None: a local Ray instance), the learner and its replays staying in this process. An
    actor that dies is replaced by a fresh one (new worlds), its worlds' replays dropped, and the run goes
    on (``replaced_actors``)."""

    kind = "universal"

    def __init__(self, world: WorldConfig, cfg: UniversalConfig, collectors: int = 0, address: str | None = None):
        self.cfg = cfg.validated()
        self.world = world
        self.validation = validation_set(self.cfg)
        self.online = QNetwork(world.n_users, self.cfg.dqn_config(), world.obs_mode, travel=world.topology.travel,
                               activity=(world.activity.p, world.activity.q), reward=world.reward)
        self.collectors = check_int("collectors", collectors, 0, self.cfg.pool_worlds)
        self.address = address
        self.replays: dict[str, ReplayWorld] = {}
        self.drawn: list[dict] = []  # every world trained on, in order
        self.replaced_actors = 0
        self.actors: list = []
        self.loss_level: dict[tuple[float, bool], float] = {}  # balance_gammas: running mean loss by (gamma, exact)
        self._references: dict[tuple[int, int], list[float]] = {}  # the validation worlds' by (episodes, seed)
        self.selection = (validation_set(replace(self.cfg, validation_worlds=self.cfg.selection_worlds),
                                         seed=SELECTION_SEED) if self.cfg.selection_worlds else [])
        self._selection_refs: dict[tuple[int, int], list[float]] = {}

    # --------------------------------------------------------------------------------- the pool
    def start(self, env_seed: int, frames: int) -> None:
        cfg = self.cfg
        self.gen = torch.Generator().manual_seed(int(np.random.default_rng([cfg.seed, frames, 1]).integers(0, 2**62)))
        self.replays = {}
        if self.collectors == 0:
            self.local = WorldCollector(cfg, self.online, (cfg.seed, frames), cfg.pool_worlds)
            self.actors = []
        else:
            import ray

            if not ray.is_initialized():
                kw = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
                if self.address is None:
                    kw.update(num_cpus=self.collectors, object_store_memory=256 * 2**20)
                ray.init(address=self.address, **kw)
            self.remote = ray.remote(num_cpus=1, max_restarts=0)(RayWorldCollector)
            self.actors = [self._actor(i, frames, 0) for i in range(self.collectors)]

    def _share(self, i: int) -> int:
        """Pool worlds of actor ``i`` (the pool split as evenly as it goes)."""
        return len(range(i, self.cfg.pool_worlds, self.collectors))

    def _actor(self, i: int, frames: int, generation: int):
        cfg = self.cfg
        return self.remote.remote(cfg.to_dict(), self.world.env_kwargs(), (cfg.seed, frames, i, generation),
                                  self._share(i), f"actor{i}.{generation}", i)

    def collect(self, frames: int) -> tuple[int, int]:
        if not self.actors:
            parts = self.local.collect(frames)
        else:
            parts = self._collect_remote(frames)
        got = slots = 0
        for part in parts:
            if part["retired"] is not None:
                self.replays.pop(part["retired"], None)
            if part["new"] is not None:
                self._add_world(part["key"], *part["new"])
            rw = self.replays[part["key"]]
            rw.replay.extend(part["batch"])
            if rw.openings is not None and part["openings"] is not None:
                rw.openings.extend(part["openings"])
            rw.steps += self.cfg.steps_per_collect
            got += part["frames"]
            slots += part["slots"]
        self._epsilon = epsilon_at(self.cfg, frames + got)
        return got, slots

    def _add_world(self, key: str, world_kwargs: dict, gamma: float, about: dict) -> None:
        world = make_world(**world_kwargs)
        dcfg = world_config(self.cfg, gamma)
        self.drawn.append(about)
        self.replays[key] = ReplayWorld(world, gamma, about, dcfg, self.online.on_world(world, gamma),
                                        make_replay(dcfg), make_opening_replay(dcfg) if dcfg.opening_slices else None,
                                        exact=bool(about.get("exact", False)))

    def _collect_remote(self, frames: int) -> list[dict]:
        import ray

        weights = ray.put({k: v.detach().clone() for k, v in self.online.state_dict().items()})
        refs = [a.collect.remote(weights, frames) for a in self.actors]
        parts = []
        for i, ref in enumerate(refs):
            try:
                parts += ray.get(ref)
            except ray.exceptions.RayError:  # the actor died (or its node): a fresh one takes its place
                self.replaced_actors += 1
                for key in [k for k in self.replays if k.startswith(f"actor{i}.")]:
                    del self.replays[key]
                self.actors[i] = self._actor(i, frames, self.replaced_actors)
        return parts

    def close(self) -> None:
        """Stop the Ray actors (the local path holds nothing to stop)."""
        if self.actors:
            import ray

            for a in self.actors:
                ray.kill(a)
            self.actors = []

    @property
    def epsilon(self) -> float:
        return float(getattr(self, "_epsilon", self.cfg.eps_start))

    def _ready(self) -> list[ReplayWorld]:
        return [r for r in self.replays.values() if r.steps >= self.cfg.slice_len + self.cfg.steps_per_collect]

    def ready(self) -> bool:
        """Whether a world of the pool holds a slice (the loop's updates wait for one: after a resume every
        world starts empty)."""
        return bool(self._ready())

    def loss(self, target: QNetwork) -> tuple[torch.Tensor, dict]:
        ready = self._ready()
        if not ready:
            raise ConfigError("no world of the pool holds a slice yet: raise learning_starts")
        rw = ready[int(torch.randint(len(ready), (1,), generator=self.gen))]
        if rw.target_of is not target:
            rw.target, rw.target_of = target.on_world(rw.world, rw.gamma), target
        if rw.exact:
            loss, info = exact_q_loss(rw.online, training_batch(rw.replay, rw.openings, rw.cfg, EXACT_SLICE_KEYS),
                                      rw.cfg)
        else:
            loss, info = td_loss(rw.online, rw.target, training_batch(rw.replay, rw.openings, rw.cfg), rw.cfg)
        if self.cfg.balance_gammas:
            # in units of R / (1 - gamma) the TD error of one slot's reward is about (1 - gamma) R: a batch of a
            # gamma-0.9 world weighs 100 times one of gamma 0.99 in the squared loss, and the shared layers
            # learn the short horizons only. Divided by its discount's running mean, every discount's loss
            # is O(1), and the gradient a target's advantage gets is in units of R at every gamma
            # (the exact regression, noise-free, keeps a level of its own)
            level_key = (rw.gamma, rw.exact)
            level = self.loss_level.get(level_key)
            now = float(loss.detach())
            level = now if level is None else LOSS_LEVEL_DECAY * level + (1.0 - LOSS_LEVEL_DECAY) * now
            self.loss_level[level_key] = level
            info["loss_unbalanced"] = now
            loss = loss / max(level, 1e-12)
        return loss, info

    # ---------------------------------------------------------------------------- evaluation, files
    #: what :meth:`score` measures (kept in the checkpoints: :func:`cw_marl.learners.offpolicy.score_name`)
    score_name = "fraction_of_best_baseline"

    def score(self, module: QNetwork, episodes: int, seed: int) -> tuple[float, float]:
        """Mean over the validation worlds of the return as a fraction of the best baseline's there
        (:func:`reference_return`, on the same episodes), and its 95% CI (the worlds' CIs, independent,
        combined). What the zero-shot study asks of the network, unlike a mean return in value units, in which
        one world where every policy scores high outweighs a world where the network fails. With
        ``select_top`` and ``selection_worlds``, the first call also computes the selection worlds'
        references, so that the budget's reserve for the selection (:attr:`selection_cost`) is the
        candidates' evaluations alone."""
        if self.cfg.select_top and self.cfg.selection_worlds:
            self.selection_references()
        return fraction_of_best(module, self.validation, self.references(episodes, seed), episodes, seed)

    def select_score(self, module: QNetwork, episodes: int, seed: int) -> tuple[float, float]:
        """The final selection's score of a candidate (:func:`cw_marl.learners.offpolicy.select_best`):
        :meth:`score` on new episodes where ``selection_worlds`` is 0; otherwise the mean over the
        ``selection_worlds`` worlds of :data:`SELECTION_SEED` of the fraction of the best baseline **capped at
        1**. The zero-shot bars ask for every world near its best: capped, a world above its best baseline
        cannot make up for one below it, and worlds the validation never saw choose among the networks
        it ranked (the validation's maximum over a run's evaluations favours what those 15 worlds reward)."""
        if not self.cfg.selection_worlds:
            return self.score(module, episodes, seed)
        return fraction_of_best(module, self.selection, self.selection_references(episodes, seed), episodes, seed,
                                cap=1.0)

    @property
    def selection_cost(self) -> float:
        """A candidate's selection over one validation evaluation, per episode: the ratio of the worlds."""
        return (self.cfg.selection_worlds or self.cfg.validation_worlds) / self.cfg.validation_worlds

    def references(self, episodes: int, seed: int) -> list[float]:
        """The best baseline's mean return on each validation world (computed once per ``episodes, seed``)."""
        key = (episodes, seed)
        if key not in self._references:
            self._references[key] = [reference_return(w, g, episodes, seed) for w, g, _ in self.validation]
        return self._references[key]

    def selection_references(self, episodes: int | None = None, seed: int | None = None) -> list[float]:
        """:meth:`references` of the selection worlds (by default on the selection's own episodes)."""
        from cw_marl.learners.offpolicy import SELECT_SEED

        key = (self.cfg.select_episodes if episodes is None else episodes, SELECT_SEED if seed is None else seed)
        if key not in self._selection_refs:
            self._selection_refs[key] = [reference_return(w, g, key[0], key[1]) for w, g, _ in self.selection]
        return self._selection_refs[key]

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


def fraction_of_best(module: QNetwork, worlds: list[tuple[WorldConfig, float, dict]], references: list[float],
                     episodes: int, seed: int, cap: float | None = None) -> tuple[float, float]:
    """The mean over ``worlds`` of ``module``'s return as a fraction of ``references`` (each world's best
    baseline on the same ``episodes`` of ``seed``), each fraction at most ``cap`` where given, and the 95% CI
    of that mean (the worlds' CIs, independent, combined; a capped world's counts as 0)."""
    means, cis = [], []
    for (world, gamma, _), ref in zip(worlds, references, strict=True):
        ev = evaluate(world, DQNBatchedPolicy(world, module.on_world(world, gamma)), gamma, episodes=episodes,
                      seed=seed, batch_size=min(episodes, 4096))
        fraction, ci = ev.mean_return / ref, ev.ci95 / ref
        if cap is not None and fraction > cap:
            fraction, ci = cap, 0.0
        means.append(fraction)
        cis.append(ci)
    return float(np.mean(means)), float(math.sqrt(sum(c * c for c in cis)) / len(means))


def reference_return(world: WorldConfig, gamma: float, episodes: int, seed: int) -> float:
    """The best mean return of the index and rule baselines (:func:`reference_returns`) on ``world`` over
    ``episodes`` episodes of ``seed``: what a validation world's return is measured against."""
    return max(reference_returns(world, gamma, episodes, seed).values())


def reference_returns(world: WorldConfig, gamma: float, episodes: int, seed: int) -> dict[str, float]:
    """Each index and rule baseline's mean return (myopic, Whittle, head-for-best, always stay, always
    move, by policy name) on ``world`` over ``episodes`` episodes of ``seed``."""
    from cw_marl.policies.baselines import AlwaysMove, AlwaysStay, HeadForBest
    from cw_marl.policies.index import Myopic, Whittle

    baselines = (Myopic(gamma), Whittle(gamma), HeadForBest(gamma), AlwaysStay(), AlwaysMove())
    return {b.name: evaluate(world, b, gamma, episodes=episodes, seed=seed,
                             batch_size=min(episodes, 4096)).mean_return for b in baselines}


def representative_world(cfg: UniversalConfig) -> WorldConfig:
    """The world a universal checkpoint names as its own: the first validation world."""
    return validation_set(cfg)[0][0]


def train_universal(cfg: UniversalConfig, run: str = "universal", logs_dir: str | Path = "logs",
                    minutes: float | None = None, resume: bool | str | Path = False, progress: bool = True,
                    out: str | Path | None = None, force: bool = False, clock: str = "wall", collectors: int = 0,
                    address: str | None = None, init: str | Path | None = None):
    """Train the universal network (:func:`cw_marl.learners.offpolicy.run` with :class:`UniversalAlgorithm`);
    ``collectors`` and ``address``: its collectors as Ray actors (:class:`UniversalAlgorithm`); ``init``: a
    new run from a universal checkpoint's weights (a recipe change that ``resume`` would refuse)."""
    from cw_marl.learners import offpolicy

    cfg = cfg.validated()
    built: list[UniversalAlgorithm] = []

    def algorithm(world: WorldConfig, c: UniversalConfig) -> UniversalAlgorithm:
        built.append(UniversalAlgorithm(world, c, collectors=collectors, address=address))
        return built[-1]

    try:
        return offpolicy.run(algorithm, representative_world(cfg), cfg, run, logs_dir=logs_dir, minutes=minutes,
                             resume=resume, progress=progress, out=out, force=force, clock=clock, init=init)
    finally:
        for algo in built:
            algo.close()
