"""The one-UAV recurrent DQN as an :class:`~cw_marl.learners.offpolicy.Algorithm`, and ``cw-marl train``'s
settings (defaults < a TOML config < explicit flags).

:class:`DQNAlgorithm` is what the shared loop (:func:`cw_marl.learners.offpolicy.run`) needs of this learner:
the decision-level torchrl env copies, the collector with its exploring policy, the slice replay (plus the
episode openings), the TD loss of :mod:`cw_marl.learners.dqn`, the greedy policy the evaluator runs and the
``cw-marl-dqn`` checkpoint format (:mod:`cw_marl.learners.dqn_policy`). :func:`train` runs it.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from cw_marl.envs.torchrl_env import ChaseOrWaitTorchEnv
from cw_marl.learners import offpolicy
from cw_marl.learners.config import OffPolicyConfig
from cw_marl.learners.dqn import (
    Collector,
    DQNConfig,
    QNetwork,
    epsilon_at,
    make_opening_replay,
    make_replay,
    mission_of,
    n_max_of,
    td_loss,
    training_batch,
)
from cw_marl.learners.dqn_policy import DQNBatchedPolicy, learner_as_trained, read_checkpoint, save_checkpoint
from cw_marl.learners.offpolicy import TrainResult
from cw_marl.learners.runs import NAME
from cw_marl.model.config import WorldConfig, make_world
from cw_marl.model.validation import ConfigError

#: ``edges`` / ``graph_seed`` / ``grid`` name a general graph (docs/model.md, "Topologies")
ENV_KEYS = ("topology", "n_users", "travel_slots", "p", "q", "reward", "obs_mode", "edges", "graph_seed", "grid",
            "n_uavs", "share_observations", "horizon", "battery_slots", "base", "recharge_slots")


@dataclass(frozen=True)
class TrainDefaults:
    """The defaults of ``cw-marl train``, in one place. Layers, lowest first: these (and
    :class:`~cw_marl.learners.dqn.DQNConfig`'s), a ``--config`` TOML file, explicit flags. So
    ``--config train/X.toml --seed 3`` trains X with seed 3."""

    topology: str = "ring"
    n_users: int | None = None
    travel_slots: int | list[int] | None = None  # the topology's default: 2 (geometric: 4, its longest edge)
    p: float | list[float] = 0.2
    q: float | list[float] = 0.8
    reward: float = 1.0
    n_uavs: int = 1
    share_observations: bool = False     # a fleet with one team memory (--share-observations)
    obs_mode: str = "local"
    edges: list | str | None = None      # topology "graph": an edge list, or a file of one
    graph_seed: int | None = None        # topology "geometric"
    grid: str | list[int] | None = None  # topology "grid": "ROWSxCOLS"
    horizon: int | None = None           # a finite mission (docs/model.md, "A battery and a charging base")
    battery_slots: int | None = None     # a battery: the landing action and the battery as inputs
    base: int | None = None
    recharge_slots: int | None = None

    def env(self) -> dict:
        return asdict(self)


#: flags of ``cw-marl train`` that set a learner field (the others set world fields)
LEARNER_FLAGS = ("gamma", "seed", "network", "user_model")


def read_config(path: str | Path) -> tuple[str | None, dict, dict]:
    """The tables of a TOML experiment: ``name`` (or None), ``[env]`` and ``[learner]``, keys checked."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    unknown = sorted(set(raw) - {"name", "env", "learner", "fleet_learner"})
    if unknown:
        raise ConfigError(f"{path}: unknown top-level key(s) {unknown}; allowed: name, env, learner, fleet_learner")
    env = dict(raw.get("env", {}))
    bad_env = sorted(set(env) - set(ENV_KEYS))
    if bad_env:
        raise ConfigError(f"{path}: unknown [env] key(s) {bad_env}; allowed: {list(ENV_KEYS)}")
    name = raw.get("name")
    if name is not None and not (isinstance(name, str) and re.fullmatch(NAME, name)):
        raise ConfigError(f"{path}: name must be letters, digits, '_', '-' or '.', got {name!r}")
    if isinstance(env.get("edges"), str) and not Path(env["edges"]).is_absolute():
        # an edge file named in the config is found beside it, from whatever folder the run starts
        env["edges"] = str(path.parent / env["edges"])
    return name, env, dict(raw.get("learner", {}))


def read_fleet_learner(path: str | Path) -> dict:
    """The ``[fleet_learner]`` table of a TOML experiment (``FleetDQNConfig`` keys, checked by its
    ``from_dict``; empty if there is none): the fleet learner's settings, as ``[learner]`` is the one-UAV
    learner's."""
    read_config(path)  # the file's own checks first
    table = tomllib.loads(Path(path).read_text()).get("fleet_learner", {})
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: fleet_learner must be a table ([fleet_learner]), got {table!r}")
    return dict(table)


def load_config(path: str | Path) -> tuple[str, WorldConfig, DQNConfig]:
    """A TOML experiment: ``name``, ``[env]`` (world keywords) and ``[learner]`` (every hyper-parameter)."""
    return resolve_options(path, {})


#: the network fields a run started from a checkpoint (``--init``) takes from it: its weights fit only them
INIT_NETWORK_KEYS = ("network", "encoder", "hidden", "head", "previous_position", "user_model", "value_unit", "dueling",
                     "route_value", "index_scores", "value_here", "route_prior")
#: what a fine-tuning run (``--init``) changes from the defaults where the [learner] table does not set them:
#: it starts from a network that already acts well, so little exploration, a lower rate and an early start
FINE_TUNE = {"eps_start": 0.1, "eps_end": 0.02, "eps_frames": 100_000, "lr": 3e-4, "lr_end": 5e-5,
             "learning_starts": 10_000}


def init_learner(path: str | Path) -> dict:
    """The learner settings of a run started from ``path``'s weights (:data:`INIT_NETWORK_KEYS` from the
    checkpoint, :data:`FINE_TUNE`), or a one-line ConfigError where it is not a one-UAV DQN checkpoint."""
    try:
        blob = read_checkpoint(path)
    except ConfigError as exc:
        raise ConfigError(f"--init: {exc}") from None
    learner = learner_as_trained(blob["learner"])
    return {**FINE_TUNE, **{k: learner[k] for k in INIT_NETWORK_KEYS if k in learner}}


def resolve_options(config: str | Path | None, flags: dict, init: str | Path | None = None
                    ) -> tuple[str, WorldConfig, DQNConfig]:
    """The run name, world and learner config of ``cw-marl train``: :class:`TrainDefaults`, then the TOML
    file ``config``, then ``flags`` (world keywords plus ``gamma`` / ``seed``; ``None`` = not given).
    ``init``: a checkpoint whose weights the run starts from: its network fields and :data:`FINE_TUNE`
    come first (a network flag or [learner] key that contradicts them is refused in one line)."""
    defaults = TrainDefaults()
    env = defaults.env()
    learner: dict = {}
    name = None
    if config is not None:
        name, env_t, learner = read_config(config)
        env.update(env_t)
    if init is not None:
        start = init_learner(init)
        for key in INIT_NETWORK_KEYS:
            given = flags.get(key) if flags.get(key) is not None else learner.get(key)
            if given is not None and key in start and given != start[key]:
                raise ConfigError(f"{key}: --init {init} holds a {key} = {start[key]!r} network, got {given!r}")
        learner = {**start, **learner}
    given = {k: v for k, v in flags.items() if v is not None}
    for k, v in given.items():  # world keywords of make_world, or learner fields
        (learner if k in LEARNER_FLAGS else env)[k] = v
    cfg = DQNConfig.from_dict(learner)
    if env.get("share_observations") and (env.get("n_uavs") or 1) < 2:
        raise ConfigError(f"share_observations: one team memory needs a fleet, n_uavs >= 2 (got n_uavs = "
                          f"{env.get('n_uavs') or 1})")
    world = make_world(**env, max_slots=cfg.max_slots)
    if world.horizon is not None and world.horizon > world.max_slots:
        # a finite mission: training episodes run to its end (its last slots are part of the problem)
        from dataclasses import replace

        world = replace(world, max_slots=world.horizon)
    if world.n_uavs == 1:  # the config a run of it records ("auto" and the default sizes resolved)
        cfg = cfg.for_world(world)
    if name is None:
        name = Path(config).stem if config is not None else f"{world.topology.name}{world.n_users}_cli_seed{cfg.seed}"
    return name, world, cfg


def resolve_training(config: str | Path | None, flags: dict, mixer: str | None = None,
                     share_observations: bool = False, init: str | Path | None = None
                     ) -> tuple[str, WorldConfig, OffPolicyConfig]:
    """What ``cw-marl train`` trains: the run name, the world and the learner config, one UAV's
    (:class:`DQNConfig`, :func:`resolve_options`) or, where the world has ``n_uavs > 1`` or a fleet
    option is given (``mixer``, ``share_observations``), the fleet's (:class:`FleetDQNConfig`).

    The fleet's layers, lowest first: its defaults, ``gamma`` and ``seed`` of the one-UAV resolution
    (defaults < ``[learner]`` < flags), the config file's ``[fleet_learner]`` table, then the explicit
    ``gamma``, ``seed`` and ``mixer``. The one-UAV learner's other ``[learner]`` keys and its network flags
    (``network``, ``user_model``) are refused for a fleet in one line rather than ignored."""
    from dataclasses import replace

    from cw_marl.learners.fleet_dqn import FleetDQNConfig

    name, world, cfg = resolve_options(config, flags, init)
    if world.n_uavs == 1 and mixer is None and not share_observations:
        return name, world, cfg
    if init is not None:
        raise ConfigError(f"--init starts the one-UAV DQN from a checkpoint; this run trains a fleet "
                          f"(n_uavs = {world.n_uavs})")
    if world.n_uavs < 2:
        raise ConfigError(f"n_uavs: --mixer and --share-observations train a fleet, give --n-uavs >= 2 (got "
                          f"{world.n_uavs})")
    for key in ("network", "user_model"):
        if flags.get(key):
            raise ConfigError(f"{key}: a one-UAV network setting; the fleet (n_uavs = {world.n_uavs}) has its own "
                              f"network, set in a [fleet_learner] table")
    settings: dict = {"gamma": cfg.gamma, "seed": cfg.seed}
    if config is not None:
        one_uav = sorted(set(read_config(config)[2]) - {"gamma", "seed"})
        if one_uav:
            raise ConfigError(f"learner: {config} sets [learner] key(s) {one_uav}, the one-UAV learner's; a fleet "
                              f"(n_uavs = {world.n_uavs}) reads its settings from a [fleet_learner] table")
        settings.update(read_fleet_learner(config))
    explicit = {"gamma": flags.get("gamma"), "seed": flags.get("seed"), "mixer": mixer}
    settings.update({k: v for k, v in explicit.items() if v is not None})
    if share_observations:
        world = replace(world, share_observations=True)
    return name, world, FleetDQNConfig.from_dict(settings)


def fit(world: WorldConfig, cfg: OffPolicyConfig, name: str, **options) -> TrainResult:
    """Train ``cfg``'s learner on ``world`` (:func:`train` for a :class:`DQNConfig`, the fleet's
    ``train_fleet`` for a ``FleetDQNConfig``); ``options`` are :func:`cw_marl.learners.offpolicy.run`'s."""
    from cw_marl.learners.fleet_train import FleetAlgorithm

    algorithm = DQNAlgorithm if isinstance(cfg, DQNConfig) else FleetAlgorithm
    return offpolicy.run(algorithm, world, cfg, name, **options)


# ---------------------------------------------------------------------------------------- the algorithm
class DQNAlgorithm:
    """One UAV on the decision-level MDP: a frame is a decision of one env copy (eq. 12's ``tau`` slots)."""

    kind = "dqn"

    def __init__(self, world: WorldConfig, cfg: DQNConfig):
        if world.n_uavs != 1:
            raise ConfigError(f"n_uavs must be 1 for the recurrent DQN (it trains one UAV), got {world.n_uavs}")
        self.world, self.cfg = world, cfg.for_world(world)  # "auto" and the default sizes: what the run records
        cfg = self.cfg
        if world.horizon is not None:  # the replay's slices lie inside one episode: every episode must hold one
            longest = max(n_max_of(world), world.recharge_slots or 0)
            if world.horizon < cfg.slice_len * longest:
                raise ConfigError(f"horizon must be >= slice_len x the longest decision = {cfg.slice_len} x {longest} "
                                  f"= {cfg.slice_len * longest} slots for the DQN (its replay slices lie inside one "
                                  f"episode), got {world.horizon}: lengthen the mission or lower --set slice_len "
                                  "(with burn_in below it)")
        self.online = QNetwork(world.n_users, cfg, world.obs_mode, travel=world.topology.travel,
                               activity=(world.activity.p, world.activity.q), mission=mission_of(world),
                               reward=world.reward)

    def start(self, env_seed: int, frames: int) -> None:
        cfg = self.cfg
        env = ChaseOrWaitTorchEnv(batch_size=cfg.batch_envs, seed=env_seed, world=self.world, decision_level=True,
                                  random_start=cfg.random_start)
        policy, self.egreedy = self.online.exploring(cfg)
        self.egreedy.eps.fill_(epsilon_at(cfg, frames))
        self.collector = Collector(env, self.online, policy, cfg.hidden, n_max_of(self.world), self.world.obs_mode,
                                   opening_len=cfg.slice_len if cfg.opening_slices else 0)
        self.replay = make_replay(cfg)
        self.openings = make_opening_replay(cfg) if cfg.opening_slices else None

    def collect(self, frames: int) -> tuple[int, int]:
        batch = self.collector.collect(self.cfg.steps_per_collect)
        self.replay.extend(batch)
        opening = self.collector.take_openings()
        if self.openings is not None and opening is not None:
            self.openings.extend(opening)
        got = self.cfg.batch_envs * self.cfg.steps_per_collect
        self.egreedy.step(got)
        return got, int(batch["slots"].sum())

    @property
    def epsilon(self) -> float:
        return float(self.egreedy.eps)

    def loss(self, target: QNetwork) -> tuple[torch.Tensor, dict]:
        return td_loss(self.online, target, training_batch(self.replay, self.openings, self.cfg), self.cfg)

    def greedy_policy(self, module: QNetwork) -> DQNBatchedPolicy:
        return DQNBatchedPolicy(self.world, module)

    def save(self, path: Path, module: QNetwork, **extra) -> Path:
        return save_checkpoint(path, self.world, self.cfg, module, **extra)

    def read_last(self, path: Path) -> dict:
        blob = read_checkpoint(path)
        return {**blob, "learner": learner_as_trained(blob["learner"])}


def train(world: WorldConfig, cfg: DQNConfig, run: str, logs_dir: str | Path = "logs", minutes: float | None = None,
          resume: bool | str | Path = False, progress: bool = True, out: str | Path | None = None,
          force: bool = False, reference: bool = False, clock: str = "wall", init: str | Path | None = None
          ) -> TrainResult:
    """Train one UAV in a new run folder ``<logs_dir>/runs/<run>-<time>/`` (or continue one with ``resume``):
    :func:`cw_marl.learners.offpolicy.run` with :class:`DQNAlgorithm`, whose docstring says what each
    argument does. ``reference`` solves the exact optimum for the learning curve (about a minute of CPU at
    N = 4, more at N = 5; ``cw-marl train`` asks for it)."""
    return offpolicy.run(DQNAlgorithm, world, cfg, run, logs_dir=logs_dir, minutes=minutes, resume=resume,
                         progress=progress, out=out, force=force, reference=reference, clock=clock, init=init)
