"""A fleet of UAVs that learn together: one recurrent Q-network shared by all ``M`` UAVs (CleanRL style).

Read top to bottom: config, features, network, mixer, collector, loss. The algorithm the shared training
loop (:mod:`cw_marl.learners.offpolicy`) runs, the checkpoints and the evaluator's policy are in
:mod:`cw_marl.learners.fleet_train`; the choices in ``docs/dqn.md``, "Fleets".

**Slot level, every UAV every slot.** The UAVs' decisions fall in different slots (one hovers while the
other is in flight), so there is no common "decision" step for the team. Training therefore steps the
batched torchrl env at slot level (:class:`cw_marl.envs.torchrl_env.ChaseOrWaitTorchEnv`,
``decision_level=False``): at every slot every UAV acts, and a UAV in flight has one legal action,
"continue" (its target; the action mask says so). Each slot is one joint transition with one team reward
(the sum of the UAVs' rewards) and one discount ``gamma``: exactly what a value-decomposition mixer needs
(``Q_tot(s_t, a_t)`` mixes the ``M`` UAVs' Q-values *of the same slot*), and the TD target chains through
a flight by the forced steps, whose Q-value is the only legal one.

**What a UAV sees** (decentralised execution): its own row of the core's ``"memory"`` observation (one-hot
position or flight target, in-flight flag, slots to arrival, covered user active, and per user: seen,
last state ``u``, slots since ``k``), which is its own memory on a decentralised world and the team memory
with ``share_observations``; its index, one-hot (the network is shared, so the index is what lets the
UAVs specialise); optionally (``see_others``) how many other UAVs hover over or head for each user (the
announced targets the coordinated fleet baselines read; off by default).

**Network** (weights shared by the ``M`` UAVs, one GRU state per UAV): features -> torchrl ``MLP``
encoder -> ``nn.GRU`` (the UAV axis folded into the batch) -> ``MLP`` head -> Q-values ``[..., M, N]``
(``dueling``: a state value plus mean-centred advantages; ``scale_values``: in units of
``R / (1 - gamma)``), masked to the legal targets. ``q_head = "per_target"`` replaces the head's one
output per user by one MLP shared by all targets, run on the UAV's candidates only (its user and that
user's neighbours, the targets it may choose; the others' Q-values are 0 and always masked): target
``j``'s Q-value comes from the UAV's GRU output and ``j``'s own inputs (is it the UAV's user, is it
active now, seen, ``u``, ``k``, the travel slots to it, and the optional others-count and
previous-position entries of ``j``; with ``others_distance``, the shortest travel from ``j`` to the
nearest other UAV, so "which way keeps me away from the others" is an input, not something the GRU must
work out from the others' positions). The flat head must learn, for every position, which of its ``3N``
memory inputs belong to the neighbours; on a ring of 32 users it waits over idle users where spaced round
robin flies on (docs/dqn.md, "Fleets"). The per-target head reads a neighbour's ``k`` directly, and its
weights do not grow with ``N``.

**Learners on the team reward** (``mixer``): ``"vdn"`` (torchrl's ``VDNMixer``: ``Q_tot = sum_m Q_m``,
target ``r + gamma sum_m Q'_m(next, a*_m)``), ``"qmix"`` (torchrl's ``QMixer`` over the concatenated
features of all UAVs as the state; training only, execution stays per UAV), or ``"independent"`` (each
UAV's ``Q_m`` regressed on ``r + gamma Q'_m(next, a*_m)`` with the shared reward ``r``: independent
learners). Double DQN (the online net picks ``a*`` under the *next* mask, the soft-updated target values
it), ``n_step``-slot targets (3 by default: a reward reaches the value of the slots before it three
times faster than with one-step targets), squared error, R2D2 replay as in :mod:`cw_marl.learners.dqn`:
``EpisodeSliceSampler`` (torchrl's ``SliceSampler``, cheaper) over whole episodes of one env copy, each stored
step keeps the GRU states it was collected with, a slice starts from its first step's stored state and its
first ``burn_in`` steps are not trained on, except where the slice starts an episode (its state is exactly
zero). Episodes end only by truncation, so every target bootstraps; the last ``n_step`` slots of a slice have
no bootstrap slot inside it and are not trained on.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.modules import MLP, QMixer, VDNMixer

from cw_marl.core import ObservationLayout
from cw_marl.learners.config import OffPolicyConfig
from cw_marl.learners.dqn import K_SCALE, EpisodeSliceSampler, n_step_return
from cw_marl.learners.networks import TRAVEL_SCALE
from cw_marl.model.config import WorldConfig
from cw_marl.model.topology import action_targets_of, shortest_travel
from cw_marl.model.validation import ConfigError, check_choice, check_int, check_real

MIXERS = ("vdn", "qmix", "independent")
#: how the Q-values come out of a UAV's GRU output (module docstring, "Network")
Q_HEADS = ("flat", "per_target")
#: per-target inputs of the ``per_target`` head before the optional ones (order in :func:`target_inputs`)
TARGET_INPUTS = 6
#: fleet rules (cw_marl/policies/fleet.py, by their registry names) that may fly some of the training copies
DEMONSTRATORS = ("none", "partition", "spaced_round_robin", "round_robin_coordinated", "myopic_coordinated",
                 "whittle_coordinated")


@dataclass(frozen=True)
class FleetDQNConfig(OffPolicyConfig):
    """Every hyper-parameter of the fleet learner (a ``[fleet_learner]`` table). A frame is one slot of one
    env copy (all UAVs act); the shared fields and their defaults are
    :class:`~cw_marl.learners.config.OffPolicyConfig`'s."""

    WHAT: ClassVar[str] = "fleet learner"

    n_step: int = 3                       # TD target n slots ahead (1: one-step)
    mixer: str = "vdn"                    # "vdn", "qmix" or "independent" (module docstring)
    qmix_embed: int = 32
    dueling: bool = False                 # head = state value + advantages (mean-centred), Wang et al. 2016
    q_head: str = "flat"                  # "flat" (one output per user) or "per_target" (one shared MLP per
                                          # target on the GRU output and that target's own inputs)
    scale_values: bool = False            # Q in units of R / (1 - gamma) (fleet_train.value_scale); measured
                                          # no better in 3-minute runs (docs/dqn.md, "Fleets")
    see_others: bool = False              # other UAVs' positions / flight targets as an input
    others_distance: bool = False         # per_target + see_others: each target's travel to the nearest
                                          # other UAV (its user or flight target) as one more target input
    demonstrator: str = "none"            # a fleet rule (DEMONSTRATORS) that flies demo_share of the env copies
    demo_share: float = 0.0               # fraction of the copies it flies (their slots fill the replay like
                                          # the others: off-policy data, no imitation loss; docs/dqn.md "Fleets")

    def validated(self) -> FleetDQNConfig:
        super().validated()
        check_choice("mixer", self.mixer, MIXERS)
        check_choice("q_head", self.q_head, Q_HEADS)
        if self.q_head == "per_target" and self.dueling is True:
            raise ConfigError("dueling applies to q_head = 'flat' only (the per_target head has no state value "
                              "output); set dueling = false or q_head = 'flat'")
        check_int("qmix_embed", self.qmix_embed, 1)
        check_int("slice_len", self.slice_len, 3)
        check_choice("demonstrator", self.demonstrator, DEMONSTRATORS)
        check_real("demo_share", self.demo_share, 0.0, 1.0, high_open=True)
        if (self.demonstrator == "none") != (self.demo_share == 0.0):
            raise ConfigError("demonstrator and demo_share go together: a demonstrator other than 'none' needs "
                              f"demo_share in (0, 1), and demo_share > 0 needs one; got demonstrator = "
                              f"{self.demonstrator!r}, demo_share = {self.demo_share}")
        if self.demo_share > 0.0 and round(self.demo_share * self.batch_envs) < 1:
            raise ConfigError(f"demo_share = {self.demo_share} of batch_envs = {self.batch_envs} copies is no copy; "
                              f"use demo_share >= {0.5 / self.batch_envs:.3g}")
        # a slice lies inside one episode, and the replay holds at least one episode of every env copy
        check_int("max_slots", self.max_slots, self.slice_len)
        check_int("replay_frames", self.replay_frames, self.batch_envs * self.max_slots)
        for name in ("see_others", "others_distance", "dueling", "scale_values"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.others_distance and (self.q_head != "per_target" or not self.see_others):
            raise ConfigError("others_distance needs q_head = 'per_target' and see_others = true (it is a target "
                              f"input of that head, from the others' positions); got q_head = {self.q_head!r}, "
                              f"see_others = {self.see_others}")
        return self


# ------------------------------------------------------------------------------------------- features
def training_world(world: WorldConfig, max_slots: int) -> WorldConfig:
    """The world the collector steps: the same dynamics, observed in ``"memory"`` mode (what the network
    reads; the observation mode changes no transition), episodes of ``max_slots`` slots."""
    return replace(world, obs_mode="memory", max_slots=max_slots)


def feature_blocks(n_users: int, n_uavs: int, see_others: bool = False, previous_position: bool = False,
                   mission: tuple[tuple[str, float], ...] = ()) -> dict[str, slice]:
    """Where each part of a UAV's network input lies, in the order :func:`network_features` builds it: the
    memory-mode ``observation`` (with a battery world's mission block at its end,
    :func:`cw_marl.learners.dqn.mission_of`), the UAV's ``index`` one-hot, then, if on, ``others`` and
    ``previous``."""
    sizes = {"observation": ObservationLayout(n_users, "memory").size + len(mission), "index": n_uavs}
    if see_others:
        sizes["others"] = n_users
    if previous_position:
        sizes["previous"] = n_users
    out, start = {}, 0
    for name, n in sizes.items():
        out[name] = slice(start, start + n)
        start += n
    return out


def feature_size(n_users: int, n_uavs: int, see_others: bool = False, previous_position: bool = False,
                 mission: tuple[tuple[str, float], ...] = ()) -> int:
    return list(feature_blocks(n_users, n_uavs, see_others, previous_position, mission).values())[-1].stop


class PreviousPosition:
    """The user each UAV was at (or flying to) before its current one, one-hot ``[..., M, N]`` (zeros until
    it first moves), tracked from the observations alone: when a UAV's one-hot position changes, the old one
    becomes its previous position. After a flight that is where the UAV came from, so "keep going the same
    way round" is a lookup (the single-UAV learner's ``previous_position``, docs/dqn.md).

    ``update(obs)`` every slot with the new observations (idempotent for the same ones), ``clear(rows)``
    where episodes restart (after ``update`` with their first observations)."""

    def __init__(self, obs: torch.Tensor, mission: int = 0):
        self._position = ObservationLayout.from_size(obs.shape[-1] - mission, "memory").position
        self.last = obs[..., self._position].clone()
        self.prev = torch.zeros_like(self.last)

    def update(self, obs: torch.Tensor) -> torch.Tensor:
        pos = obs[..., self._position]
        changed = (pos != self.last).any(dim=-1, keepdim=True)
        self.prev = torch.where(changed, self.last, self.prev)
        self.last = pos.clone()
        return self.prev

    def clear(self, rows: torch.Tensor) -> None:
        self.prev = torch.where(rows.reshape(-1, *([1] * (self.prev.dim() - 1))), 0.0, self.prev)


def network_features(net: FleetQNetwork, obs: torch.Tensor, previous: PreviousPosition) -> torch.Tensor:
    """What ``net`` reads: :func:`fleet_features` then :func:`with_previous`."""
    return with_previous(net, fleet_features(obs, net.see_others, net.mission), previous)


def with_previous(net: FleetQNetwork, feats: torch.Tensor, previous: PreviousPosition) -> torch.Tensor:
    """``feats`` and, if ``net`` was built with ``previous_position``, the tracker's previous positions
    (``previous`` already updated with the slot's observations)."""
    return torch.cat([feats, previous.prev], dim=-1) if net.previous_position else feats


def uav_features(obs: torch.Tensor, uav: torch.Tensor, n_uavs: int,
                 mission: tuple[tuple[str, float], ...] = ()) -> torch.Tensor:
    """``[..., D]`` memory-mode observations of single UAVs with indices ``uav [...]`` (of a fleet of
    ``n_uavs``) -> ``[..., D + n_uavs]`` network inputs: the observation (``k`` in "long ago" units; a
    battery world's mission block divided by its scales, ``mission``) and the UAV's index one-hot. What one
    UAV needs to act alone (the policy service's per-UAV sessions)."""
    lay = ObservationLayout.from_size(obs.shape[-1] - len(mission), "memory")
    obs = obs.clone()
    obs[..., lay.k_since_seen] = (obs[..., lay.k_since_seen] / K_SCALE).clamp(max=1.0)
    if mission:
        obs[..., lay.size:] = obs[..., lay.size:] / torch.tensor([v for _, v in mission], dtype=obs.dtype)
    return torch.cat([obs, torch.nn.functional.one_hot(uav, n_uavs).to(obs.dtype)], dim=-1)


def fleet_features(obs: torch.Tensor, see_others: bool = False,
                   mission: tuple[tuple[str, float], ...] = ()) -> torch.Tensor:
    """``[..., M, D]`` memory-mode observations of the ``M`` UAVs -> ``[..., M, F]`` network inputs: each
    UAV's :func:`uav_features` and, with ``see_others``, how many *other* UAVs hover over or head for each
    user."""
    M, D = obs.shape[-2:]
    feats = uav_features(obs, torch.arange(M).expand(obs.shape[:-1]), M, mission)
    if not see_others:
        return feats
    pos = obs[..., ObservationLayout.from_size(D - len(mission), "memory").position]  # [..., M, N]
    return torch.cat([feats, pos.sum(dim=-2, keepdim=True) - pos], dim=-1)


# -------------------------------------------------------------------------------------------- network
class FleetQNetwork(nn.Module):
    """One recurrent Q-network for every UAV of the fleet: per-UAV inputs ``[..., M, F]`` and GRU states
    ``[..., M, H]``; the weights are shared, the states are not."""

    def __init__(self, n_users: int, n_uavs: int, cfg: FleetDQNConfig, value_scale: float = 1.0,
                 travel: np.ndarray | None = None, mission: tuple[tuple[str, float], ...] = ()):
        super().__init__()
        self.n_users, self.n_uavs, self.hidden = n_users, n_uavs, cfg.hidden
        # a battery world (cw_marl.learners.dqn.mission_of): the mission block is an input, landing (action N)
        # one more output of the flat head
        self.mission = tuple((str(k), float(v)) for k, v in mission)
        self.battery = any(k == "battery_left" for k, _ in self.mission)
        self.n_actions = n_users + (1 if self.battery else 0)
        if self.mission and cfg.q_head == "per_target":
            raise ConfigError("q_head = 'per_target' scores users, not the landing action of a battery world: use "
                              "q_head = 'flat'")
        # Q = value_scale x the head's output. Adam moves each weight by about lr per step whatever the
        # gradient's size, so an unscaled head needs thousands of steps just to reach values near
        # R / (1 - gamma) (10 at gamma 0.9); in those units the head's outputs are O(1) (a persistent buffer:
        # the checkpoint carries it)
        self.register_buffer("value_scale", torch.tensor(float(value_scale)))
        self.see_others = cfg.see_others
        self.previous_position = cfg.previous_position
        self.encoder = MLP(in_features=feature_size(n_users, n_uavs, cfg.see_others, cfg.previous_position,
                                                    self.mission),
                           out_features=cfg.encoder,
                           num_cells=[], activate_last_layer=True, activation_class=nn.ReLU)
        self.gru = nn.GRU(cfg.encoder, cfg.hidden, batch_first=True)
        self.dueling = cfg.dueling
        self.q_head = cfg.q_head
        self.others_distance = cfg.others_distance
        if cfg.q_head == "per_target":
            if travel is None or np.shape(travel) != (n_users, n_users):
                raise ConfigError(f"q_head = 'per_target' needs the world's [{n_users}, {n_users}] travel slots")
            # the world's edges, not a weight (non-persistent: the checkpoint's world rebuilds it)
            self.register_buffer("travel", torch.tensor(np.asarray(travel, dtype=np.float32)), persistent=False)
            # [N, 1 + max degree]: each user itself, then its neighbours (padded with itself): the only
            # targets a UAV there can choose (Topology.action_targets' rule), the only ones the head values
            self.register_buffer("candidates", torch.from_numpy(action_targets_of(np.asarray(travel))),
                                 persistent=False)
            n_in = TARGET_INPUTS + (1 if cfg.see_others else 0) + (1 if cfg.previous_position else 0)
            if cfg.others_distance:
                # [N, N] shortest travel slots over the diameter (in [0, 1]): a world's fact, not a weight
                d = shortest_travel(np.asarray(travel))
                self.register_buffer("distance", torch.tensor(d / d.max(), dtype=torch.float32), persistent=False)
                self.others_block = feature_blocks(n_users, n_uavs, True, cfg.previous_position)["others"]
                n_in += 1
            # an MLP on [h, x_j] with one hidden layer, its first layer split as W_h h + W_x x_j: the GRU
            # output's part is computed once per UAV, not once per target
            self.head = nn.ModuleDict({"state": nn.Linear(cfg.hidden, cfg.head),
                                       "target": nn.Linear(n_in, cfg.head, bias=False),
                                       "out": nn.Linear(cfg.head, 1)})
        else:
            self.head = MLP(in_features=cfg.hidden, out_features=self.n_actions + (1 if cfg.dueling else 0),
                            num_cells=[cfg.head], activation_class=nn.ReLU)

    def initial_state(self, batch: int) -> torch.Tensor:
        return torch.zeros(batch, self.n_uavs, self.hidden)

    def nearest_other(self, cand: torch.Tensor, others: torch.Tensor) -> torch.Tensor:
        return nearest_other_distance(self.distance, cand, others)

    def step(self, feats: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One slot: ``feats [B, M, F]``, ``state [B, M, H]`` -> Q-values ``[B, M, N]`` (unmasked), next state."""
        B, M, _ = feats.shape
        x = self.encoder(feats).reshape(B * M, 1, -1)
        out, h = self.gru(x, state.reshape(1, B * M, self.hidden).contiguous())
        return self._q(out[:, 0].reshape(B, M, self.hidden), feats), h[0].reshape(B, M, self.hidden)

    def sequence(self, feats: torch.Tensor, state0: torch.Tensor) -> torch.Tensor:
        """Slices: ``feats [S, L, M, F]`` from the states ``state0 [S, M, H]`` -> Q-values ``[S, L, M, N]``."""
        S, L, M, _ = feats.shape
        x = self.encoder(feats).permute(0, 2, 1, 3).reshape(S * M, L, -1)
        out, _ = self.gru(x, state0.reshape(1, S * M, self.hidden).contiguous())
        return self._q(out.reshape(S, M, L, self.hidden).permute(0, 2, 1, 3), feats)

    def _q(self, h: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        """GRU outputs ``h [..., M, H]`` and the inputs ``feats [..., M, F]`` of the same slots -> Q-values
        ``[..., M, N]`` (dueling: ``V + A - mean(A)``; the mask is applied afterwards)."""
        if self.q_head == "per_target":
            x = target_inputs(feats, self.n_users, self.n_uavs, self.travel, self.see_others, self.previous_position)
            cand = self.candidates[feats[..., :self.n_users].argmax(dim=-1)]           # [..., M, C]
            xc = x.gather(-2, cand[..., None].expand(*cand.shape, x.shape[-1]))          # [..., M, C, n_in]
            if self.others_distance:
                xc = torch.cat([xc, self.nearest_other(cand, feats[..., self.others_block])[..., None]], dim=-1)
            z = torch.relu(self.head["state"](h)[..., None, :] + self.head["target"](xc))  # [..., M, C, head]
            qc = self.head["out"](z).squeeze(-1) * self.value_scale
            # a target no UAV there may choose gets 0: masked wherever a Q-value is used
            return torch.zeros(*cand.shape[:-1], self.n_users, dtype=qc.dtype).scatter(-1, cand, qc)
        out = self.head(h)
        if self.dueling:
            value, adv = out[..., :1], out[..., 1:]
            out = value + adv - adv.mean(dim=-1, keepdim=True)
        return out * self.value_scale


def nearest_other_distance(distance: torch.Tensor, cand: torch.Tensor, others: torch.Tensor) -> torch.Tensor:
    """``[..., M, C]``: for each candidate target, the shortest travel (``distance [N, N]``, in diameter
    units) from it to the nearest user another UAV hovers over or heads for (``others [..., M, N]`` > 0);
    1 (a diameter) where no other UAV is there. The world's diameter, not ``TRAVEL_SCALE`` as for the
    other travel inputs: the input is "how far, of the most there is" (a fleet checkpoint runs only on
    worlds of its own ``N`` and ``M``: :func:`cw_marl.learners.fleet_train.load_fleet`)."""
    d = distance[cand]                                                            # [..., M, C, N]
    return torch.where(others[..., None, :] > 0, d, torch.ones_like(d)).amin(dim=-1)


def target_inputs(feats: torch.Tensor, n_users: int, n_uavs: int, travel: torch.Tensor, see_others: bool,
                  previous_position: bool) -> torch.Tensor:
    """The ``per_target`` head's inputs of every target, ``[..., M, N, TARGET_INPUTS (+ 1 + 1)]``, sliced
    from the network's inputs ``feats [..., M, F]`` (:func:`network_features`): target ``j`` is the UAV's
    user (or flight target), ``j`` is that and active now, ``j`` seen, its ``u``, its ``k`` (in
    ``K_SCALE`` units, capped at 1), the travel slots from the UAV's user to ``j`` (``/ TRAVEL_SCALE``; 0 for
    itself and non-neighbours); then, if built with them, how many other UAVs hover over or head for ``j``
    (``see_others``) and whether ``j`` was the UAV's previous user (``previous_position``)."""
    lay = ObservationLayout(n_users, "memory")
    pos = feats[..., lay.position]
    parts = [pos, pos * feats[..., lay.covered_active, None], feats[..., lay.seen], feats[..., lay.last_seen],
             feats[..., lay.k_since_seen], (pos @ travel) / TRAVEL_SCALE]
    blocks = feature_blocks(n_users, n_uavs, see_others, previous_position)
    parts += [feats[..., blocks[name]] for name in ("others", "previous") if name in blocks]
    return torch.stack(parts, dim=-1)


def masked(q: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return q.masked_fill(~mask, torch.finfo(q.dtype).min)


def greedy(q: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``[..., M]`` the best legal target of each UAV (in flight: its target, the only legal one)."""
    return masked(q, mask).argmax(dim=-1)


def explore(q: torch.Tensor, mask: torch.Tensor, eps: float) -> torch.Tensor:
    """Epsilon-greedy over the *legal* targets only, independently per UAV."""
    g = greedy(q, mask)
    N = mask.shape[-1]
    rand = torch.multinomial(mask.reshape(-1, N).float(), 1).reshape(g.shape)
    return torch.where(torch.rand(g.shape) < eps, rand, g)


# --------------------------------------------------------------------------------------------- mixer
class FleetLearner(nn.Module):
    """The shared Q-network and, for ``vdn`` / ``qmix``, torchrl's mixer (the trainable whole; the target
    network is a copy of it). ``mix(q [..., M, 1], feats [..., M, F]) -> [..., 1]`` (``independent``: the
    per-UAV values unchanged, ``[..., M, 1]``)."""

    def __init__(self, n_users: int, n_uavs: int, cfg: FleetDQNConfig, value_scale: float = 1.0,
                 travel: np.ndarray | None = None, mission: tuple[tuple[str, float], ...] = ()):
        super().__init__()
        self.net = FleetQNetwork(n_users, n_uavs, cfg, value_scale, travel, mission)
        self.kind = cfg.mixer
        F = feature_size(n_users, n_uavs, cfg.see_others, cfg.previous_position, mission)
        if cfg.mixer == "vdn":
            self.mixer = VDNMixer(n_agents=n_uavs, device="cpu")
        elif cfg.mixer == "qmix":
            self.mixer = QMixer(state_shape=(n_uavs * F,), mixing_embed_dim=cfg.qmix_embed, n_agents=n_uavs,
                                device="cpu")
        else:
            self.mixer = None

    def mix(self, q: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        if self.mixer is None:
            return q
        if self.kind == "qmix":
            return self.mixer(q, feats.flatten(-2).contiguous())  # QMixer views its state
        return self.mixer(q)


# ------------------------------------------------------------------------------------------ collector
SLICE_KEYS = ("features", "action_mask", "action", "reward", "recurrent_state", "episode_start", "traj")


def make_replay(cfg: FleetDQNConfig) -> ReplayBuffer:
    """``[env copy, time]`` rows, sliced along time within one episode of one copy (``traj``)."""
    return ReplayBuffer(storage=LazyTensorStorage(cfg.replay_frames // cfg.batch_envs * cfg.batch_envs, ndim=2),
                        sampler=EpisodeSliceSampler(cfg.slice_len),
                        batch_size=cfg.slice_len * cfg.slices_per_batch)


def training_batch(replay: ReplayBuffer, cfg: FleetDQNConfig) -> TensorDict:
    """``[S, L]`` slices (the sampler hands them out flat)."""
    return replay.sample().reshape(cfg.slices_per_batch, cfg.slice_len).select(*SLICE_KEYS)


@dataclass
class FleetCollector:
    """Steps the batched slot-level env (``M`` UAVs) with the exploring shared network; keeps the GRU
    state of every UAV of every copy and the episode bookkeeping for the replay."""

    env: object  # ChaseOrWaitTorchEnv on training_world(world)
    net: FleetQNetwork
    demonstrator: object | None = None    # a fleet rule's batched policy (act(core) -> [B, M]) ...
    demo_copies: int = 0                  # ... that flies copies 0 .. demo_copies - 1 instead of the network

    def __post_init__(self) -> None:
        B = self.env.batch_size[0]
        if not 0 <= self.demo_copies <= B or (self.demo_copies > 0) != (self.demonstrator is not None):
            raise ValueError(f"demo_copies must be in 0..{B} (the env copies), > 0 exactly when a demonstrator "
                             f"is given; got {self.demo_copies}")
        if self.demonstrator is not None:
            self.demonstrator.reset(self.env.core)
        td = self.env.reset()
        self.obs = td["uav", "observation"]                   # [B, M, D]
        self.mask = td["uav", "action_mask"]                  # [B, M, N]
        self.state = self.net.initial_state(B)
        self.previous = PreviousPosition(self.obs, len(self.net.mission))
        self.start = torch.ones(B, dtype=torch.bool)
        self.episode = torch.arange(B, dtype=torch.int64)
        self.next_episode = B

    @torch.no_grad()
    def collect(self, steps: int, eps: float) -> TensorDict:
        """``steps`` slots of every copy as a ``[B, steps]`` TensorDict (reward: the team's)."""
        B = self.env.batch_size[0]
        rows = []
        for _ in range(steps):
            feats = network_features(self.net, self.obs, self.previous)
            q, next_state = self.net.step(feats, self.state)
            action = explore(q, self.mask, eps)
            if self.demo_copies:  # the rule reads the same core state the observations came from
                demo = torch.from_numpy(np.asarray(self.demonstrator.act(self.env.core), dtype=np.int64))
                action[:self.demo_copies] = demo[:self.demo_copies].to(action.dtype)
            out = self.env.step(TensorDict({("uav", "action"): action}, batch_size=[B]))["next"]
            reward = out["uav", "reward"][..., 0].sum(-1)     # the team reward: the sum over UAVs
            done = out["done"][:, 0]
            rows.append(TensorDict({"features": feats, "action_mask": self.mask, "action": action,
                                    "reward": reward, "recurrent_state": self.state,
                                    "episode_start": self.start, "traj": self.episode.clone(),
                                    ("next", "done"): done.unsqueeze(-1),
                                    ("next", "truncated"): done.unsqueeze(-1)}, batch_size=[B]))
            self.state = next_state
            self.obs, self.mask = out["uav", "observation"], out["uav", "action_mask"]
            self.previous.update(self.obs)
            self.start = torch.zeros(B, dtype=torch.bool)
            if done.any():  # truncation: new episodes in those copies
                reset = self.env.reset(TensorDict({"_reset": done.unsqueeze(-1)}, batch_size=[B]))
                self.obs = torch.where(done[:, None, None], reset["uav", "observation"], self.obs)
                self.mask = torch.where(done[:, None, None], reset["uav", "action_mask"], self.mask)
                self.state = torch.where(done[:, None, None], 0.0, self.state)
                self.previous.update(self.obs)
                self.previous.clear(done)
                self.start = done.clone()
                n_new = int(done.sum())
                self.episode[done] = torch.arange(self.next_episode, self.next_episode + n_new)
                self.next_episode += n_new
        return torch.stack(rows, dim=1)  # [B, T]


# ----------------------------------------------------------------------------------------------- loss
def td_loss(learner: FleetLearner, target: FleetLearner, batch: TensorDict, cfg: FleetDQNConfig
            ) -> tuple[torch.Tensor, dict]:
    """Double-DQN loss on the team reward over slices ``[S, L]``, ``n = n_step`` slots ahead, mixed by the
    learner's mixer (``independent``: one regression per UAV, each on the team reward).

    Target of slot ``t``: ``r_t + gamma r_{t+1} + ... + gamma^(n-1) r_{t+n-1} + gamma^n V'(t + n)``, with
    ``V'`` the target network's (mixed) value of the online network's greedy legal actions at ``t + n``.
    Trained: slots ``burn_in .. L-1-n`` (all from 0 where the slice starts an episode)."""
    n = cfg.n_step
    feats, mask = batch["features"], batch["action_mask"]            # [S, L, M, F], [S, L, M, N]
    state0 = batch["recurrent_state"][:, 0]                          # [S, M, H]
    q = learner.net.sequence(feats, state0)                           # [S, L, M, N]
    L = q.shape[1]
    q_taken = q[:, :L - n].gather(-1, batch["action"][:, :L - n, :, None])  # [S, L-n, M, 1]
    with torch.no_grad():
        a_star = greedy(q.detach()[:, n:], mask[:, n:]).unsqueeze(-1)  # the online net's pick, that slot's mask
        v_boot = target.net.sequence(feats, state0)[:, n:].gather(-1, a_star)  # [S, L-n, M, 1]
        v_boot = target.mix(v_boot, feats[:, n:])
        ret, boot_discount = n_step_return(batch["reward"], None, cfg.gamma, n)  # [S, L-n]: slot steps
        ret, boot_discount = ret[..., None], boot_discount[..., None]  # [S, L-n, 1]
        if learner.mixer is None:                                     # [S, L-n, 1, 1]: every UAV's target
            ret, boot_discount = ret[..., None], boot_discount[..., None]
        y = ret + boot_discount * v_boot
    pred = learner.mix(q_taken, feats[:, :L - n])
    steps = torch.arange(L - n)[None, :].expand(pred.shape[0], L - n)
    trained = (steps >= cfg.burn_in) | batch["episode_start"][:, :1]
    loss = nn.functional.mse_loss(pred[trained], y[trained])
    return loss, {"q_mean": float(q_taken.detach().mean())}
