"""Trained recurrent DQN checkpoints as policies: the file format, ``load_policy`` and the batched form.

Both forms act slot by slot: at a decision (the UAV hovers) the GRU takes the local observation and the
slots the previous decision took; in flight the only legal action is "continue" and the memory is left as
it is. That is the decision-level MDP the network was trained on.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from cw_marl.core import BatchedCore
from cw_marl.learners.dqn import DQNConfig, QNetwork, features, n_max_of
from cw_marl.model.config import WorldConfig, make_world

FORMAT = "cw-marl-dqn"
FORMAT_VERSION = 1


def save_checkpoint(path: str | Path, world: WorldConfig, cfg: DQNConfig, net: QNetwork, **extra) -> Path:
    """Weights, the full env and learner config and the format version; loadable with weights_only=True."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {"format": FORMAT, "format_version": FORMAT_VERSION, "world": world.env_kwargs(),
            "learner": cfg.to_dict(), "model": net.state_dict(), **extra}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)  # never a half-written checkpoint
    return path


def read_checkpoint(path: str | Path) -> dict:
    """Load and check a checkpoint; refuse (one-line ``ValueError``) anything incompatible."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such checkpoint")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means "not our checkpoint"
        raise ValueError(f"{path}: not a readable cw-marl checkpoint ({type(exc).__name__})") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} checkpoint")
    if blob.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format version {blob.get('format_version')!r}, this cw-marl reads "
                         f"version {FORMAT_VERSION}")
    for key in ("world", "learner", "model"):
        if key not in blob:
            raise ValueError(f"{path}: checkpoint lacks {key!r}")
    return blob


def network_from_checkpoint(blob: dict, path: str | Path = "checkpoint") -> tuple[WorldConfig, DQNConfig, QNetwork]:
    world = make_world(**blob["world"])
    learner = dict(blob["learner"])
    learner.setdefault("lr_end", learner.get("lr"))  # checkpoints from before lr_end trained at a constant rate
    cfg = DQNConfig.from_dict(learner)
    net = QNetwork(world.n_users, cfg, world.obs_mode)
    try:
        net.load_state_dict(blob["model"], strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise ValueError(f"{path}: weights do not fit the network of its own config ({first})") from None
    net.eval()
    return world, cfg, net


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
        self.obs_mode = world.obs_mode

    def check_world(self, world: WorldConfig) -> None:
        if world.n_users != self.world.n_users or not np.array_equal(world.topology.travel, self.travel):
            raise ValueError(f"the checkpoint was trained on a {self.world.topology.name} of {self.world.n_users} "
                             f"users; this world is a {world.topology.name} of {world.n_users}")

    def reset(self, core: BatchedCore) -> None:
        self.check_world(core.world)
        B = core.batch_size
        self.state = torch.zeros(B, 1, self.hidden_size)
        self.elapsed = torch.zeros(B, dtype=torch.int64)
        self.first = torch.ones(B, 1, dtype=torch.bool)
        self.last_q_values: np.ndarray | None = None  # [B, N] by target user, from the latest act()

    @torch.no_grad()
    def act_arrays(self, obs: np.ndarray, mask: np.ndarray, position: np.ndarray, deciding: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Actions ``[B]`` and Q-values ``[B, N]`` for local observations ``[B, D]`` and masks ``[B, N]``;
        only the copies in ``deciding`` advance their memory."""
        B = obs.shape[0]
        feats = features(torch.from_numpy(obs), self.elapsed, self.n_max, self.obs_mode)
        td = TensorDict({"features": feats, "action_mask": torch.from_numpy(mask.astype(bool)),
                         "recurrent_state": self.state, "is_init": self.first}, batch_size=[B])
        td = self.net.greedy(td)
        action = td["action"].numpy()
        dec = torch.from_numpy(deciding)
        self.state = torch.where(dec[:, None, None], td.get(("next", "recurrent_state"), self.state), self.state)
        stay = action == position
        took = np.where(stay, 1, self.travel[position, action])
        self.elapsed = torch.where(dec, torch.from_numpy(took), self.elapsed)
        self.first = torch.where(dec[:, None], False, self.first)
        return np.where(deciding, action, position), td["action_value"].numpy()

    def act(self, core: BatchedCore) -> np.ndarray:
        obs = core.observations(self.obs_mode)[:, 0]
        mask = core.action_mask()[:, 0]
        pos = core.position[:, 0]
        actions, self.last_q_values = self.act_arrays(obs, mask, pos, core.remaining[:, 0] == 0)
        return actions[:, None]


class LoadedPolicy:
    """``cw_marl.load_policy(path)``: a checkpoint ready to drive the PettingZoo env.

    ``env_config`` holds the keywords for :class:`cw_marl.ChaseOrWaitEnv`; ``reset(seed)`` clears the
    recurrent memory; ``act(observations)`` maps PettingZoo observations to ``{agent: action}`` and keeps the
    memory between calls. ``batched`` is the form for the batched core and the evaluators.
    """

    def __init__(self, path: str | Path):
        blob = read_checkpoint(path)
        self.path = Path(path)
        self.world, self.config, self.net = network_from_checkpoint(blob, path)
        self.env_config = self.world.env_kwargs()
        self.metadata = {k: blob[k] for k in blob if k not in ("model", "target", "optimizer", "rng")}
        self.batched = DQNBatchedPolicy(self.world, self.net)
        self._n = self.world.n_users
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode (``seed`` is accepted for symmetry with env.reset; the policy is greedy)."""
        self.batched.state = torch.zeros(1, 1, self.batched.hidden_size)
        self.batched.elapsed = torch.zeros(1, dtype=torch.int64)
        self.batched.first = torch.ones(1, 1, dtype=torch.bool)
        self.last_q_values: np.ndarray | None = None

    def act(self, observations: dict) -> dict:
        if "uav_0" not in observations:
            raise ValueError("observations must hold 'uav_0' (a PettingZoo observation dict)")
        o = observations["uav_0"]
        obs = np.asarray(o["observation"], dtype=np.float32)
        mask = np.asarray(o["action_mask"])
        N = self._n
        D = N + 3 if self.world.obs_mode == "local" else 4 * N + 3
        if obs.shape != (D,):
            raise ValueError(f"observation of uav_0 must have length {D} ({self.world.obs_mode} mode, N={N}), "
                             f"got shape {obs.shape}")
        if mask.shape != (N,) or not mask.any():
            raise ValueError(f"action_mask of uav_0 must have length {N} with at least one legal action")
        position = int(obs[:N].argmax())
        deciding = obs[N] == 0.0
        actions, q = self.batched.act_arrays(obs[None], mask[None], np.array([position]), np.array([deciding]))
        self.last_q_values = q[0]
        return {"uav_0": int(actions[0])}


def load_policy(path: str | Path) -> LoadedPolicy:
    """Load a trained recurrent DQN checkpoint (``models/<run>.pt``)."""
    return LoadedPolicy(path)
