"""Trained recurrent DQN checkpoints as policies: the file format, the loaded policy and the batched form.

Both forms act slot by slot: at a decision (the UAV hovers) the GRU takes the local observation and the
slots the previous decision took; in flight the only legal action is "continue" and the memory is left as
it is. That is the decision-level MDP the network was trained on.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from cw_marl.core import BatchedCore, ObservationLayout
from cw_marl.learners.dqn import DQNConfig, QNetwork, features, n_max_of
from cw_marl.learners.loaded import LoadedPolicy
from cw_marl.model.config import WorldConfig, make_world
from cw_marl.model.validation import ConfigError

FORMAT = "cw-marl-dqn"
FORMAT_VERSION = 1


def save_checkpoint(path: str | Path, world: WorldConfig, cfg: DQNConfig, net: QNetwork, **extra) -> Path:
    """Weights, the full env and learner config and the format version; loadable with weights_only=True.

    Written to a temporary file of its own in the target's folder (``tempfile.mkstemp``), then moved over
    ``path`` with ``os.replace``: a reader sees the old file or the new one, never a torn one, and two
    writers of the same folder never share a temporary file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {"format": FORMAT, "format_version": FORMAT_VERSION, "world": world.env_kwargs(),
            "learner": cfg.to_dict(), "model": net.state_dict(), **extra}
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(blob, f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes it private; a checkpoint is an ordinary file
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_blob(path: str | Path):
    """The unpickled contents of a checkpoint file (``weights_only``), or a one-line :class:`ConfigError`
    where there is no file or it does not unpickle; the format checks are the caller's."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such checkpoint")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means "not our checkpoint"
        raise ConfigError(f"{path}: not a readable cw-marl checkpoint ({type(exc).__name__})") from None


def read_checkpoint(path: str | Path) -> dict:
    """Load and check a checkpoint; refuse (one-line :class:`ConfigError`) anything incompatible."""
    path = Path(path)
    blob = load_blob(path)
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise ConfigError(f"{path}: not a {FORMAT} checkpoint")
    if blob.get("format_version") != FORMAT_VERSION:
        raise ConfigError(f"{path}: format version {blob.get('format_version')!r}, this cw-marl reads "
                          f"version {FORMAT_VERSION}")
    for key in ("world", "learner", "model"):
        if key not in blob:
            raise ConfigError(f"{path}: checkpoint lacks {key!r}")
    return blob


def learner_as_trained(learner: dict) -> dict:
    """A recorded learner config (a checkpoint's, a study's marker) with the keys added since filled in with
    what runs from before them did, so it says what the run trained with."""
    learner = dict(learner)
    learner.setdefault("lr_end", learner.get("lr"))  # checkpoints from before lr_end trained at a constant rate
    learner.setdefault("loss", "huber")  # and with smooth L1
    learner.setdefault("opening_slices", 0)  # and without episode-opening slices
    learner.setdefault("previous_position", False)  # and without the previous position as an input
    learner.setdefault("n_step", 1)  # and with one-step targets
    learner.setdefault("random_start", 0.0)  # and from the standard start only
    learner.setdefault("user_model", False)  # and without the users' model as inputs
    learner.setdefault("select_top", 0)  # and without the final selection
    learner.setdefault("select_episodes", 4_000)
    return learner


def network_from_checkpoint(blob: dict, path: str | Path = "checkpoint", world: WorldConfig | None = None
                            ) -> tuple[WorldConfig, DQNConfig, QNetwork]:
    """The checkpoint's world, learner config and network; with ``world``, the network built for that world
    instead (refused in one line where the checkpoint's network cannot run there:
    :func:`cw_marl.learners.networks.check_world_override`)."""
    trained = make_world(**blob["world"])
    cfg = DQNConfig.from_dict(learner_as_trained(blob["learner"]))
    if world is None:
        world = trained
    else:
        from cw_marl.learners.networks import check_world_override

        check_world_override(path, cfg.network, trained, world)
    net = QNetwork(world.n_users, cfg, world.obs_mode, travel=world.topology.travel,
                   activity=(world.activity.p, world.activity.q))
    try:
        net.load_state_dict(blob["model"], strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise ConfigError(f"{path}: weights do not fit the network of its own config ({first})") from None
    net.eval()
    return world, cfg, net


@dataclass
class RecurrentMemory:
    """What the policy carries between slots, per copy: the GRU state ``[B, 1, H]``, the slots the last
    decision took ``[B]``, the user of the last decision one-hot ``[B, N]`` (zeros before the first) and
    whether no decision was made yet ``[B, 1]``."""

    state: torch.Tensor
    elapsed: torch.Tensor
    previous: torch.Tensor
    first: torch.Tensor

    @classmethod
    def fresh(cls, batch: int, hidden_size: int, n_users: int, state_shape: tuple[int, ...] | None = None
              ) -> RecurrentMemory:
        """Zero memory; the state is ``[batch, *state_shape]`` (default ``[batch, 1, hidden_size]``, the GRU's;
        the per_user network's is ``[batch, N, H + 3]``, ``QNetwork.state_shape``)."""
        return cls(torch.zeros(batch, *(state_shape or (1, hidden_size))), torch.zeros(batch, dtype=torch.int64),
                   torch.zeros(batch, n_users), torch.ones(batch, 1, dtype=torch.bool))

    @classmethod
    def cat(cls, memories: list[RecurrentMemory]) -> RecurrentMemory:
        """One memory for the copies of ``memories``, in order (the policy service's batches)."""
        return cls(*(torch.cat([getattr(m, f) for m in memories]) for f in ("state", "elapsed", "previous", "first")))

    def row(self, i: int) -> RecurrentMemory:
        """Copy ``i`` alone, as a batch of one."""
        return RecurrentMemory(self.state[i:i + 1], self.elapsed[i:i + 1], self.previous[i:i + 1], self.first[i:i + 1])


@torch.no_grad()
def greedy_step(net: QNetwork, n_max: int, obs_mode: str, travel: np.ndarray, obs: np.ndarray, mask: np.ndarray,
                position: np.ndarray, deciding: np.ndarray, memory: RecurrentMemory
                ) -> tuple[np.ndarray, np.ndarray, RecurrentMemory]:
    """One greedy slot for ``B`` copies: actions ``[B]``, Q-values ``[B, N]`` (``-inf`` where masked) and
    the new memory. Copies not ``deciding`` (in flight) keep their memory and their target. The batched
    evaluator, ``load_policy`` and the policy service all act through this one function."""
    feats = features(torch.from_numpy(np.asarray(obs, dtype=np.float32)), memory.elapsed, n_max, obs_mode,
                     memory.previous if net.previous_position else None)
    action_t, q, next_state = net.greedy_step(feats, torch.from_numpy(np.asarray(mask, dtype=bool)), memory.state,
                                              memory.first)
    action = action_t.numpy()
    dec = torch.from_numpy(np.asarray(deciding, dtype=bool))
    state = torch.where(dec[:, None, None], next_state, memory.state)
    stay = action == position
    took = np.where(stay, 1, travel[position, action])
    elapsed = torch.where(dec, torch.from_numpy(took), memory.elapsed)
    here = nn.functional.one_hot(torch.from_numpy(np.asarray(position, dtype=np.int64)), net.n_users).float()
    previous = torch.where(dec[:, None], here, memory.previous)
    first = torch.where(dec[:, None], False, memory.first)
    return np.where(deciding, action, position), q.numpy(), RecurrentMemory(state, elapsed, previous, first)


class DQNBatchedPolicy:
    """The greedy recurrent policy on the batched core (``B`` copies, one UAV), for the evaluators."""

    name = "dqn"

    def __init__(self, world: WorldConfig, net: QNetwork):
        if world.n_uavs != 1:
            raise ValueError("the recurrent DQN drives one UAV")
        self.world = world
        self.net = net
        self.n_max = n_max_of(world)
        self.travel = world.topology.travel
        self.hidden_size = net.hidden_size
        self.state_shape = net.state_shape  # recurrent state per copy: [1, H] (gru), [N, H + 3] (per_user)
        self.obs_mode = world.obs_mode

    def check_world(self, world: WorldConfig) -> None:
        if world.n_users != self.world.n_users or not np.array_equal(world.topology.travel, self.travel):
            raise ValueError(f"the checkpoint was trained on a {self.world.topology.name} of {self.world.n_users} "
                             f"users; this world is a {world.topology.name} of {world.n_users}")
        if self.net.user_model and not (
                np.array_equal(world.activity.p, self.world.activity.p)
                and np.array_equal(world.activity.q, self.world.activity.q)):
            raise ValueError("this policy's network holds its world's users' p and q (user_model); build it for "
                             "this world (load_policy(path, world))")

    def reset(self, core: BatchedCore) -> None:
        self.check_world(core.world)
        self.reset_memory(core.batch_size)

    def reset_memory(self, batch: int) -> None:
        """Fresh recurrent memory for ``batch`` copies (a new episode each)."""
        self.memory = RecurrentMemory.fresh(batch, self.hidden_size, self.world.n_users, self.state_shape)
        self.last_q_values: np.ndarray | None = None  # [B, N] by target user, from the latest act()

    def fork(self, rows: np.ndarray, repeats: int) -> DQNBatchedPolicy:
        """A policy for simulated copies: copy ``rows[i]``'s memory, each ``repeats`` times in a row (the
        planner's rollouts continue from the real history). The network is shared."""
        out = DQNBatchedPolicy(self.world, self.net)
        idx = torch.from_numpy(np.repeat(np.asarray(rows, dtype=np.int64), repeats))
        out.memory = RecurrentMemory(*(getattr(self.memory, f)[idx].clone() for f in ("state", "elapsed", "previous",
                                                                                      "first")))
        out.last_q_values = None
        return out

    def took(self, actions: np.ndarray, position: np.ndarray, deciding: np.ndarray) -> None:
        """Record that the copies ``deciding`` took ``actions`` [B] (not the ones :meth:`act` chose): the
        slots of that decision are the memory's only action-dependent part."""
        took = np.where(actions == position, 1, self.travel[position, actions])
        self.memory.elapsed = torch.where(torch.from_numpy(np.asarray(deciding, dtype=bool)),
                                          torch.from_numpy(took.astype(np.int64)), self.memory.elapsed)

    def act_arrays(self, obs: np.ndarray, mask: np.ndarray, position: np.ndarray, deciding: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Actions ``[B]`` and Q-values ``[B, N]`` for local observations ``[B, D]`` and masks ``[B, N]``;
        only the copies in ``deciding`` advance their memory."""
        action, q, self.memory = greedy_step(self.net, self.n_max, self.obs_mode, self.travel, obs, mask, position,
                                             deciding, self.memory)
        return action, q

    def act(self, core: BatchedCore) -> np.ndarray:
        obs = core.observations(self.obs_mode)[:, 0]
        mask = core.action_mask()[:, 0]
        pos = core.position[:, 0]
        actions, self.last_q_values = self.act_arrays(obs, mask, pos, core.remaining[:, 0] == 0)
        return actions[:, None]


class LoadedDQNPolicy(LoadedPolicy):
    """A ``cw-marl-dqn`` checkpoint (one UAV) as a :class:`~cw_marl.learners.loaded.LoadedPolicy`.

    ``act`` emits target users (``env_config`` names ``action_space="target"``); the recurrent memory moves
    at decisions only (in flight it stands), the decision-level MDP the network was trained on.
    """

    kind = "dqn"
    format_version = FORMAT_VERSION

    def __init__(self, path: str | Path, world: WorldConfig | None = None):
        blob = read_checkpoint(path)
        self.path = Path(path)
        # ``world``: run on another world than the checkpoint's own (per_user checkpoints: any N, any graph)
        self.world, self.config, self.net = network_from_checkpoint(blob, path, world)
        self.uav_world = self.world
        self.env_config = {**self.world.env_kwargs(), "action_space": "target"}
        self.metadata = {k: blob[k] for k in blob if k not in ("model", "target", "optimizer", "rng", "candidates")}
        self.batched = DQNBatchedPolicy(self.world, self.net)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode (``seed`` is accepted for symmetry with env.reset; the policy is greedy)."""
        self.batched.reset_memory(1)
        self.last_q_values: np.ndarray | None = None

    def act(self, observations: dict) -> dict:
        if "uav_0" not in observations:
            raise ValueError("observations must hold 'uav_0' (a PettingZoo observation dict)")
        o = observations["uav_0"]
        obs, mask, position, deciding = check_uav_observation(self.world, o["observation"], o["action_mask"])
        actions, q = self.batched.act_arrays(obs[None], mask[None], np.array([position]), np.array([deciding]))
        self.last_q_values = q[0]
        return {"uav_0": int(actions[0])}

    def new_memory(self) -> RecurrentMemory:
        pol = self.batched
        return RecurrentMemory.fresh(1, pol.hidden_size, pol.world.n_users, pol.state_shape)

    def forward_rows(self, uav, obs, mask, position, deciding, memories, others=None):
        pol = self.batched
        action, q, memory = greedy_step(pol.net, pol.n_max, pol.obs_mode, pol.travel, obs, mask, position, deciding,
                                        RecurrentMemory.cat(memories))
        return action, q, [memory.row(i) for i in range(len(memories))]


def check_uav_observation(world: WorldConfig, observation, action_mask) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """Validate one UAV's PettingZoo observation for this world; returns ``(obs, mask, position, deciding)``.

    Refuses (``ValueError`` naming the field) a wrong length, non-finite values, a position that is not
    one-hot, a mask that is not 0/1, has no legal action, or allows a target the UAV cannot take.
    """
    N = world.n_users
    layout = ObservationLayout.of(world)
    D = layout.size
    try:
        obs = np.asarray(observation, dtype=np.float32)
        mask = np.asarray(action_mask)
    except (TypeError, ValueError):
        raise ValueError("observation and action_mask must be arrays of numbers") from None
    if obs.shape != (D,):
        raise ValueError(f"observation must have length {D} ({world.obs_mode} mode, N={N}), got shape {obs.shape}")
    if not np.all(np.isfinite(obs)):
        raise ValueError("observation must hold finite numbers")
    onehot = obs[layout.position]
    if not (np.all((onehot == 0) | (onehot == 1)) and onehot.sum() == 1):
        raise ValueError(f"observation[0:{N}] must be a one-hot position (exactly one 1, the rest 0)")
    position = int(onehot.argmax())
    if obs[layout.in_flight] not in (0.0, 1.0):
        raise ValueError(f"observation[{layout.in_flight}] (in flight) must be 0 or 1")
    deciding = bool(obs[layout.in_flight] == 0.0)
    if mask.shape != (N,) or not np.all((mask == 0) | (mask == 1)):
        raise ValueError(f"action_mask must be {N} values of 0 or 1, got shape {mask.shape}")
    mask = mask.astype(np.int8)
    if not mask.any():
        raise ValueError("action_mask must allow at least one action (it has no 1)")
    legal = world.topology.stay_or_neighbour[position] if deciding else (np.arange(N) == position)
    if np.any(mask.astype(bool) & ~legal):
        raise ValueError(f"action_mask allows a target user {position} cannot reach "
                         f"({'stay or a neighbour' if deciding else 'in flight only the target'})")
    return obs, mask, position, deciding
