"""The learned fleet as an :class:`~cw_marl.learners.offpolicy.Algorithm`, its checkpoint format and its
policies (:mod:`cw_marl.learners.fleet_dqn` has the network, collector and loss).

:class:`FleetAlgorithm` is what the shared loop (:func:`cw_marl.learners.offpolicy.run`) needs of the fleet
learner: the slot-level torchrl env copies (``M >= 1`` UAVs, all acting every slot), the collector (with an
optional demonstrating fleet rule), the slice replay and the mixed TD loss. :func:`train_fleet` runs it.

A checkpoint is ``{"format": "cw-marl-fleet-dqn", "format_version": 1, "world": ..., "learner": ...,
"n_uavs": M, "mixer": ..., "model": state_dict}`` (``torch.load(weights_only=True)``). Loading it for a world
of another ``n_uavs`` or ``n_users``, or loading a single-UAV checkpoint (``cw-marl-dqn``) for a fleet,
is refused with one :class:`~cw_marl.model.validation.ConfigError` line naming the field.

Evaluation runs the greedy fleet through :func:`cw_marl.evaluate.evaluate` as a
:class:`FleetBatchedPolicy`, slot by slot as in training, on the user's world (common random numbers with
the team optimum and the fleet baselines).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from cw_marl.core import BatchedCore
from cw_marl.envs.torchrl_env import ChaseOrWaitTorchEnv
from cw_marl.learners import offpolicy
from cw_marl.learners.dqn import epsilon_at, mission_of
from cw_marl.learners.dqn_policy import FORMAT as SINGLE_FORMAT
from cw_marl.learners.dqn_policy import load_blob, save_checkpoint
from cw_marl.learners.fleet_dqn import (
    FleetCollector,
    FleetDQNConfig,
    FleetLearner,
    FleetQNetwork,
    PreviousPosition,
    greedy,
    make_replay,
    network_features,
    td_loss,
    training_batch,
    training_world,
    uav_features,
    with_previous,
)
from cw_marl.learners.loaded import LoadedPolicy
from cw_marl.learners.offpolicy import TrainResult
from cw_marl.model.config import WorldConfig, make_world
from cw_marl.model.validation import ConfigError

FORMAT = "cw-marl-fleet-dqn"
FORMAT_VERSION = 1


def demonstration(world: WorldConfig, cfg: FleetDQNConfig) -> tuple[object | None, int]:
    """``(rule, copies)``: the fleet rule ``cfg.demonstrator`` (:mod:`cw_marl.policies.fleet`, by its registry
    name) built on the training world and how many env copies it flies (``round(demo_share * batch_envs)``);
    ``(None, 0)`` without one. A rule that cannot fly this world (spaced round robin off a ring) is refused
    in one line."""
    if cfg.demonstrator == "none":
        return None, 0
    from cw_marl.policies import fleet as fleet_rules
    from cw_marl.policies.base import PolicySettings, PolicyUnavailableError

    try:
        rule, _ = getattr(fleet_rules, f"build_{cfg.demonstrator}")(world, cfg.gamma, PolicySettings())
    except PolicyUnavailableError as exc:
        raise ConfigError(f"demonstrator {cfg.demonstrator!r} cannot fly this world: {exc}") from None
    from cw_marl.policies.battery import battery_safe

    rule = battery_safe(world, rule)  # a fleet rule knows no battery: on a battery world it returns to base
    return rule, round(cfg.demo_share * cfg.batch_envs)


# ------------------------------------------------------------------------------------------ the policy
class FleetBatchedPolicy:
    """The greedy learned fleet on the batched core: every UAV, every slot, reads its own memory-mode
    observation (the team memory with ``share_observations``) and its own GRU state, as in training."""

    name = "fleet_dqn"

    def __init__(self, world: WorldConfig, net: FleetQNetwork):
        check_fleet_world(world, net.n_users, net.n_uavs, "the fleet network")
        self.world = world
        self.net = net

    def reset(self, core: BatchedCore) -> None:
        check_fleet_world(core.world, self.net.n_users, self.net.n_uavs, "the fleet network")
        self.state = self.net.initial_state(core.batch_size)
        self.previous = PreviousPosition(torch.from_numpy(core.observations("memory")), len(self.net.mission))

    @torch.no_grad()
    def act(self, core: BatchedCore) -> np.ndarray:
        obs = torch.from_numpy(core.observations("memory"))
        self.previous.update(obs)
        q, self.state = self.net.step(network_features(self.net, obs, self.previous), self.state)
        mask = torch.from_numpy(core.action_mask().astype(bool))
        return greedy(q, mask).numpy()


def check_fleet_world(world: WorldConfig, n_users: int, n_uavs: int, what: object) -> None:
    """Refuse (one-line ConfigError naming the field) a world the fleet network cannot fly."""
    if world.n_uavs != n_uavs:
        raise ConfigError(f"n_uavs: {what} was trained for n_uavs = {n_uavs}, this world has n_uavs = "
                          f"{world.n_uavs} (train a fleet of {world.n_uavs}: cw-marl train --n-uavs {world.n_uavs})")
    if world.n_users != n_users:
        raise ConfigError(f"n_users: {what} was trained for n_users = {n_users}, this world has n_users = "
                          f"{world.n_users}")


# ---------------------------------------------------------------------------------------- checkpoints
def save_fleet_checkpoint(path: str | Path, world: WorldConfig, cfg: FleetDQNConfig, learner: FleetLearner,
                          **extra) -> Path:
    """The single-UAV writer (atomic, weights_only-loadable) with this format, ``n_uavs`` and the mixer."""
    return save_checkpoint(path, world, cfg, learner, format=FORMAT, format_version=FORMAT_VERSION,
                           n_uavs=world.n_uavs, mixer=cfg.mixer, **extra)


def read_fleet_checkpoint(path: str | Path, n_uavs: int | None = None) -> dict:
    """Load and check a fleet checkpoint; refuse anything else in one line (``n_uavs``: the fleet size it is
    asked to fly, for the message about a single-UAV checkpoint)."""
    path = Path(path)
    blob = load_blob(path)
    if isinstance(blob, dict) and blob.get("format") == SINGLE_FORMAT:
        asked = f"a fleet of {n_uavs}" if n_uavs else "a fleet"
        raise ConfigError(f"n_uavs: {path} is a single-UAV DQN checkpoint (n_uavs = 1) and cannot fly {asked}; "
                          f"train a fleet checkpoint (cw-marl train --n-uavs M)")
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise ConfigError(f"{path}: not a {FORMAT} checkpoint")
    if blob.get("format_version") != FORMAT_VERSION:
        raise ConfigError(f"{path}: format version {blob.get('format_version')!r}, this cw-marl reads "
                          f"version {FORMAT_VERSION}")
    for key in ("world", "learner", "model", "n_uavs"):
        if key not in blob:
            raise ConfigError(f"{path}: checkpoint lacks {key!r}")
    return blob


def load_fleet(path: str | Path, world: WorldConfig | None = None
               ) -> tuple[WorldConfig, FleetDQNConfig, FleetLearner]:
    """The checkpoint's world (or ``world``, which must have its ``n_uavs`` and ``n_users``), learner config
    and learner (network and mixer), in eval mode."""
    blob = read_fleet_checkpoint(path, None if world is None else world.n_uavs)
    trained = make_world(**blob["world"])
    cfg = FleetDQNConfig.from_dict(dict(blob["learner"]))
    if world is None:
        world = trained
    check_fleet_world(world, trained.n_users, int(blob["n_uavs"]), path)
    learner = FleetLearner(trained.n_users, trained.n_uavs, cfg, value_scale(trained, cfg), world.topology.travel,
                           mission_of(world))
    try:
        learner.load_state_dict(blob["model"], strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise ConfigError(f"{path}: weights do not fit the network of its own config ({first})") from None
    learner.eval()
    return world, cfg, learner


def load_fleet_policy(path: str | Path, world: WorldConfig | None = None) -> FleetBatchedPolicy:
    """A fleet checkpoint as a batched policy for :func:`cw_marl.evaluate.evaluate` (``cw-marl evaluate``)."""
    world, _, learner = load_fleet(path, world)
    return FleetBatchedPolicy(world, learner.net)


class LoadedFleetPolicy(LoadedPolicy):
    """A ``cw-marl-fleet-dqn`` checkpoint as a :class:`~cw_marl.learners.loaded.LoadedPolicy`, ready to drive
    ``ChaseOrWaitEnv(**env_config)``: ``act(observations)`` maps the UAVs' PettingZoo observations (memory mode,
    target actions) to ``{uav_m: target}`` and keeps each UAV's GRU state between calls; ``reset()``
    starts a new episode. Every UAV's state moves every slot, in flight too, as in training.

    :meth:`uav_step` is one UAV acting on its own observation (decentralised execution): what the policy
    service runs for a session per UAV. It equals :meth:`act` (and the evaluators' :class:`FleetBatchedPolicy`);
    a network with ``see_others`` also needs the users the other UAVs hover over or fly to.
    """

    kind = "fleet_dqn"
    format_version = FORMAT_VERSION

    def __init__(self, path: str | Path, world: WorldConfig | None = None):
        self.path = Path(path)
        blob = read_fleet_checkpoint(path, None if world is None else world.n_uavs)
        self.world, self.config, learner = load_fleet(path, world)
        self.net = learner.net
        self.n_uavs = self.world.n_uavs
        self.reads_others = bool(self.net.see_others)
        self.agents = [f"uav_{m}" for m in range(self.n_uavs)]
        self.env_config = {**self.world.env_kwargs(), "obs_mode": "memory", "action_space": "target"}
        self.uav_world = replace(self.world, obs_mode="memory")  # what one UAV's observation is checked against
        self.metadata = {k: blob[k] for k in blob if k not in ("model", "target", "optimizer", "rng", "candidates")}
        self.batched = FleetBatchedPolicy(self.world, self.net)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode (``seed`` for symmetry with env.reset; the policy is greedy)."""
        self.state = self.net.initial_state(1)
        self.previous: PreviousPosition | None = None  # from the episode's first observations
        self.last_q_values: np.ndarray | None = None

    @torch.no_grad()
    def act(self, observations: dict) -> dict:
        from cw_marl.learners.dqn_policy import check_uav_observation

        obs, masks = [], []
        for agent in self.agents:
            if agent not in observations:
                raise ValueError(f"observations must hold every UAV ({', '.join(self.agents)}); {agent} is missing")
            o, k, _, _ = check_uav_observation(self.uav_world, observations[agent]["observation"],
                                               observations[agent]["action_mask"])
            obs.append(o)
            masks.append(k)
        obs = torch.from_numpy(np.stack(obs))[None]
        if self.previous is None:
            self.previous = PreviousPosition(obs, len(self.net.mission))
        self.previous.update(obs)
        q, self.state = self.net.step(network_features(self.net, obs, self.previous), self.state)
        action = greedy(q, torch.from_numpy(np.stack(masks).astype(bool))[None])[0]
        self.last_q_values = q[0].numpy()
        return {agent: int(action[m]) for m, agent in enumerate(self.agents)}

    def new_memory(self) -> dict:
        return self.uav_memory()

    def forward_rows(self, uav, obs, mask, position, deciding, memories, others=None):
        return self.uav_step(uav, obs, mask, memories, others if self.reads_others else None)

    def uav_memory(self) -> dict:
        """A fresh memory of one UAV for :meth:`uav_step`: its GRU state ``[1, H]`` and, for networks with
        ``previous_position``, its last and previous one-hot positions ``[1, N]`` (None before its first slot)."""
        return {"state": self.net.initial_state(1)[:, 0], "last": None, "prev": None}

    @torch.no_grad()
    def uav_step(self, uav: np.ndarray, obs: np.ndarray, mask: np.ndarray, memories: list[dict],
                 others: list[np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, list[dict]]:
        """Rows of single UAVs: indices ``uav [B]``, checked observations ``obs [B, D]``, masks ``[B, N]`` and
        memories (:meth:`uav_memory`) -> ``(target [B], q [B, N] unmasked, next memories)``; the memories
        given are not changed.

        A network with ``see_others`` also reads, per row, ``others``: the users the fleet's other
        ``M - 1`` UAVs hover over or fly to this slot (the position block of their own observations), the
        input :func:`fleet_features` builds from the whole fleet's observations."""
        if self.net.see_others and others is None:
            raise ValueError("others: this fleet network (see_others) reads the users the other UAVs hover over "
                             "or fly to; give them per row")
        obs_t = torch.from_numpy(obs)
        feats = uav_features(obs_t, torch.from_numpy(np.asarray(uav, dtype=np.int64)), self.n_uavs, self.net.mission)
        if self.net.see_others:  # how many other UAVs hover over or head for each user, as fleet_features
            users = torch.from_numpy(np.stack([np.asarray(u, dtype=np.int64) for u in others]))  # [B, M - 1]
            counts = torch.nn.functional.one_hot(users, self.world.n_users).sum(dim=-2).to(feats.dtype)
            feats = torch.cat([feats, counts], dim=-1)
        previous = PreviousPosition(obs_t, len(self.net.mission))  # rows without a past: their first slot
        for i, m in enumerate(memories):
            if m["last"] is not None:
                previous.last[i], previous.prev[i] = m["last"], m["prev"]
        previous.update(obs_t)
        feats = with_previous(self.net, feats, previous)
        q, state = self.net.step(feats[:, None], torch.cat([m["state"] for m in memories])[:, None])
        action = greedy(q[:, 0], torch.from_numpy(np.asarray(mask).astype(bool)))
        out = [{"state": state[i:i + 1, 0], "last": previous.last[i].clone(), "prev": previous.prev[i].clone()}
               for i in range(len(memories))]
        return action.numpy(), q[:, 0].numpy(), out


def value_scale(world: WorldConfig, cfg: FleetDQNConfig) -> float:
    """The network's unit of value: one UAV's largest discounted return ``R / (1 - gamma)`` with
    ``scale_values``, else 1."""
    return float(world.reward / (1.0 - cfg.gamma)) if cfg.scale_values else 1.0


# ------------------------------------------------------------------------------------------- training
class FleetAlgorithm:
    """``M >= 1`` UAVs on the slot-level MDP: a frame is one slot of one env copy, every UAV acts."""

    kind = "fleet"

    def __init__(self, world: WorldConfig, cfg: FleetDQNConfig):
        if world.horizon is not None:
            raise ConfigError("horizon is not learned by the fleet DQN yet (its slot-level targets bootstrap through "
                              "every episode end); one UAV learns it: cw-marl train --horizon T without --n-uavs")
        self.world, self.cfg = world, cfg
        self.online = FleetLearner(world.n_users, world.n_uavs, cfg, value_scale(world, cfg), world.topology.travel,
                                   mission_of(world))
        self._eps = epsilon_at(cfg, 0)

    def start(self, env_seed: int, frames: int) -> None:
        cfg = self.cfg
        env = ChaseOrWaitTorchEnv(batch_size=cfg.batch_envs, seed=env_seed,
                                  world=training_world(self.world, cfg.max_slots), random_start=cfg.random_start)
        self.collector = FleetCollector(env, self.online.net, *demonstration(env.core.world, cfg))
        self.replay = make_replay(cfg)
        self._eps = epsilon_at(cfg, frames)

    def collect(self, frames: int) -> tuple[int, int]:
        self._eps = epsilon_at(self.cfg, frames)
        self.replay.extend(self.collector.collect(self.cfg.steps_per_collect, self._eps))
        got = self.cfg.batch_envs * self.cfg.steps_per_collect
        return got, got

    @property
    def epsilon(self) -> float:
        return self._eps

    def loss(self, target: FleetLearner) -> tuple[torch.Tensor, dict]:
        return td_loss(self.online, target, training_batch(self.replay, self.cfg), self.cfg)

    def greedy_policy(self, module: FleetLearner) -> FleetBatchedPolicy:
        return FleetBatchedPolicy(self.world, module.net)

    def save(self, path: Path, module: FleetLearner, **extra) -> Path:
        return save_fleet_checkpoint(path, self.world, self.cfg, module, **extra)

    def read_last(self, path: Path) -> dict:
        return read_fleet_checkpoint(path)


def train_fleet(world: WorldConfig, cfg: FleetDQNConfig, name: str, logs_dir: str | Path = "logs",
                minutes: float | None = None, resume: bool | str | Path = False, progress: bool = False,
                out: str | Path | None = None, force: bool = False, reference: bool = False,
                clock: str = "wall") -> TrainResult:
    """Train the fleet of ``world`` (``n_uavs`` >= 1) in a new run folder ``<logs_dir>/runs/<name>-<time>/``
    (or continue one with ``resume``): :func:`cw_marl.learners.offpolicy.run` with :class:`FleetAlgorithm`.
    ``reference`` draws the learning curve's reference line (:func:`cw_marl.learners.offpolicy.reference_line`:
    the exact team optimum where M = 2 and N <= 5, else the smallest valid bound of :mod:`cw_marl.bounds`)."""
    return offpolicy.run(FleetAlgorithm, world, cfg, name, logs_dir=logs_dir, minutes=minutes, resume=resume,
                         progress=progress, out=out, force=force, reference=reference, clock=clock)
