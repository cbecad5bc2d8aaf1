"""A Q-network whose parameter count does not depend on the number of users or on the graph.

``network = "per_user"`` (``cw-marl train --network per_user``): one memory cell per user, the same
weights for every user (a ``GRUCell`` applied to each user), fed at every decision what the UAV knows of
that user:

- whether it is the current position and, if so, whether it is active now (the covered user is observed);
- whether it was ever seen, its last observed state ``u`` and the slots since ``k`` (the paper's refined
  state, Section 5.1), kept exactly by the network itself from the local observation;
- the travel slots from the current position to it (0 where it is not a neighbour), whether it is a legal
  target, whether it was the previous decision's position (the way the UAV came), and the slots the
  previous decision took;
- with ``user_model = true`` (``DQNConfig.user_model``) also what the model says of the user, as the planner
  and the index baselines know it: its belief now (eqs. 2-3 from ``u`` and ``k``; ``b_H`` where never
  seen), its belief on arrival (the belief ``travel`` slots later), its stationary belief ``b_H`` (eq. 5)
  and its correlation ``lambda = q - p``. Then a cell knows a hot or a sticky user on sight, on any world,
  instead of inferring its kind from the few observations a large world allows.

``network = "belief"`` is the same network without the cell: the user model's inputs are always on, and
given ``p`` and ``q`` the belief (eqs. 2-3, from the exactly kept ``u`` and ``k``) is all that the UAV's
history says of a user, so there is nothing left for a cell to remember. Each user's inputs go through
two layers instead, and three more inputs carry the discount: ``gamma``, the flight's discount
``gamma ** n`` and the travel-discounted index ``(1 - gamma) gamma ** n T^n(b) / (1 - gamma q)`` (what
arriving at the user and staying while it is active is worth, in units of ``R / (1 - gamma)``). The
recurrent state is then the memory alone, ``[B, N, 3]``.

With ``index_scores = true`` (``DQNConfig.index_scores``, belief only) each target also gets the scores the
two index baselines rank it by (:mod:`cw_marl.policies.index`): the myopic score ``gamma^d T^d(b)`` and the
Whittle score ``gamma^d W(u, k + d)``, ``d`` the slots to its first collectable slot (the travel; for the
current user 0 if active, else 1), ``W`` the user's Whittle index table (its ``b_H`` column where never
seen). Each baseline's choice is then the argmax of one input, which the head can follow where that
baseline is right and leave where it is not; without them it must form the products of ``gamma^d`` and a
belief itself, more precisely than two targets' gap, at every discount.

The Q-value of target ``i`` comes from cell ``i``'s output, those inputs (the travel to ``i`` among them)
and a pooled summary of all cells (mean and max over users); "stay" is the current position's target.
Nothing sized by ``N`` is a parameter, so one checkpoint runs on any topology and any ``N``
(:func:`check_world_override`). The world enters only as a non-persistent buffer (the travel slots), which
is not in the checkpoint's weights; with ``user_model`` so are the users' ``p`` and ``q``.

The recurrent state is ``[B, N, H + 3]`` per copy: each user's GRU state ``H`` followed by its ``seen``,
``u`` and ``k`` (raw slots). The GRU network's is ``[B, 1, H]``; :attr:`PerUserQ.state_shape` and
``QNetwork.state_shape`` give the per-copy shape to the collector and the policy's memory, and the replay
stores whatever the collector hands it.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn
from torchrl.modules import MLP

from cw_marl.core import ObservationLayout
from cw_marl.model.activity import correlation, stationary_belief
from cw_marl.model.validation import ConfigError

#: slots since seen ``k``: one feature ``min(k / K_SCALE, 1)`` and one ``log1p(k) / log1p(K_LOG)``, which does
#: not saturate on large worlds (a ring of 128 users and 2 slots an edge has a round trip of 256 slots)
K_SCALE = 50.0
K_LOG = 1000.0
#: travel slots (to a target, of the previous decision) are divided by this: a fixed unit, not the world's
#: longest edge, so that a feature means the same number of slots on every world
TRAVEL_SCALE = 10.0
#: per-user inputs of a cell (see the module docstring; order in :meth:`PerUserQ._memory_inputs`)
N_INPUTS = 10
#: the inputs ``user_model`` adds: belief now, belief on arrival, ``b_H``, ``lambda``
N_MODEL_INPUTS = 4
#: the inputs the ``belief`` network adds, from the discount: ``gamma``, the flight's discount
#: ``gamma ** n`` and the travel-discounted index ``(1 - gamma) gamma ** n T^n(b) / (1 - gamma q)``
N_DISCOUNT_INPUTS = 3
#: the inputs ``index_scores`` adds: the myopic and the Whittle score of each target
N_INDEX_INPUTS = 2
#: memory channels after the GRU state: seen, u, k
MEMORY = 3

#: ``network`` values (``auto``: :func:`cw_marl.learners.dqn.auto_network` picks gru or belief for the world)
NETWORKS = ("auto", "gru", "mlp", "per_user", "belief")
#: the networks built on :class:`PerUserQ` (``belief``: without its cell, with the user model)
PER_USER = ("per_user", "belief")
#: the networks whose input size depends on N (one checkpoint serves one N and one obs_mode)
SIZED_BY_N = ("gru", "mlp")


class PerUserQ(nn.Module):
    """Shared-weight per-user GRU cells and a pooled Q head (the module docstring).

    ``forward(features, action_mask, recurrent_state, is_init)`` takes one step (``features [B, D]``,
    ``action_mask [B, N]``, ``recurrent_state [B, N, H + 3]``, ``is_init [B, 1]``) or a sequence
    (``[S, L, D]``, ``[S, L, N]``, ``[S, L, N, H + 3]``, ``[S, L, 1]``; it starts from the first step's
    stored state and resets to zero where ``is_init``), like ``GRUModule`` in recurrent mode. It returns
    the Q-values ``[..., N]`` of the legal targets (0 where ``action_mask`` is false: not scored, :meth:`score`)
    and the next recurrent state ``[..., N, H + 3]``.
    """

    def __init__(self, n_users: int, obs_mode: str, travel: np.ndarray, encoder: int, hidden: int, head: int,
                 previous_position: bool = True, activity: tuple[np.ndarray, np.ndarray] | None = None,
                 cell: bool = True, gamma: float | None = None, value_scale: float = 1.0,
                 dueling: bool = False, advantage_scale: float = 1.0, route_value: bool = False,
                 index_scores: bool = False, value_here: bool = False, route_prior: bool = False):
        super().__init__()
        travel = np.asarray(travel)
        if travel.shape != (n_users, n_users):
            raise ConfigError(f"travel must be [{n_users}, {n_users}] for N = {n_users}, got {travel.shape}")
        if not cell and activity is None:
            raise ConfigError("a per-user network without its cell needs the users' p and q (activity): the "
                              "belief is then what the cell would have to learn")
        self.user_model = activity is not None
        if self.user_model:  # the users' p and q (``user_model``): the world, like travel, not a weight
            p, q = (np.asarray(a, dtype=np.float64).reshape(-1) for a in activity)
            if p.shape != (n_users,) or q.shape != (n_users,):
                raise ConfigError(f"activity must hold p and q of {n_users} users, got {p.shape} and {q.shape}")
            lam = correlation(p, q)
            self.register_buffer("lam", torch.tensor(lam, dtype=torch.float32), persistent=False)
            self.register_buffer("b_h", torch.tensor(stationary_belief(p, q), dtype=torch.float32),
                                 persistent=False)
        # the belief network reads the discount too (it has no cell to learn what a flight costs)
        self.gamma = None if cell else gamma
        if not cell and not (isinstance(gamma, float) and 0.0 < gamma < 1.0):
            raise ConfigError(f"gamma: the belief network needs the discount in (0, 1), got {gamma!r}")
        # route_value: each target's best head-for-best value among the users a shortest route through it
        # reaches (_route_values): on a sparse graph a neighbour's own inputs say nothing of the users beyond it
        self.route_value = bool(route_value)
        if self.route_value and self.gamma is None:
            raise ConfigError("route_value needs the belief network (it reads the discount)")
        # route_prior: Q_i = value_scale * route value_i + what the layers compute, their last layers zero at
        # the start. The route value is the head-for-best rule's value of committing to the best user a route
        # through i reaches (a lower bound on Q* there, the value of one policy), so the network starts as
        # that rule and learns what not committing is worth, not the whole value of every world
        self.route_prior = bool(route_prior)
        if self.route_prior and not self.route_value:
            raise ConfigError("route_prior needs route_value (the prior is that input)")
        self.index_scores = bool(index_scores)
        if self.index_scores and self.gamma is None:
            raise ConfigError("index_scores needs the belief network (it reads the discount)")
        n_inputs = (N_INPUTS + (N_MODEL_INPUTS if self.user_model else 0)
                    + (N_DISCOUNT_INPUTS if self.gamma is not None else 0) + (1 if self.route_value else 0)
                    + (N_INDEX_INPUTS if self.index_scores else 0))
        # where the route value sits among the per-user inputs (_memory_inputs' order)
        self.route_input = N_INPUTS + N_MODEL_INPUTS + N_DISCOUNT_INPUTS if self.route_value else None
        self.n_users = n_users
        # what the head's output is multiplied by: 1, or R / (1 - gamma) for a network whose head learns
        # values in units of the largest return (DQNConfig.value_unit: one output scale for every gamma)
        self.value_scale = float(value_scale)
        # dueling: Q_i = value_scale * v(pooled) + advantage_scale * (a_i - mean of the legal a), the state's
        # value on the scale of a return and each target's advantage on the scale of one reward. Between
        # two targets Q differs by O(R) while Q itself is O(R / (1 - gamma)): on one output, at gamma 0.99
        # the gap that decides between staying and leaving is 1% of the output's range, below the head's
        # error (docs/dqn.md, "The universal network")
        self.dueling = bool(dueling)
        # value_here: the state's value also reads the embedding of the user under the UAV. What it collects
        # next is most of a state's value, and in the pooled mean and max over N users that one user is
        # 1 / N of the mean: at an idle sticky user (p 0.02, q 0.98) the value stayed that of its b_H
        self.value_here = bool(value_here)
        if self.value_here and not self.dueling:
            raise ConfigError("value_here needs dueling = true (it is an input of the state's value)")
        self.advantage_scale = float(advantage_scale)
        self.layout = ObservationLayout(n_users, obs_mode)
        self.n_max = max(1, int(travel.max()))  # features() divides the previous decision's slots by it
        self.previous_position = previous_position
        self.has_cell = bool(cell)
        self.hidden = hidden if self.has_cell else 0
        self.state_shape = (n_users, self.hidden + MEMORY)
        # [N, N] travel slots of each edge, 0 where there is none: the world, not a weight
        self.register_buffer("travel", torch.tensor(np.array(travel, dtype=np.float32)), persistent=False)
        if self.user_model:  # lambda_j ** travel(z, j): the belief on arrival, eqs. (2)-(3), by a row look-up
            self._register_powers("lam_travel", lam[None, :], travel)
            if self.gamma is not None:  # gamma ** travel(z, j): the flight's discount
                self._register_powers("g_travel", np.float64(self.gamma), travel)
        if self.route_value:  # shortest slots and first hops between users: the world, not weights
            from cw_marl.policies.baselines import next_hops

            dist, hop = next_hops(travel)
            self.register_buffer("hop", torch.tensor(hop, dtype=torch.int64), persistent=False)
            self._register_powers("lam_dist", lam[None, :], dist)
            self._register_powers("g_dist", np.float64(self.gamma), dist)
        if self.index_scores:  # the Whittle rule's own tables, flat: row (j, u) holds W(u, 0..K)
            from cw_marl.policies.index import whittle_tables

            table = whittle_tables(p, q, self.gamma)
            self.register_buffer("whittle", torch.tensor(table.reshape(-1), dtype=torch.float32), persistent=False)
            self.whittle_k = table.shape[2] - 1
        self.encoder = nn.Sequential(nn.Linear(n_inputs, encoder), nn.ReLU())
        width = hidden if self.has_cell else encoder     # what each user's embedding holds
        if self.has_cell:
            self.cell = nn.GRUCell(encoder, hidden)
        else:  # ``belief`` network: one more layer in place of the cell
            self.embed = nn.Sequential(nn.Linear(encoder, encoder), nn.ReLU())
        self.head = MLP(in_features=3 * width + n_inputs, out_features=1, num_cells=[head],
                        activation_class=nn.ReLU)
        if self.dueling:  # the state's value, from the pooled summary of all users
            self.value = MLP(in_features=(3 if self.value_here else 2) * width, out_features=1, num_cells=[head],
                             activation_class=nn.ReLU)
        if self.route_prior:  # the layers' part starts at 0: the network starts as the head-for-best rule
            for mlp in (self.head, self.value) if self.dueling else (self.head,):
                nn.init.zeros_(mlp[-1].weight)
                nn.init.zeros_(mlp[-1].bias)

    def _register_powers(self, name: str, base: np.ndarray, slots: np.ndarray) -> None:
        """A non-persistent ``[N, N]`` buffer ``base ** slots`` (float64, then float32): the powers of ``lambda``
        and ``gamma`` over the world's travel and route slots, looked up by the current position's row each
        decision instead of an element-wise ``pow`` over every copy (the world, not a weight)."""
        table = np.power(base, np.asarray(slots, dtype=np.float64))
        self.register_buffer(name, torch.tensor(table, dtype=torch.float32), persistent=False)

    # ---------------------------------------------------------------------------------------- inputs
    def _memory_inputs(self, feats: torch.Tensor, mask: torch.Tensor, memory: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor]:
        """One decision: ``feats [B, D]``, ``mask [B, N]``, ``memory [B, N, 3]`` (seen, u, k before it) ->
        per-user inputs, feature-major ``[F, B, N]`` (``F = N_INPUTS (+ N_MODEL_INPUTS, + N_DISCOUNT_INPUTS,
        + 1)``), and the memory after this observation. Feature-major, each input is one contiguous slab, so
        stacking them is a block copy (stacked last, every element is a strided write: the largest cost of a
        decision at N = 128), and the encoder reads them as a transposed matrix."""
        lay = self.layout
        N = self.n_users
        pos = feats[:, lay.position]                                   # [B, N] one-hot current position
        covered = feats[:, lay.covered_active]                         # [B] the current user active now
        elapsed = torch.round(feats[:, lay.size] * self.n_max)         # [B] slots the previous decision took
        if self.previous_position:
            previous = feats[:, lay.size + 1:lay.size + 1 + N]         # [B, N] previous decision's user
        else:
            previous = torch.zeros_like(pos)
        seen, u, k = memory.unbind(-1)
        k = (k + elapsed[:, None]) * seen                              # slots since seen (0: never seen)
        here = pos > 0.5
        seen = torch.where(here, 1.0, seen)
        u = torch.where(here, covered[:, None], u)
        k = torch.where(here, 0.0, k)
        z = pos.argmax(dim=-1)                                         # [B] the current position
        slots_to = self.travel[z]                                      # [B, N] from the current position
        travel = slots_to / TRAVEL_SCALE
        inputs = [
            pos,
            pos * covered[:, None],
            seen,
            u,
            (k / K_SCALE).clamp(max=1.0),
            torch.log1p(k) / math.log1p(K_LOG),
            travel,
            mask.float(),
            previous,
            (elapsed / TRAVEL_SCALE)[:, None].expand(-1, N),
        ]
        if self.user_model:
            belief = torch.where(seen > 0.5, self._forward_belief(u, k), self.b_h)   # eqs. (2)-(3), (5)
            arrival = self.lam_travel[z] * (belief - self.b_h) + self.b_h            # T^travel(belief)
            inputs += [belief, arrival, self.b_h.expand_as(belief), self.lam.expand_as(belief)]
            if self.gamma is not None:  # what a slot of the target is worth on arrival, in units of R / (1 - gamma)
                g = self.gamma
                flight = self.g_travel[z]                                      # gamma ** travel
                q = self.lam + self.b_h * (1.0 - self.lam)                   # q = p + lambda, p = b_H (1 - lambda)
                inputs += [torch.full_like(belief, g), flight, (1.0 - g) * flight * arrival / (1.0 - g * q)]
                if self.route_value:
                    inputs.append(self._route_values(z, belief, g))
                if self.index_scores:
                    inputs += self._index_scores(here, covered, seen, u, k, slots_to, belief, arrival, flight, g)
        return torch.stack(inputs), torch.stack([seen, u, k], dim=-1)

    def _index_scores(self, here, covered, seen, u, k, slots_to, belief, arrival, flight, g
                      ) -> list[torch.Tensor]:
        """``[B, N]`` each: the myopic score ``gamma^d T^d(b)`` and the Whittle score ``gamma^d W(u, k + d)``
        of every target (:class:`cw_marl.policies.index.Myopic` and ``Whittle``'s ``scores``), ``d`` the
        slots to its first collectable slot: the travel, and for the current user 0 if it is active, else 1."""
        active = covered[:, None] > 0.5
        stay_discount = torch.where(active, 1.0, g)                     # gamma^d at the current user
        flight_d = torch.where(here, stay_discount, flight)
        forward_one = self.lam * (belief - self.b_h) + self.b_h         # T^1(b): an idle current user's next slot
        myopic = flight_d * torch.where(here, torch.where(active, belief, forward_one), arrival)
        d = torch.where(here, torch.where(active, 0.0, 1.0), slots_to)
        col = torch.where(seen > 0.5, (k + d).clamp(max=self.whittle_k), float(self.whittle_k)).long()
        row = torch.arange(self.n_users, device=u.device) * 2 + torch.where(seen > 0.5, u, 0.0).long()
        whittle = flight_d * self.whittle.take(row * (self.whittle_k + 1) + col)
        return [myopic, whittle]

    def score(self, h: torch.Tensor, pooled: torch.Tensor, x: torch.Tensor, legal: torch.Tensor) -> torch.Tensor:
        """``head([h_i, pooled, x_i])`` for every legal target ``i`` (``legal [S, L, N]``), 0 elsewhere:
        ``h [S, L, N, W]``, ``pooled [S, L, 2W]``, ``x [S, L, N, F]`` -> ``[S, L, N]``. No caller reads an
        illegal target's value (greedy and bootstrap choices are masked, a TD loss reads the action taken),
        and on a line or ring 3 of 128 targets are legal, so the head runs on those rows alone.

        Where most targets are legal (complete graphs) every row is scored, the head's first layer applied to
        its three parts apart, the pooled part once per copy and step instead of once per user (the same
        weights and the same sum, without the ``[S, L, N, 3W + F]`` concatenation, which was the largest tensor
        of an update at N = 128), each part accumulated into one buffer by a fused multiply-add."""
        first = self.head[0]
        rest = list(self.head)[1:]
        *lead, N, W = h.shape
        F, out = x.shape[-1], first.out_features
        legal = legal.bool()
        k = int(legal.sum())
        if 2 * k < legal.numel():
            rows = torch.cat([h[legal], pooled.unsqueeze(-2).expand(*lead, N, 2 * W)[legal], x[legal]], dim=-1)
            z = first(rows)
            for layer in rest:
                z = layer(z)
            return torch.zeros(legal.shape, dtype=z.dtype).masked_scatter(legal, z.squeeze(-1))
        M = math.prod(lead)
        w_h, w_pool, w_x = first.weight.split([W, 2 * W, F], dim=1)
        z = torch.addmm(first.bias, pooled.reshape(M, 2 * W), w_pool.T)                 # [M, head]
        z = torch.baddbmm(z.unsqueeze(1).expand(M, N, out), h.reshape(M, N, W), w_h.T.expand(M, W, out))
        z = torch.addmm(z.reshape(M * N, out), x.reshape(M * N, F), w_x.T).reshape(*lead, N, out)
        for layer in rest:
            z = layer(z)
        return z.squeeze(-1).masked_fill(~legal, 0.0)

    def share_layers(self, other: PerUserQ) -> None:
        """Use ``other``'s layers (the same parameter objects, not copies): this network then computes
        ``other``'s function on its own world (travel, users, discount), and a gradient through either
        trains both. The universal learner runs one such view per world it trains on."""
        if self.has_cell != other.has_cell:
            raise ConfigError("share_layers: both networks must be of the same kind (with or without the cell)")
        if (self.dueling, self.route_value, self.index_scores, self.value_here, self.route_prior) != (
                other.dueling, other.route_value, other.index_scores, other.value_here, other.route_prior):
            raise ConfigError("share_layers: both networks must have the same head and inputs (dueling, "
                              "route_value, index_scores, value_here, route_prior)")
        for name in ("encoder", "head") + (("cell",) if self.has_cell else ("embed",)) + (
                ("value",) if self.dueling else ()):
            setattr(self, name, getattr(other, name))

    def _route_values(self, z: torch.Tensor, belief: torch.Tensor, g: float) -> torch.Tensor:
        """``[B, N]``: for each target ``i``, the largest over users ``j`` whose shortest route from the position
        ``z`` starts with ``i`` of the value of flying to ``j`` and staying for ever, in units of ``R / (1 -
        gamma)``: ``gamma^d (b_H + (1 - gamma) (T^d(b_j) - b_H) / (1 - gamma lambda))``, ``d = dist(z, j)``
        (the head-for-best baseline's score, :class:`cw_marl.policies.baselines.HeadForBest`); 0 for a target
        that starts no shortest route."""
        ahead = self.lam_dist[z] * (belief - self.b_h) + self.b_h      # [B, N] T^d(b_j), d = dist(z, j)
        value = self.g_dist[z] * (self.b_h + (1.0 - g) * (ahead - self.b_h) / (1.0 - g * self.lam))
        return torch.zeros_like(value).scatter_reduce(1, self.hop[z], value, "amax", include_self=False)

    def _forward_belief(self, b: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """``T^k(b) = lambda^k (b - b_H) + b_H`` (eqs. 2-3) per user, ``k >= 0`` slots (``0 < lambda < 1``:
        the model has ``q > p``): :func:`cw_marl.model.activity.forward` on tensors, inside the network."""
        return self.lam.pow(k) * (b - self.b_h) + self.b_h

    # --------------------------------------------------------------------------------------- forward
    def forward(self, features: torch.Tensor, action_mask: torch.Tensor, recurrent_state: torch.Tensor,
                is_init: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        single = features.dim() == 2
        if single:
            features, action_mask = features[:, None], action_mask[:, None]
            recurrent_state, is_init = recurrent_state[:, None], is_init[:, None]
        S, L = features.shape[:2]
        N, H = self.n_users, self.hidden
        reset = is_init.reshape(S, L).bool()
        state = recurrent_state[:, 0]
        h, memory = state[..., :H], state[..., H:]
        xs, mems = [], []
        for t in range(L):  # the exact memory (seen, u, k): cheap, element-wise
            memory = torch.where(reset[:, t, None, None], 0.0, memory)
            x, memory = self._memory_inputs(features[:, t], action_mask[:, t], memory)
            xs.append(x)
            mems.append(memory)
        x_major = xs[0].unsqueeze(2) if L == 1 else torch.stack(xs, dim=2)  # [F, S, L, N], no copy for one step
        F = x_major.shape[0]
        x = x_major.permute(1, 2, 3, 0)                                # [S, L, N, F], a view
        first = self.encoder[0]                                        # Linear then ReLU, all steps at once
        embed = torch.relu(torch.addmm(first.bias, x_major.reshape(F, -1).T, first.weight.T)).reshape(S, L, N, -1)
        if self.has_cell:
            hs = []
            for t in range(L):  # the cells: one GRUCell over every (copy, user)
                h = torch.where(reset[:, t, None, None], 0.0, h)
                h = self.cell(embed[:, t].reshape(S * N, -1), h.reshape(S * N, H)).reshape(S, N, H)
                hs.append(h)
            h_all = torch.stack(hs, dim=1)                             # [S, L, N, H]
        else:  # the belief (an input) is the user's sufficient statistic: no recurrence to learn
            h_all = self.embed(embed)                                  # [S, L, N, E]
        # (max().values: half the time of amax() over a strided dimension, the same maximum)
        pooled = torch.cat([h_all.mean(dim=2), h_all.max(dim=2).values], dim=-1)  # [S, L, 2H]
        if self.dueling:
            a = self.score(h_all, pooled, x, action_mask)              # [S, L, N] advantages, reward units
            legal = action_mask.float()
            a_mean = (a * legal).sum(-1, keepdim=True) / legal.sum(-1, keepdim=True).clamp(min=1.0)
            summary = pooled
            if self.value_here:  # [S, L, W]: the embedding of the current position's user
                z = features[..., self.layout.position].argmax(dim=-1)
                here = h_all.gather(2, z[..., None, None].expand(S, L, 1, h_all.shape[-1])).squeeze(2)
                summary = torch.cat([pooled, here], dim=-1)
            q = (self.value(summary) * self.value_scale + (a - a_mean) * self.advantage_scale).masked_fill(
                ~action_mask.bool(), 0.0)
        else:
            q = self.score(h_all, pooled, x, action_mask) * self.value_scale  # [S, L, N]
        if self.route_prior:  # the route value (units of R / (1 - gamma)) under what the layers learn
            q = q + (x[..., self.route_input] * self.value_scale).masked_fill(~action_mask.bool(), 0.0)
        mems = mems[0].unsqueeze(1) if L == 1 else torch.stack(mems, dim=1)
        next_state = torch.cat([h_all, mems], dim=-1) if self.has_cell else mems
        if single:
            return q[:, 0], next_state[:, 0]
        return q, next_state


#: the options a run may add to an ``--init`` checkpoint without them (:func:`with_new_inputs`)
ADDED_INPUTS = ("index_scores", "value_here")


def with_new_inputs(state: dict, target: dict, added: set[str]) -> dict:
    """``state`` (weights of a belief network without the options ``added``, some of :data:`ADDED_INPUTS`) for
    ``target``'s network with them: each weight matrix that reads the new inputs gets exactly their zero
    columns at its end, where they go. The index scores are the last per-user inputs, so
    :data:`N_INDEX_INPUTS` columns at the end of the encoder's and of the head's first layer (whose last
    block the inputs are); the current user's embedding is the last block of the value's input, one
    embedding width of columns. The network then computes the same values as before, and training starts
    from there (``--init`` into a run that adds them). Every other tensor is kept as it is, so any other
    difference (another width, ``route_value``) is left for the strict load to refuse."""
    grow = {}
    if "index_scores" in added:
        grow.update({"encoder.0.weight": N_INDEX_INPUTS, "head.0.weight": N_INDEX_INPUTS})
    out = dict(state)
    for name, want in target.items():
        have = state.get(name)
        if have is None or have.dim() != 2:
            continue
        extra = next((n for suffix, n in grow.items() if name.endswith(suffix)), 0)
        if "value_here" in added and name.endswith("value.0.weight"):
            extra = have.shape[1] // 2  # the pooled mean and max were two embeddings wide
        if extra and tuple(want.shape) == (have.shape[0], have.shape[1] + extra):
            out[name] = torch.cat([have, have.new_zeros(have.shape[0], extra)], dim=1)
    return out


def n_parameters(module: nn.Module) -> int:
    """Distinct parameters of ``module`` (shared ones once)."""
    return sum(p.numel() for p in module.parameters())


def check_world_override(path: object, network: str, trained_world, world) -> None:
    """Refuse (one-line :class:`ConfigError`) to run a checkpoint of ``trained_world`` on ``world`` where its
    network cannot: the ``gru`` and ``mlp`` networks' input size depends on ``N`` and the observation mode;
    ``per_user`` runs on any world with one UAV."""
    if world.n_uavs != 1:
        raise ConfigError(f"n_uavs must be 1 to run {path} (the DQN drives one UAV), got {world.n_uavs}")
    if network in SIZED_BY_N and (world.n_users != trained_world.n_users or world.obs_mode != trained_world.obs_mode):
        raise ConfigError(
            f"{path}: its {network!r} network's input size depends on N (trained on N = {trained_world.n_users}, "
            f"obs_mode {trained_world.obs_mode!r}), so it cannot run on N = {world.n_users}, obs_mode "
            f"{world.obs_mode!r}; a checkpoint trained with --network per_user runs on any N")
