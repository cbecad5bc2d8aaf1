"""Recurrent deep Q-network on torchrl's parts, readable top to bottom (CleanRL style).

The UAV sees only its "local" observation; a GRU learns what to remember. Training is **decision level**
(the torchrl env with ``decision_level=True``): a step is a stay (1 slot) or a whole flight (``n``
slots), and the TD target discounts by ``gamma ** slots`` (eq. 12). The deployed policy acts slot by slot
(:mod:`cw_marl.learners.dqn_policy`): in flight it continues without touching its memory, so both views
are the same MDP (``tests/test_envs.py`` checks the returns agree).

Network: features -> MLP encoder -> ``GRUModule`` -> MLP head -> Q-values -> ``QValueModule`` (action mask)
-> ``EGreedyModule`` (annealed, legal actions only). Features at a decision: the local observation, the
slots the previous decision took (so the GRU can count time) and, with ``previous_position`` (default),
the user the UAV hovered over at the previous decision, one-hot (zeros at the first decision). After a
flight that is where it came from: "keep going the same way round the ring" becomes a lookup instead of
something the GRU must carry for the whole episode (docs/dqn.md, "Previous position").

Replay: ``LazyTensorStorage(ndim=2)`` of ``[time, env]`` with ``EpisodeSliceSampler`` (torchrl's
``SliceSampler``, cheaper) over whole trajectories (``traj`` = one episode of one env copy). Each stored step
keeps the GRU state it was collected with; a sampled slice starts from that stored state and its first
``burn_in`` steps refresh the state without entering the loss (R2D2), except in slices that start an episode,
whose state is exactly known.
A uniform slice start under-trains the first decisions of every episode (decision ``e < slice_len`` lies
in ``e - burn_in + 1`` windows or fewer, one for ``e <= burn_in``, against ``slice_len - burn_in - n_step``
later on), and those decisions carry most of the discounted return from the standard start. So the
collector also keeps each episode's first ``slice_len`` decisions as one slice (``opening_replay``), and
every batch adds ``opening_slices`` of them, trained in full from the exact zero state.
Double DQN: the online net picks the next action, the target net (soft-updated copy) values it, both
masked with the *bootstrap* state's action mask. Targets look ``n_step`` decisions ahead (1 by default:
one-step); the last ``n_step`` steps of a slice have no bootstrap step inside the slice and are not trained
on; episodes only end by truncation, so every target bootstraps.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Categorical, LazyTensorStorage, ReplayBuffer, SliceSampler
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import MLP, EGreedyModule, GRUModule, QValueModule, set_recurrent_mode

from cw_marl.core import ObservationLayout
from cw_marl.learners.config import OffPolicyConfig
from cw_marl.learners.networks import NETWORKS, PER_USER
from cw_marl.model.config import WorldConfig
from cw_marl.model.validation import ConfigError, check_choice, check_int

#: the discounts from which on a run takes UPDATES_LONG_HORIZON gradient steps per collection, not 2
LONG_HORIZON_GAMMA = 0.98
UPDATES_LONG_HORIZON = 6


def updates_for_gamma(gamma: float) -> int:
    """The default gradient steps per collection: 2, or 6 where ``gamma >= 0.98`` (a horizon
    ``1 / (1 - gamma)`` of 50 decisions or more). A TD update moves value one decision back, so a run needs
    more of them the longer the horizon: with 2 per collection a 10-minute run of the many-users study at
    gamma 0.99 makes under 5k updates (docs/dqn.md, "Settings that are not obvious", has the runs with 2,
    4, 6 and 8; 6 is the fewest that kept every gamma-0.99 draw at the best policy, and the cheapest
    that trains at N = 128 above 10,000 env slots/s). Below 0.98 the measured worlds keep 2, so their
    results stand."""
    return UPDATES_LONG_HORIZON if gamma >= LONG_HORIZON_GAMMA else 2


#: the belief network's inputs that read the discount (DQNConfig's flags of them: belief only)
READS_DISCOUNT = ("route_value", "index_scores")


@dataclass(frozen=True)
class DQNConfig(OffPolicyConfig):
    """Every hyper-parameter of the one-UAV learner (a ``[learner]`` table in the TOML configs). A frame is
    one decision; the shared fields are :class:`~cw_marl.learners.config.OffPolicyConfig`'s, with the
    defaults of the decision-level MDP here."""

    batch_envs: int = 256                 # parallel env copies (B)
    steps_per_collect: int = 8            # decisions per copy between updates (8 x 256 = 2,048 frames)
    updates_per_collect: int | None = None  # gradient steps per collection; None: updates_for_gamma(gamma)
    learning_starts: int = 20_000         # frames (decisions) before the first update
    replay_frames: int = 400_000
    slice_len: int = 32
    slices_per_batch: int = 64
    burn_in: int = 8
    tau: float = 0.01                     # soft target update per gradient step
    eps_frames: int = 500_000
    previous_position: bool = True        # the previous decision's user (one-hot) as an input
    total_frames: int = 10_000_000        # decisions; --minutes stops earlier
    eval_every_frames: int = 200_000
    eval_episodes: int = 2_000
    max_slots: int = 200                  # training episode length in slots
    random_start: float = 0.5             # probability that a training episode starts over a uniformly drawn
                                          # user (exploring starts; evaluation always starts at the standard one)
    opening_slices: int = 16              # extra slices per batch: whole episode openings (0 = none)
    opening_replay: int = 8_192           # episode openings kept for them
    loss: str = "mse"                     # "mse" (targets' mean) or "huber" (smooth L1, delta 1: biased here)
    network: str = "auto"                 # "auto" (auto_network: gru, or belief where a decision has many
                                          # targets), "gru" (recurrent), "mlp" (no memory: the ablation), "per_user"
                                          # (one shared-weight cell per user: any N, any graph; networks.py) or
                                          # "belief" (per_user's inputs with the user model, no cell: the
                                          # belief is the sufficient statistic; any N, any graph)
    encoder: int | None = None            # None: the network's own (NETWORK_SIZES: 64, the belief network 16)
    head: int | None = None               # None: the network's own (64, the belief network 32)
    user_model: bool = False              # per_user only: each user's belief now and on arrival, b_H and
                                          # lambda = q - p as inputs (the model the planner knows; networks.py)
    value_unit: bool = False              # belief only: the head learns Q in units of R / (1 - gamma) and the
                                          # loss is measured in them, so worlds of every gamma and reward train
                                          # one network on one scale (the universal network, learners/universal.py)
    dueling: bool = False                 # per_user and belief: Q = value of the state (pooled users) + each
                                          # target's advantage, the advantage on the scale of one reward R
                                          # (networks.py): the action gap keeps its size at any gamma
    route_value: bool = False             # belief only: each target's best head-for-best value among the users a
                                          # shortest route through it reaches, as an input (networks.py)
    index_scores: bool = False            # belief only: each target's myopic and Whittle scores as inputs
                                          # (the index baselines' rankings, networks.py)
    value_here: bool = False              # dueling only: the state's value also reads the current user's
                                          # embedding (networks.py)
    clip_targets: bool = False            # TD targets clamped to [0, R / (1 - gamma)], where every return lies
                                          # (td_loss)
    route_prior: bool = False             # route_value only: Q = the route value (head-for-best's value of
                                          # each target) + what the layers learn, from 0 (networks.py)

    def __post_init__(self) -> None:
        # the default is resolved here, so a config (and the checkpoint's copy of it) always holds a number;
        # DQNConfig(**{**cfg.to_dict(), "gamma": g}) keeps cfg's resolved value, pass None to re-resolve
        if self.updates_per_collect is None and isinstance(self.gamma, (int, float)):
            object.__setattr__(self, "updates_per_collect", updates_for_gamma(self.gamma))

    SIZED_BY_NETWORK: ClassVar[tuple[str, ...]] = ("encoder", "head")

    def for_world(self, world: WorldConfig) -> DQNConfig:
        """This config with ``network = "auto"`` resolved for ``world`` (:func:`auto_network`) and the layer
        sizes left at None set to that network's own (:data:`NETWORK_SIZES`): what a run records and a
        checkpoint keeps, so a checkpoint always names the network it holds."""
        return self.resolved(world.topology.travel)

    def resolved(self, travel: np.ndarray | None) -> DQNConfig:
        """:meth:`for_world` from the world's ``[N, N]`` travel slots; without them ``auto`` is the GRU (the
        only network that needs none)."""
        network = self.network
        if network == "auto":
            network = "gru" if travel is None else auto_network(travel)
        encoder, head = NETWORK_SIZES.get(network, NETWORK_SIZES["gru"])
        return replace(self, network=network, encoder=encoder if self.encoder is None else self.encoder,
                       head=head if self.head is None else self.head)

    def validated(self) -> DQNConfig:
        super().validated()
        check_int("opening_slices", self.opening_slices, 0)
        check_int("opening_replay", self.opening_replay, 1)
        check_choice("network", self.network, NETWORKS)
        check_choice("loss", self.loss, ("mse", "huber"))
        if not isinstance(self.user_model, bool):
            raise ConfigError(f"user_model must be true or false, got {self.user_model!r}")
        if self.user_model and self.network == "belief":
            raise ConfigError("user_model: the belief network always has the users' model as inputs; leave "
                              "user_model out (false)")
        if not isinstance(self.value_unit, bool):
            raise ConfigError(f"value_unit must be true or false, got {self.value_unit!r}")
        if self.value_unit and self.network not in ("belief", "auto"):
            raise ConfigError(f"value_unit = true needs network = 'belief' (its head is the one that reads the "
                              f"discount), got network = {self.network!r}")
        if not isinstance(self.dueling, bool):
            raise ConfigError(f"dueling must be true or false, got {self.dueling!r}")
        if self.dueling and self.network not in ("per_user", "belief", "auto"):
            raise ConfigError(f"dueling = true needs network = 'per_user' or 'belief' (the per-user head), got "
                              f"network = {self.network!r}")
        for name in READS_DISCOUNT:
            value = getattr(self, name)
            if not isinstance(value, bool):
                raise ConfigError(f"{name} must be true or false, got {value!r}")
            if value and self.network not in ("belief", "auto"):
                raise ConfigError(f"{name} = true needs network = 'belief' (it reads the discount), got network = "
                                  f"{self.network!r}")
        for name in ("value_here", "clip_targets", "route_prior"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.value_here and not self.dueling:
            raise ConfigError("value_here = true needs dueling = true (it is an input of the state's value)")
        if self.route_prior and not self.route_value:
            raise ConfigError("route_prior = true needs route_value = true (the prior is that input)")
        if self.user_model and self.network != "per_user":
            raise ConfigError(f"user_model = true needs network = 'per_user' (its per-user inputs), got network = "
                              f"{self.network!r}")
        return self


def auto_network(travel: np.ndarray) -> str:
    """The network ``network = "auto"`` trains on a world of ``travel`` slots (``[N, N]``, 0: no edge):
    ``gru`` while no decision has more than :data:`AUTO_GRU_MAX_TARGETS` targets (stay or a neighbour),
    ``belief`` beyond. The GRU's flat head learns one output per user from what the GRU remembers, and with
    dozens of targets a decision it settles on a fixed tour (78.5% of the bound on the complete graph of 64
    users); the ``belief`` network scores every target with one set of weights from that target's belief
    and model, as the index policies do (docs/dqn.md, "Belief network")."""
    targets = 1 + int((np.asarray(travel) > 0).sum(axis=1).max())
    return "gru" if targets <= AUTO_GRU_MAX_TARGETS else "belief"


#: ``(encoder, head)`` of each network where the config leaves them at None. The belief network runs its
#: layers on every (copy, user) pair, so its widths cost N times more than the GRU's: at 16 and 32 it trains
#: 4.0 times more decisions a CPU-minute than at 64 and 64 on the complete graph of 64 users, and reaches the
#: bound's 99.6% there in 10 minutes (docs/dqn.md, "Belief network")
NETWORK_SIZES = {"gru": (64, 64), "mlp": (64, 64), "per_user": (64, 64), "belief": (16, 32)}

#: the most targets of one decision (stay and the neighbours) at which ``network = "auto"`` trains the GRU:
#: 18 on the study's geometric graph of 64 users (draw 11), the densest world where the GRU is measured at
#: or above the best policy (docs/RESULTS.md, "Many users")
AUTO_GRU_MAX_TARGETS = 18


#: memory-mode ``k`` features are divided by this (and clipped at 1): slots since seen, in "long ago" units
K_SCALE = 50.0


def mission_of(world: WorldConfig) -> tuple[tuple[str, float], ...]:
    """The entries of the observation's mission block (:class:`~cw_marl.core.ObservationLayout`), in order,
    each with its scale, the entry's largest value: ``("slots_left", horizon)`` on a finite mission,
    ``("battery_left", battery_slots), ("recharge_left", recharge_slots)`` on a battery world; ``()``
    without either. The network reads each entry divided by its scale (the battery left as a fraction of a
    full one, the slots left as a fraction of the mission)."""
    out: list[tuple[str, float]] = []
    if world.horizon is not None:
        out.append(("slots_left", float(world.horizon)))
    if world.has_battery:
        out += [("battery_left", float(world.battery_slots)), ("recharge_left", float(world.recharge_slots))]
    return tuple(out)


def feature_size(n_users: int, obs_mode: str = "local", previous_position: bool = False,
                 mission: tuple[tuple[str, float], ...] = ()) -> int:
    """The observation at a decision (local: one-hot position, in-flight flag, slots to arrival, covered
    active; memory adds seen, u and k per user; a battery world its mission block), the slots the previous
    decision took and, with ``previous_position``, the previous decision's user one-hot."""
    return ObservationLayout(n_users, obs_mode).size + len(mission) + 1 + (n_users if previous_position else 0)


def features(obs: torch.Tensor, elapsed: torch.Tensor, n_max: int, obs_mode: str = "local",
             previous: torch.Tensor | None = None, mission: tuple[tuple[str, float], ...] = ()) -> torch.Tensor:
    """``[..., D]`` observation, ``[...]`` slots of the previous decision and (optionally) ``[..., N]`` the
    previous decision's user one-hot -> network input. ``mission``: the observation's last ``len(mission)``
    entries and their scales (:func:`mission_of`)."""
    if obs_mode == "memory" or mission:
        obs = obs.clone()
    if mission:
        tail = obs.shape[-1] - len(mission)
        obs[..., tail:] = obs[..., tail:] / torch.tensor([v for _, v in mission], dtype=obs.dtype)
    if obs_mode == "memory":  # the k block in "long ago" units
        k = ObservationLayout.from_size(obs.shape[-1] - len(mission), obs_mode).k_since_seen
        obs[..., k] = (obs[..., k] / K_SCALE).clamp(max=1.0)
    parts = [obs, (elapsed.float() / n_max).unsqueeze(-1)]
    if previous is not None:
        parts.append(previous.float())
    return torch.cat(parts, dim=-1)


class QNetwork(nn.Module):
    """The recurrent Q-network as torchrl modules; :meth:`policy` adds the Q-value and exploration heads."""

    def __init__(self, n_users: int, cfg: DQNConfig, obs_mode: str = "local", travel: np.ndarray | None = None,
                 activity: tuple[np.ndarray, np.ndarray] | None = None,
                 mission: tuple[tuple[str, float], ...] = (), reward: float = 1.0):
        super().__init__()
        check_choice("network", cfg.network, NETWORKS)
        cfg = cfg.resolved(travel)
        if cfg.value_unit and cfg.network != "belief":
            raise ConfigError(f"value_unit = true needs network = 'belief', and this world resolves "
                              f"network = 'auto' to {cfg.network!r}: give network = 'belief'")
        for name in READS_DISCOUNT:
            if getattr(cfg, name) and cfg.network != "belief":
                raise ConfigError(f"{name} = true needs network = 'belief', and this world resolves network = "
                                  f"'auto' to {cfg.network!r}: give network = 'belief'")
        if cfg.dueling and cfg.network not in PER_USER:
            raise ConfigError(f"dueling = true needs a per-user network, and this world resolves network = 'auto' "
                              f"to {cfg.network!r}: give network = 'belief' or 'per_user'")
        self.reward = float(reward)  # "auto" and the default sizes, from the world's travel (DQNConfig.for_world)
        self.config = cfg
        self.n_users = n_users
        # a finite mission or a battery world (mission_of): its mission block is an input, and on a battery
        # world the landing action N an output
        self.mission = tuple((str(k), float(v)) for k, v in mission)
        self.battery = any(k == "battery_left" for k, _ in self.mission)
        self.n_actions = n_users + (1 if self.battery else 0)
        if self.mission and cfg.network in PER_USER:
            raise ConfigError(f"network {cfg.network!r} reads no mission block (slots left, battery) and scores "
                              "users, not the landing action: use network = 'gru' (what 'auto' picks up to 18 "
                              "targets) or 'mlp'")
        self.network = cfg.network
        self.recurrent = cfg.network != "mlp"
        self.previous_position = cfg.previous_position
        # per_user with user_model, and belief: the world's users' p and q are buffers of the network
        self.user_model = cfg.user_model or cfg.network == "belief"
        self.state_shape: tuple[int, ...] = (1, cfg.hidden)  # recurrent_state per copy (per_user: [N, H + 3])
        if cfg.network in PER_USER:  # cw_marl/learners/networks.py; ``travel``: the world's [N, N] slots
            self._build_per_user(n_users, cfg, obs_mode, travel, activity)
            return
        self.encoder = TensorDictModule(MLP(in_features=feature_size(n_users, obs_mode, cfg.previous_position,
                                                                     self.mission),
                                            out_features=cfg.encoder,
                                            num_cells=[], activate_last_layer=True, activation_class=nn.ReLU),
                                        in_keys=["features"], out_keys=["embed"])
        if self.recurrent:
            self.gru = GRUModule(input_size=cfg.encoder, hidden_size=cfg.hidden,
                                 in_keys=["embed", "recurrent_state"], out_keys=["memory", ("next", "recurrent_state")])
        head_in = cfg.hidden if self.recurrent else cfg.encoder
        self.head = TensorDictModule(MLP(in_features=head_in, out_features=self.n_actions, num_cells=[cfg.head],
                                         activation_class=nn.ReLU),
                                     in_keys=["memory" if self.recurrent else "embed"], out_keys=["action_value"])
        spec = Categorical(self.n_actions)
        self.qvalue = QValueModule(action_value_key="action_value", action_mask_key="action_mask", spec=spec)
        parts = (self.encoder, self.gru, self.head) if self.recurrent else (self.encoder, self.head)
        self.values = TensorDictSequential(*parts)
        self.hidden_size = cfg.hidden
        self.greedy = TensorDictSequential(self.values, self.qvalue)

    def _build_per_user(self, n_users: int, cfg: DQNConfig, obs_mode: str, travel: np.ndarray | None,
                        activity: tuple[np.ndarray, np.ndarray] | None) -> None:
        from cw_marl.learners.networks import PerUserQ

        if travel is None:
            raise ConfigError(f"network {cfg.network!r} needs the world's travel slots (QNetwork(..., travel=...))")
        if self.user_model and activity is None:
            raise ConfigError(f"network {cfg.network!r} with the user model needs the users' p and q "
                              "(QNetwork(..., activity=(p, q)))")
        self.per_user = PerUserQ(n_users, obs_mode, travel, cfg.encoder, cfg.hidden, cfg.head, cfg.previous_position,
                                 activity if self.user_model else None, cell=cfg.network == "per_user",
                                 gamma=float(cfg.gamma),
                                 value_scale=self.reward / (1.0 - cfg.gamma) if cfg.value_unit else 1.0,
                                 dueling=cfg.dueling, advantage_scale=self.reward if cfg.value_unit else 1.0,
                                 route_value=cfg.route_value, index_scores=cfg.index_scores,
                                 value_here=cfg.value_here, route_prior=cfg.route_prior)
        self.state_shape = self.per_user.state_shape
        self.hidden_size = cfg.hidden
        self.values = TensorDictSequential(TensorDictModule(
            self.per_user, in_keys=["features", "action_mask", "recurrent_state", "is_init"],
            out_keys=["action_value", ("next", "recurrent_state")]))
        self.qvalue = QValueModule(action_value_key="action_value", action_mask_key="action_mask",
                                   spec=Categorical(n_users))
        self.greedy = TensorDictSequential(self.values, self.qvalue)

    def on_world(self, world: WorldConfig, gamma: float) -> QNetwork:
        """This network's layers (shared, not copied: :meth:`PerUserQ.share_layers`) on ``world`` at
        discount ``gamma``: the world's travel, users and reward and the discount are its inputs. Only the
        per-user networks run on another world; ``gru`` and ``mlp`` are sized by theirs."""
        if self.network not in PER_USER:
            raise ConfigError(f"network {self.network!r} is sized by its world's N; only per_user and belief run "
                              "on another world")
        view = QNetwork(world.n_users, replace(self.config, gamma=float(gamma)), world.obs_mode,
                        travel=world.topology.travel, activity=(world.activity.p, world.activity.q),
                        mission=mission_of(world), reward=world.reward)
        view.per_user.share_layers(self.per_user)
        return view

    def greedy_step(self, features: torch.Tensor, action_mask: torch.Tensor, state: torch.Tensor,
                    is_init: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step of :attr:`greedy` on plain tensors: ``(action [B], masked Q [B, N], next state [B, *state_shape])``.

        The same modules in the same order, without the TensorDict plumbing (0.74 -> 0.54 ms a call at batch 1
        here); tests/test_dqn.py checks it equals ``self.greedy`` exactly.
        """
        if self.network in PER_USER:
            q, state = self.per_user(features, action_mask, state, is_init)
            q = q.masked_fill(~action_mask, torch.finfo(torch.float32).min)
            return q.argmax(dim=-1), q, state
        embed = self.encoder.module(features)
        if self.recurrent:
            h0 = torch.where(is_init[:, :, None], torch.zeros_like(state), state)
            out, h = self.gru.gru(embed[:, None], h0.transpose(0, 1).contiguous())
            memory, state = out[:, 0], h.transpose(0, 1)
        else:
            memory = embed
        q = self.head.module(memory).masked_fill(~action_mask, torch.finfo(torch.float32).min)
        return q.argmax(dim=-1), q, state

    def exploring(self, cfg: DQNConfig) -> tuple[TensorDictSequential, EGreedyModule]:
        egreedy = LegalEGreedy(Categorical(self.n_actions), eps_init=cfg.eps_start, eps_end=cfg.eps_end,
                                annealing_num_steps=cfg.eps_frames, action_mask_key="action_mask")
        return TensorDictSequential(self.greedy, egreedy), egreedy



class LegalEGreedy(EGreedyModule):
    """torchrl's ``EGreedyModule`` (the same annealing, ``eps``, ``step``), its random action drawn
    uniformly among the legal ones as the argmax of uniform noise over them instead of the masked spec's
    ``torch.multinomial``, a large share of a collection step at N = 128 in a profile (256 copies x 128
    targets). :meth:`step` anneals by ``frames`` linear steps at once; torchrl's loops over the frames with
    a tensor op each (2,048 a collection)."""

    def step(self, frames: int = 1) -> None:
        delta = (self.eps_init - self.eps_end) / self.annealing_num_steps
        self.eps.data.copy_(torch.maximum(self.eps_end, self.eps - frames * delta))

    def forward(self, tensordict: TensorDict) -> TensorDict:
        tensordict.set(self.action_key, self.explore(tensordict.get(self.action_key),
                                                     tensordict.get(self.action_mask_key)))
        return tensordict

    def explore(self, action: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` on plain tensors: ``[B]`` greedy targets and ``[B, N]`` action mask -> ``[B]``
        targets, each replaced with probability ``eps`` by a uniformly drawn legal one (greedy unless
        exploring)."""
        if exploration_type() not in (ExplorationType.RANDOM, None):
            return action
        explore = torch.rand(action.shape, device=action.device) < self.eps
        noise = torch.rand(mask.shape, device=mask.device).masked_fill_(~mask, -1.0)
        return torch.where(explore, noise.argmax(dim=-1), action)


def sequence_q_values(net: QNetwork, batch: TensorDict) -> torch.Tensor:
    """Q-values ``[S, L, N]`` of a batch of slices, in recurrent mode from each slice's stored state.

    The replay's slices lie inside one episode (``EpisodeSliceSampler`` on ``traj``), so ``is_init`` can only mark
    a slice's first step, where the stored state is the collector's zero. There ``GRUModule``'s recurrent
    mode runs ``nn.GRU`` once from the first step's stored state; so does this, on the plain modules,
    without the TensorDict plumbing (docs/PERFORMANCE.md, "three fixes"). A
    slice with a reset inside takes the TensorDict path, which splits it; tests/test_dqn.py checks that
    the two agree exactly."""
    if net.network in ("gru", "mlp") and not bool(batch["is_init"][:, 1:].any()):
        embed = net.encoder.module(batch["features"])                    # [S, L, E]
        if net.recurrent:
            h0 = batch["recurrent_state"][:, 0].transpose(0, 1).contiguous()  # [1, S, H]
            embed, _ = net.gru.gru(embed, h0)
        return net.head.module(embed)
    return _sequence_q_values_td(net, batch)


def _sequence_q_values_td(net: QNetwork, batch: TensorDict) -> torch.Tensor:
    """:func:`sequence_q_values` through ``net.values`` (``GRUModule`` in recurrent mode)."""
    td = batch.select("features", "action_mask", "recurrent_state", "is_init").clone(False)
    with set_recurrent_mode(True):
        td = net.values(td)
    return td["action_value"]


def n_step_return(reward: torch.Tensor, slots: torch.Tensor | None, gamma: float, n: int
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``n``-step sums of ``[S, L]`` rewards along a slice, eq. 12 per step: step ``t``'s
    ``r_t + g^tau_t r_{t+1} + ... + g^(tau_t + .. + tau_{t+n-2}) r_{t+n-1}`` and the discount of its
    bootstrap value, ``g^(tau_t + .. + tau_{t+n-1})``, both ``[S, L - n]``; ``tau`` = the slots a step took
    (``slots``; None: one slot a step, the fleet learner's slot-level steps)."""
    L = reward.shape[1]
    log_g = float(np.log(gamma))
    ret = torch.zeros_like(reward[:, :L - n])
    elapsed = torch.zeros_like(ret)  # slots from step t to step t + i
    for i in range(n):
        ret = ret + torch.exp(log_g * elapsed) * reward[:, i:L - n + i]
        elapsed = elapsed + (1.0 if slots is None else slots[:, i:L - n + i].to(ret.dtype))
    return ret, torch.exp(log_g * elapsed)


def returns_to_end(reward: torch.Tensor, slots: torch.Tensor, gamma: float) -> torch.Tensor:
    """``[S, L]``: each step's discounted rewards to the end of its slice, eq. 12,
    ``G_t = r_t + g^tau_t G_{t+1}`` with ``G_{L-1} = r_{L-1}`` (the targets where the slice ends the mission)."""
    out = torch.empty_like(reward)
    acc = torch.zeros_like(reward[:, 0])
    for t in range(reward.shape[1] - 1, -1, -1):
        acc = reward[:, t] + gamma ** slots[:, t].to(reward.dtype) * acc
        out[:, t] = acc
    return out


def td_loss(net: QNetwork, target: QNetwork, batch: TensorDict, cfg: DQNConfig) -> tuple[torch.Tensor, dict]:
    """Double-DQN loss over slices ``[S, L]``, ``n = n_step`` decisions ahead: steps ``burn_in .. L-1-n``
    (each needs the decision ``n`` later inside the slice).

    Target of decision ``t`` (eq. 12, a decision discounted by its slots ``tau``):
    ``r_t + g^tau_t r_{t+1} + ... + g^(tau_t + .. + tau_{t+n-2}) r_{t+n-1} + g^(tau_t + .. + tau_{t+n-1}) V'(t+n)``,
    ``V'`` the target net's value of the online net's greedy legal action at ``t + n``. With ``n = 1`` this
    is the one-step target ``r_t + g^tau_t V'(t+1)``."""
    n = cfg.n_step
    q = sequence_q_values(net, batch)
    L = q.shape[1]
    with torch.no_grad():
        q_boot_online = q.detach()[:, n:]
        q_boot_target = sequence_q_values(target, batch)[:, n:]
        boot_mask = batch["action_mask"][:, n:]
        a_star = q_boot_online.masked_fill(~boot_mask, -torch.inf).argmax(dim=-1, keepdim=True)
        v_boot = q_boot_target.gather(-1, a_star).squeeze(-1)
        ret, boot_discount = n_step_return(batch["reward"], batch["slots"], cfg.gamma, n)
        y = ret + boot_discount * v_boot
        if cfg.clip_targets:
            # R > 0 and a slot pays 0 or R, so every return, Q* included, lies in [0, R / (1 - gamma)]: a
            # bootstrap value outside it is the network's error, which the max over targets feeds back into
            # every earlier decision
            y = y.clamp(0.0, net.reward / (1.0 - cfg.gamma))
    q_taken = q[:, :L - n].gather(-1, batch["action"][:, :L - n].unsqueeze(-1)).squeeze(-1)
    # burn-in only where the state is a stored one: a slice that starts an episode starts from the exact
    # (zero) state, and its first decisions, the route out of the standard start, must be trained on
    steps = torch.arange(L - n).expand_as(q_taken)
    trained = (steps >= cfg.burn_in) | batch["episode_start"][:, :1]
    ends = batch["terminated"][:, L - 1] if "terminated" in batch.keys() else None
    if ends is not None and bool(ends.any()):
        # a slice that ends where a finite mission ends: its last n decisions have no bootstrap step, and
        # need none (nothing is worth anything after the end): targets are their rewards to the end
        with torch.no_grad():
            tail_y = returns_to_end(batch["reward"][:, L - n:], batch["slots"][:, L - n:], cfg.gamma)
        tail_q = q[:, L - n:].gather(-1, batch["action"][:, L - n:].unsqueeze(-1)).squeeze(-1)
        tail_steps = torch.arange(L - n, L).expand_as(tail_q)
        tail_trained = ends[:, None] & ((tail_steps >= cfg.burn_in) | batch["episode_start"][:, :1])
        q_taken, y = torch.cat([q_taken, tail_q], dim=1), torch.cat([y, tail_y], dim=1)
        trained = torch.cat([trained, tail_trained], dim=1)
    # squared error: its minimiser is the mean target, i.e. Q. The targets here are very noisy (the next
    # observation decides between two values several R apart), and smooth L1 then learns something between
    # the median and the mean, biased differently for stays and moves (docs/dqn.md, "TD loss").
    loss_fn = nn.functional.mse_loss if cfg.loss == "mse" else nn.functional.smooth_l1_loss
    if cfg.value_unit:  # measured in units of R / (1 - gamma): a world's loss does not grow with its horizon
        scale = net.per_user.value_scale
        q_taken, y = q_taken / scale, y / scale
    loss = loss_fn(q_taken[trained], y[trained])
    return loss, {"q_mean": float(q_taken[trained].detach().mean())}


def exact_q_loss(net: QNetwork, batch: TensorDict, cfg: DQNConfig) -> tuple[torch.Tensor, dict]:
    """The squared error of the network's Q-value of **every legal target** against the exact optimum's
    (``exact_q``, :attr:`Collector.exact`), over every step after ``burn_in`` (or all of a slice that starts an
    episode; no bootstrap step is needed, so the last ``n_step`` too), in units of ``R / (1 - gamma)`` with
    ``value_unit``; a mean over (decision, legal target) pairs.

    A regression on ``Q*`` itself (distillation from the solver): no bootstrap, no noise from the next
    observation, and every target's value at once rather than the one action taken. That is what the TD
    target only reaches in expectation, and what decides the greedy choice where two targets differ by less
    than one reward."""
    q = sequence_q_values(net, batch)                                    # [S, L, N]
    L = q.shape[1]
    steps = torch.arange(L).expand(q.shape[0], L)
    trained = (steps >= cfg.burn_in) | batch["episode_start"][:, :1]
    legal = batch["action_mask"] & trained.unsqueeze(-1)
    exact = batch["exact_q"]
    if not bool(torch.isfinite(exact[legal]).all()):
        raise ValueError("exact_q: a legal target without an exact value (the solution is not of this world)")
    q_taken = q.gather(-1, batch["action"].unsqueeze(-1)).squeeze(-1)[trained]
    if cfg.value_unit:
        scale = net.per_user.value_scale
        q, exact, q_taken = q / scale, exact / scale, q_taken / scale
    loss = nn.functional.mse_loss(q[legal], exact[legal])
    return loss, {"q_mean": float(q_taken.detach().mean())}


def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    with torch.no_grad():
        for pt, po in zip(target.parameters(), online.parameters(), strict=True):
            pt.lerp_(po, tau)


class EpisodeSliceSampler(SliceSampler):
    """torchrl's ``SliceSampler`` over whole trajectories (``traj``, ``strict_length``): the same slices
    from the same random numbers (tests/test_dqn.py checks the indices against ``SliceSampler``'s), at a
    fraction of the cost (docs/PERFORMANCE.md, "sampler").

    Two things ``SliceSampler`` does per sample that training does not need: it recomputes every
    trajectory's bounds over the whole storage (here once per ``extend``: ``cache_values``, whose cache the
    buffer's ``extend`` clears, and the storage changes only by ``extend``), and it gathers the sampled
    rows a first time for truncation and ``is_init`` markers (``_finalize_index``), before the buffer
    gathers them again. :func:`training_batch` reads neither (``is_init`` comes from ``episode_start``), so
    this returns the index alone."""

    def __init__(self, slice_len: int, traj_key: str = "traj"):
        super().__init__(slice_len=slice_len, traj_key=traj_key, strict_length=True, cache_values=True)

    def _finalize_index(self, *, index: torch.Tensor, **_: object) -> tuple[tuple[torch.Tensor, ...], dict]:
        return index.to(torch.long).unbind(-1), {}


def make_replay(cfg: DQNConfig) -> ReplayBuffer:
    return ReplayBuffer(storage=LazyTensorStorage(cfg.replay_frames, ndim=2),
                        sampler=EpisodeSliceSampler(cfg.slice_len), batch_size=cfg.slice_len * cfg.slices_per_batch)


SLICE_KEYS = ("features", "action_mask", "action", "reward", "slots", "recurrent_state", "episode_start", "traj",
              "terminated")
#: a world solved exactly (:attr:`Collector.exact`) also keeps each decision's optimal Q-values
EXACT_SLICE_KEYS = (*SLICE_KEYS, "exact_q")


def make_opening_replay(cfg: DQNConfig) -> ReplayBuffer:
    """Whole episode openings ``[slice_len]`` each, sampled uniformly (see the module docstring)."""
    return ReplayBuffer(storage=LazyTensorStorage(cfg.opening_replay), batch_size=max(1, cfg.opening_slices))


def training_batch(replay: ReplayBuffer, openings: ReplayBuffer | None, cfg: DQNConfig,
                   keys: tuple[str, ...] = SLICE_KEYS) -> TensorDict:
    """``[S, L]`` slices from the replay plus, once there are enough, ``opening_slices`` episode openings."""
    batch = reshape_slices(replay.sample(), cfg).select(*keys)
    if openings is not None and cfg.opening_slices and len(openings) >= cfg.opening_slices:
        batch = torch.cat([batch, openings.sample().select(*keys)], dim=0)
    batch["is_init"] = batch["episode_start"].unsqueeze(-1)
    return batch


def reshape_slices(sample: TensorDict, cfg: DQNConfig) -> TensorDict:
    """SliceSampler returns ``[S * L]``; the recurrent loss wants ``[S, L]``.

    In recurrent mode ``GRUModule`` starts each slice (and each piece after an ``is_init``) from the
    stored ``recurrent_state`` of its first step, which is the state the collector used there (zero at
    an episode start), so ``is_init`` only needs to mark real episode starts."""
    batch = sample.reshape(cfg.slices_per_batch, cfg.slice_len)
    batch["is_init"] = batch["episode_start"].unsqueeze(-1)
    return batch


@dataclass
class Collector:
    """Steps the batched decision-level env with the exploring policy and keeps the GRU state."""

    env: object
    net: QNetwork
    policy: TensorDictSequential
    hidden: int
    n_max: int
    obs_mode: str = "local"
    opening_len: int = 0  # keep each episode's first this-many decisions as one slice (0 = none)
    # the world's exact solution (a BeliefMDPSolution of the env's world and discount), or None: with it every
    # row also holds ``exact_q [N]``, the optimal Q-value of each target at that decision (-inf: not legal)
    exact: object = None

    def __post_init__(self) -> None:
        B = self.env.batch_size[0]
        self.keys = EXACT_SLICE_KEYS if self.exact is not None else SLICE_KEYS
        td = self.env.reset()
        self.obs = td["uav", "observation"][:, 0]
        self.mask = td["uav", "action_mask"][:, 0]
        self.elapsed = torch.zeros(B, dtype=torch.int64)
        self.previous = torch.zeros(B, self.net.n_users)  # previous decision's user, one-hot (none yet)
        self.state = torch.zeros(B, *self.net.state_shape)  # [B, 1, H] (gru); per_user: [B, N, H + 3]
        self.start = torch.ones(B, 1, dtype=torch.bool)
        self.episode = torch.arange(B, dtype=torch.int64)
        self.next_episode = B
        self.episode_step = torch.zeros(B, dtype=torch.int64)  # decisions since the episode started
        self.opening: TensorDict | None = None  # [B, slice_len] the current episodes' first decisions
        self.openings: list[TensorDict] = []    # completed openings not yet handed out
        # ``net.exploring``'s policy (greedy, then LegalEGreedy) runs on plain tensors: the same modules and
        # random numbers without the TensorDict plumbing (docs/PERFORMANCE.md, "collector");
        # tests/test_dqn.py checks the rows equal the TensorDict path's
        parts = getattr(self.policy, "module", ())
        self.plain_egreedy = (parts[1] if len(parts) == 2 and parts[0] is self.net.greedy
                              and type(parts[1]) is LegalEGreedy else None)

    def act(self, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The exploring policy at the current decision: ``(action [B], next recurrent state)``."""
        if self.plain_egreedy is not None:
            action, _, state = self.net.greedy_step(feats, self.mask, self.state, self.start)
            return self.plain_egreedy.explore(action, self.mask), state
        td = TensorDict({"features": feats, "action_mask": self.mask, "recurrent_state": self.state,
                         "is_init": self.start}, batch_size=[self.env.batch_size[0]])
        td = self.policy(td)
        return td["action"], td.get(("next", "recurrent_state"), self.state)

    @torch.no_grad()
    def collect(self, steps: int) -> TensorDict:
        """``steps`` decisions of every copy, as a ``[B, steps]`` TensorDict for the replay."""
        B = self.env.batch_size[0]
        rows = []
        for _ in range(steps):
            feats = features(self.obs, self.elapsed, self.n_max, self.obs_mode,
                             self.previous if self.net.previous_position else None, self.net.mission)
            exact_q = self._exact_q() if self.exact is not None else None
            action, next_state = self.act(feats)
            step_in = TensorDict({("uav", "action"): action.unsqueeze(-1)}, batch_size=[B])
            out = self.env.step(step_in)["next"]
            reward = out["uav", "reward"][:, 0, 0]
            slots = out["slots"][:, 0]
            done = out["done"][:, 0]
            terminated = out["terminated"][:, 0]  # a finite mission's end (no value after it)
            row = TensorDict({"features": feats, "action_mask": self.mask, "action": action,
                              "reward": reward, "slots": slots, "recurrent_state": self.state,
                              "episode_start": self.start[:, 0], "traj": self.episode.clone(),
                              "terminated": terminated,
                              ("next", "done"): done.unsqueeze(-1),
                              ("next", "truncated"): (done & ~terminated).unsqueeze(-1)}, batch_size=[B])
            if exact_q is not None:
                row["exact_q"] = exact_q
            rows.append(row)
            if self.opening_len:
                self._keep_opening(rows[-1])
            self.state = next_state
            self.previous = self.obs[:, ObservationLayout(self.net.n_users, self.obs_mode).position].float()
            self.obs = out["uav", "observation"][:, 0]
            self.mask = out["uav", "action_mask"][:, 0]
            self.elapsed = slots
            self.start = torch.zeros(B, 1, dtype=torch.bool)
            if done.any():  # truncation or the mission's end: start new episodes in those copies
                reset = self.env.reset(TensorDict({"_reset": done.unsqueeze(-1)}, batch_size=[B]))
                self.obs = torch.where(done[:, None], reset["uav", "observation"][:, 0], self.obs)
                self.mask = torch.where(done[:, None], reset["uav", "action_mask"][:, 0], self.mask)
                self.elapsed = torch.where(done, 0, self.elapsed)
                self.previous = torch.where(done[:, None], 0.0, self.previous)
                self.state = torch.where(done[:, None, None], 0.0, self.state)
                self.start = done.unsqueeze(-1).clone()
                n_new = int(done.sum())
                self.episode[done] = torch.arange(self.next_episode, self.next_episode + n_new)
                self.next_episode += n_new
                self.episode_step[done] = -1
            self.episode_step += 1
        return torch.stack(rows, dim=1)  # [B, T]

    def _exact_q(self) -> torch.Tensor:
        """``[B, N]`` optimal Q-values at the current decisions, read off the core's memory (the capped state
        of the solver, :meth:`~cw_marl.solvers.value_iteration.BeliefMDPSolution.target_q_values`)."""
        core = self.env.core
        q = self.exact.target_q_values(core.position[:, 0], core.covered[:, 0], core.last_seen[:, 0],
                                       core.k_since_seen[:, 0])
        return torch.from_numpy(q).to(torch.float32)

    def _keep_opening(self, row: TensorDict) -> None:
        row = row.select(*self.keys)
        if self.opening is None:
            self.opening = row.unsqueeze(1).expand(row.batch_size[0], self.opening_len).clone()
        early = self.episode_step < self.opening_len
        if early.any():
            idx = early.nonzero().squeeze(-1)
            self.opening[idx, self.episode_step[idx]] = row[idx]
        complete = self.episode_step == self.opening_len - 1
        if complete.any():
            self.openings.append(self.opening[complete].clone())

    def take_openings(self) -> TensorDict | None:
        """The episode openings completed since the last call, ``[K, opening_len]`` (None if none)."""
        if not self.openings:
            return None
        out = torch.cat(self.openings, dim=0)
        self.openings = []
        return out


def n_max_of(world: WorldConfig) -> int:
    return max(1, int(world.topology.travel.max()))


def check_target_recompute(net: QNetwork, batch: TensorDict) -> float:
    """Largest gap between recurrent-mode Q-values of slices and a step-by-step recompute from the same
    stored state (resetting where an episode starts): 0 up to float error when the hidden state is right."""
    q_seq = sequence_q_values(net, batch)
    S, L = batch.batch_size
    state = batch["recurrent_state"][:, 0]
    worst = 0.0
    with torch.no_grad():
        for t in range(L):
            td = TensorDict({"features": batch["features"][:, t], "action_mask": batch["action_mask"][:, t],
                             "recurrent_state": state, "is_init": batch["is_init"][:, t]}, batch_size=[S])
            td = net.values(td)
            worst = max(worst, float((td["action_value"] - q_seq[:, t]).abs().max()))
            state = td.get(("next", "recurrent_state"), state)
    return worst


def copy_network(net: QNetwork) -> QNetwork:
    target = copy.deepcopy(net)
    for p in target.parameters():
        p.requires_grad_(False)
    return target


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)


def learning_rate_at(cfg: DQNConfig, progress: float) -> float:
    """``lr`` decayed linearly to ``lr_end`` as training ``progress`` goes from 0 to 1.

    A constant rate let the greedy policy drift late in training (docs/dqn.md); the decay settles it.
    """
    frac = min(1.0, max(0.0, progress))
    return cfg.lr + frac * (cfg.lr_end - cfg.lr)


def epsilon_at(cfg: DQNConfig, frames: int) -> float:
    frac = min(1.0, frames / cfg.eps_frames)
    return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)
