"""PettingZoo ``ParallelEnv`` adapter over the batched core (one copy).

Agents ``uav_0 .. uav_{M-1}`` learn; with ``passive_users=True`` (the default) ``user_0 .. user_{N-1}`` are
listed too, as passive agents (action space ``Discrete(1)``; they observe their own state; their reward is
the service they received in the slot). ``passive_users=False`` lists only the UAVs, so every agent has the
same spaces (what SuperSuit's ``pettingzoo_env_to_vec_env_v1`` needs).

Two action views of one UAV (the core always receives target users):

- ``"neighbour"`` (the default since ``chase_or_wait_v1``): ``Discrete(1 + max_degree)``; ``0`` = stay,
  ``i`` = fly to the ``i``-th neighbour in increasing order (the solver's action numbering,
  :attr:`Topology.action_targets`); an index past the UAV's degree (padding) means stay, and in flight any
  index means continue. Every action is legal, so libraries that ignore masks work. The observation's
  ``action_mask`` (``int8[1 + max_degree]``) marks the *distinct* actions: stay and the real neighbours
  while hovering, only ``0`` in flight.
- ``"target"`` (``chase_or_wait_v0``'s only view): ``Discrete(N)``, the user to head for;
  ``action_mask`` (``int8[N]``) marks the legal targets (stay or a neighbour; in flight only the target) and
  stepping any other action is an error. The repository's own policies (``load_policy(...).act``, the
  policy service) emit targets; ``load_policy(...).env_config`` names ``action_space="target"``.

A battery world (``battery_slots``; docs/model.md, "A battery and a charging base") adds one action, the
last of either view (``N`` in the target view, ``1 + max_degree`` in the neighbour view): land at the base
and recharge. Its mask keeps only the actions after which the base stays in reach, and stepping one that
would strand the UAV is an error in both views (the neighbour view's "every index is legal" cannot hold
there); in flight or while charging any neighbour index continues. A finite mission (``horizon``) ends
the episode by termination at slot ``horizon``; both add their entries to the end of the observation
(:class:`~cw_marl.core.ObservationLayout`).

Version history (``metadata["name"]``):

- ``chase_or_wait_v0``: target actions only, users always listed as passive agents.
- ``chase_or_wait_v1``: ``action_space="neighbour"`` is the default (``"target"`` gives v0's view);
  ``passive_users`` option (``True`` keeps v0's agent list); picklable (``EzPickle``, for subprocess vector
  envs); ``metadata["render_fps"]``; spaces cached per instance; ``render_mode="rgb_array"`` (frames for
  ``RecordVideo``), and ``"human"`` prints and returns ``None`` as the render API asks; the world keywords
  ``edges``, ``graph_seed`` and ``grid`` of ``make_world``; ``travel_slots`` defaults to the topology's own;
  the mission keywords ``horizon``, ``battery_slots``, ``base`` and ``recharge_slots`` (worlds without them
  are unchanged).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle, seeding
from pettingzoo import ParallelEnv

from cw_marl.core import BatchedCore, observation_bounds
from cw_marl.model.config import WorldConfig, make_world
from cw_marl.model.topology import Topology

ACTION_SPACES = ("neighbour", "target")
DEFAULT_ACTION_SPACE = "neighbour"
_LOCAL_TABLE_ENTRIES = 1 << 21  # most float32 entries (8 MiB) of the per-state "local" observation table


class MaskedDiscrete(spaces.Discrete):
    """``Discrete(N)`` whose ``sample()`` without a mask draws among the currently legal actions.

    ``sample(mask)`` behaves as in gymnasium. Without a mask it uses the env's current action mask, so code
    that samples blindly (``parallel_seed_test`` does) never produces an illegal action; stepping an illegal
    action is still an error.
    """

    def __init__(self, n: int, current_mask, seed: int | None = None):
        super().__init__(n, seed=seed)
        self._current_mask = current_mask

    def sample(self, mask: np.ndarray | None = None, probability: np.ndarray | None = None) -> np.int64:
        if mask is None and probability is None:
            mask = self._current_mask()
        return super().sample(mask=mask, probability=probability)


class _LiveMask:
    """``callable() -> int8 mask`` of UAV ``m``, read from a holder the env updates in place (no reference
    to the env itself, so an unpickled env's spaces still follow that env)."""

    def __init__(self, holder: list, m: int):
        self.holder = holder
        self.m = m

    def __call__(self) -> np.ndarray:
        return self.holder[0][self.m]


class NeighbourView:
    """The ``"neighbour"`` action view of a topology: index -> target user and the distinct-action mask.

    Built on :attr:`Topology.action_targets` (``[N, 1 + max_degree]``, 0 = stay, padding = stay), the same
    numbering the exact solver's policy tables use. All methods are vectorised over leading dimensions.
    """

    def __init__(self, topology: Topology):
        targets = topology.action_targets
        N, A = targets.shape
        self.n_actions = A
        self.targets = targets
        hover = (targets != np.arange(N)[:, None]).astype(np.int8)
        hover[:, 0] = 1
        flight = np.zeros(A, dtype=np.int8)
        flight[0] = 1
        # row 2 z + f: the mask of a UAV at (or flying to) z, f = in flight
        self._mask_rows = np.ascontiguousarray(np.stack([hover, np.broadcast_to(flight, hover.shape)], axis=1)
                                               .reshape(2 * N, A))

    def mask_rows(self) -> np.ndarray:
        """``[2 N, 1 + max_degree]`` int8: row ``2 z + f`` is the mask of a UAV at (or flying to) ``z``,
        ``f`` = in flight."""
        return self._mask_rows.copy()

    def mask(self, position: np.ndarray, remaining: np.ndarray) -> np.ndarray:
        """``[..., 1 + max_degree]`` int8: the distinct actions (stay, real neighbours; in flight only 0)."""
        return self._mask_rows.take(2 * np.asarray(position) + (np.asarray(remaining) > 0), axis=0)

    def to_target(self, position: np.ndarray, remaining: np.ndarray, action: np.ndarray) -> np.ndarray:
        """Target users of action indices (in flight: the flight's target whatever the index)."""
        position = np.asarray(position)
        return np.where(np.asarray(remaining) > 0, position, self.targets[position, np.asarray(action)])


class ChaseOrWaitEnv(ParallelEnv, EzPickle):
    """The chase-or-wait world as a PettingZoo parallel environment.

    Keywords (all with defaults) are those of :func:`cw_marl.model.make_world`: ``topology`` (``"two_user"``,
    ``"line"``, ``"ring"``, ``"graph"`` with ``edges``, ``"grid"`` with ``grid``, ``"geometric"`` with
    ``graph_seed``, ``"complete"``, or a :class:`~cw_marl.model.Topology`), ``n_users``, ``travel_slots``, ``p``,
    ``q`` (float or per-user sequence), ``reward``, ``n_uavs``, ``obs_mode`` (``"local"`` or ``"memory"``),
    ``max_slots``, ``share_observations`` (one team memory for a fleet), ``horizon``, ``battery_slots``,
    ``base``, ``recharge_slots`` (a finite mission and a battery), plus ``action_space``
    (``"neighbour"``, the default, or ``"target"``; see the module docstring), ``passive_users`` (list the
    users as passive agents, default True) and ``render_mode``: ``"ansi"`` (``render()`` returns a text line),
    ``"human"`` (every slot prints it) or ``"rgb_array"`` (``render()`` returns a ``uint8[368, 640, 3]``
    frame: the graph with each user active or idle, every UAV and its flight, the beliefs as bars, the
    slot, the reward and the return so far; :mod:`cw_marl.viz.frames`).

    A UAV's observation is ``{"observation": float32 Box, "action_mask": int8 Box}``. Episodes end by
    truncation at ``max_slots``, or by termination at ``horizon`` where that comes first.

    What ``reset``/``step`` return is never changed by later steps: every dict is new each call, the UAVs'
    arrays are new each slot (writable), and the passive users' observations are two shared read-only
    arrays (``[0.]`` and ``[1.]``).
    """

    metadata = {"name": "chase_or_wait_v1", "render_modes": ["ansi", "human", "rgb_array"], "render_fps": 10,
                "is_parallelizable": True}

    def __init__(self, topology: str | Topology | dict = "ring", n_users: int | None = None,
                 travel_slots: int | Sequence[int] | None = None, p: float | Sequence[float] = 0.2,
                 q: float | Sequence[float] = 0.8, reward: float = 1.0, n_uavs: int = 1,
                 obs_mode: str = "local", max_slots: int = 200, action_space: str = DEFAULT_ACTION_SPACE,
                 passive_users: bool = True, render_mode: str | None = None, share_observations: bool = False,
                 edges=None, graph_seed: int | None = None, grid: str | Sequence[int] | None = None,
                 horizon: int | None = None, battery_slots: int | None = None, base: int | None = None,
                 recharge_slots: int | None = None):
        EzPickle.__init__(self, topology=topology, n_users=n_users, travel_slots=travel_slots, p=p, q=q,
                          reward=reward, n_uavs=n_uavs, obs_mode=obs_mode, max_slots=max_slots,
                          action_space=action_space, passive_users=passive_users, render_mode=render_mode,
                          share_observations=share_observations, edges=edges, graph_seed=graph_seed, grid=grid,
                          horizon=horizon, battery_slots=battery_slots, base=base, recharge_slots=recharge_slots)
        self.world: WorldConfig = make_world(topology, n_users, travel_slots, p, q, reward, n_uavs,
                                             obs_mode, max_slots, share_observations, edges=edges,
                                             graph_seed=graph_seed, grid=grid, horizon=horizon,
                                             battery_slots=battery_slots, base=base, recharge_slots=recharge_slots)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None, 'ansi', 'human' or 'rgb_array', got {render_mode!r}")
        if action_space not in ACTION_SPACES:
            raise ValueError(f"action_space must be 'neighbour' or 'target', got {action_space!r}")
        if not isinstance(passive_users, (bool, np.bool_)):
            raise ValueError(f"passive_users must be True or False, got {passive_users!r}")
        self.render_mode = render_mode
        self._drawer = None  # the rgb_array frame drawer, made on the first frame
        self._last_reward = 0.0  # the team's reward of the last slot and the return so far (for render)
        self._return = 0.0
        self.action_view = action_space
        self.passive_users = bool(passive_users)
        N, M = self.world.n_users, self.world.n_uavs
        self.uav_agents = [f"uav_{m}" for m in range(M)]
        self.user_agents = [f"user_{j}" for j in range(N)]
        self.possible_agents = self.uav_agents + (self.user_agents if self.passive_users else [])
        self._uav_set = frozenset(self.uav_agents)
        self._user_set = frozenset(self.user_agents) if self.passive_users else frozenset()
        self.agents: list[str] = []
        self.np_random, _ = seeding.np_random(None)
        self._core = BatchedCore(self.world, 1, self.np_random)
        self._neighbour = NeighbourView(self.world.topology)
        self._targets = self.world.topology.action_targets.tolist()
        self._action_row = self._core.action_buffer[0]
        self._uav_index = tuple(enumerate(self.uav_agents))
        self._n_uav_agents = M
        self._neighbour_view = action_space == "neighbour"
        self._slot = 0
        self._where: tuple[list, list] = ([], [])
        self._service = np.zeros(N, dtype=np.float32)
        # A passive user observes its own state, 0 or 1: two read-only arrays, shared by every user and slot
        # (nobody can change what was handed out, so sharing is safe), and the users' entries of the
        # observation dict cached by the users' joint state (bounded).
        zero, one = np.zeros(1, dtype=np.float32), np.ones(1, dtype=np.float32)
        zero.setflags(write=False)
        one.setflags(write=False)
        self._state_obs = (zero, one)
        self._users_obs: dict[bytes, dict] = {}
        # The mask of a UAV depends only on (user z, in flight f): one row per (z, f), copied out every slot
        # (no mask computation per slot). Target view: rows from the core's own mask rule; neighbour view:
        # from the action-index table.
        table = self._neighbour.mask_rows() if action_space == "neighbour" else _target_mask_rows(self.world)
        table.setflags(write=False)
        self._mask_rows = list(table)
        self._live = [()]  # the UAVs' current mask rows, replaced every slot (observations keep theirs)
        # A "local" observation depends only on (user z, slots to arrival r, covered user active c): one
        # read-only row per (z, r, c), from the core's own observation kernel, paired with its mask row and
        # copied out every slot (no kernel call per slot). "memory" observations (or a table too large for
        # long edges) call the kernel every slot.
        self._span = int(self.world.topology.travel.max()) + 1  # r in 0 .. max travel
        self._states: list[tuple[np.ndarray, np.ndarray]] | None = None
        # a finite mission or a battery: observations and masks also depend on the clock and the battery, so
        # they come from the core every slot
        self._mission = self.world.horizon is not None or self.world.has_battery
        self._battery = self.world.has_battery
        self._horizon = self.world.horizon or 0
        self._land = self._neighbour.n_actions if action_space == "neighbour" else N  # the landing action
        if (not self._mission and self.world.obs_mode == "local"
                and 2 * N * self._span * (N + 3) <= _LOCAL_TABLE_ENTRIES):
            obs_rows = _local_observation_rows(self.world, self._span)
            obs_rows.setflags(write=False)
            self._states = [(obs_rows[i], self._mask_rows[2 * (i // (2 * self._span)) + (i // 2 % self._span > 0)])
                            for i in range(len(obs_rows))]
        A = (self._neighbour.n_actions if action_space == "neighbour" else N) + int(self._battery)
        self.n_actions = A
        low, high = observation_bounds(self.world, self.world.obs_mode)
        uav_obs = spaces.Dict({"observation": spaces.Box(low, high, dtype=np.float32),
                               "action_mask": spaces.Box(0, 1, (A,), dtype=np.int8)})
        # spaces cached per instance: the same object every call (PettingZoo's seed test samples them)
        self._obs_spaces: dict[str, spaces.Space] = dict.fromkeys(self.uav_agents, uav_obs)
        if action_space == "neighbour":
            self._act_spaces: dict[str, spaces.Space] = dict.fromkeys(self.uav_agents, spaces.Discrete(A))
        else:
            self._act_spaces = {a: MaskedDiscrete(A, _LiveMask(self._live, m)) for m, a in enumerate(self.uav_agents)}
        if self.passive_users:
            self._obs_spaces.update(dict.fromkeys(self.user_agents, spaces.Box(0.0, 1.0, (1,), dtype=np.float32)))
            self._act_spaces.update(dict.fromkeys(self.user_agents, spaces.Discrete(1)))
        self._zero_rewards = dict.fromkeys(self.possible_agents, 0.0)
        self._max_slots = self.world.max_slots
        self._false = dict.fromkeys(self.possible_agents, False)
        self._true = dict.fromkeys(self.possible_agents, True)

    # ------------------------------------------------------------- spaces
    def observation_space(self, agent: str) -> spaces.Space:
        try:
            return self._obs_spaces[agent]
        except (KeyError, TypeError):
            raise ValueError(f"agent must be one of {self.possible_agents}, got {agent!r}") from None

    def action_space(self, agent: str) -> spaces.Space:
        try:
            return self._act_spaces[agent]
        except (KeyError, TypeError):
            raise ValueError(f"agent must be one of {self.possible_agents}, got {agent!r}") from None

    # ---------------------------------------------------------- episodes
    @property
    def core(self) -> BatchedCore:
        """The underlying one-copy core (read it, do not step it behind the env's back)."""
        return self._core

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.np_random, _ = seeding.np_random(seed)
            self._core.rng = self.np_random
        core = self._core
        core.reset()
        # row views of copy 0 of the core's state and slot buffers (updated in place by the core), read every slot
        self._rows = (core.position[0], core.remaining[0], core.covered[0], core.user_state[0],
                      core.last_uav_reward[0], core.last_user_service[0])
        self._charging = core.charging[0]
        self.agents = list(self.possible_agents)
        self._slot = 0
        self._last_reward = self._return = 0.0
        self._service = np.zeros(self.world.n_users, dtype=np.float32)
        obs = self._observe()
        return obs, {a: {} for a in self.agents}

    def to_target(self, agent: str, action: int) -> int:
        """The target user an action of ``agent`` means in this env's action view, now."""
        if agent not in self._uav_set:
            raise ValueError(f"agent must be a UAV ({', '.join(self.uav_agents)}), got {agent!r}")
        m = self.uav_agents.index(agent)
        c = self._core
        if self.action_view == "target":
            return int(action)
        if self._battery and (c.charging[0, m] or (c.remaining[0, m] == 0 and int(action) == self._land)):
            return self.world.n_users
        return int(self._neighbour.to_target(c.position[0, m], c.remaining[0, m], action))

    def step(self, actions: dict):
        if not self.agents:
            raise ValueError("step() called on a finished episode (all agents truncated): call reset() first")
        buf = self._action_row  # the core's own action buffer (row of copy 0): advance() reads it unconverted
        position, remaining = self._where  # as of the last observation: the state the actions answer
        for m, agent in self._uav_index:
            try:
                a = actions[agent]
            except KeyError:
                raise ValueError(self._missing_action(agent)) from None
            try:
                a = int(a)
            except (TypeError, ValueError):
                a = None
            if self._neighbour_view:
                if a is None or not 0 <= a < self.n_actions:
                    land = f", {self._land} = land at the base" if self._battery else ""
                    raise ValueError(f"action of {agent} must be an integer in [0, {self.n_actions - 1}] (0 = stay, "
                                     f"i = the i-th neighbour{land}), got {actions[agent]!r}")
                if self._battery and (self._charging[m] or (not remaining[m] and a == self._land)):
                    buf[m] = self.world.n_users
                else:
                    buf[m] = position[m] if remaining[m] else self._targets[position[m]][a]
            else:
                if a is None:
                    raise ValueError(f"action of {agent} must be an integer in [0, {self.n_actions - 1}], "
                                     f"got {actions[agent]!r}")
                buf[m] = a
        if len(actions) != self._n_uav_agents:
            self._check_extra_actions(actions)
        self._core.advance()  # illegal targets (target view) raise here, naming the UAV and its mask
        self._slot += 1
        rows = self._rows
        self._service = service = rows[5]  # the core's buffer: last_user_service copies it
        if self._n_uav_agents == 1:
            r = rows[4].item()
            if self.passive_users:
                # every user's entry starts at 0 (a cached dict); a UAV that earned a reward served the user
                # it hovered over (eq. 6), and alone it is that user's whole service
                rewards = self._zero_rewards.copy()
                rewards["uav_0"] = r
                if r:
                    rewards[self.user_agents[position[0]]] = r
            else:
                rewards = {"uav_0": r}
        elif self.passive_users:
            # as above; with several UAVs a served user's service is read from the core (served once)
            rewards = self._zero_rewards.copy()
            for m, r in enumerate(rows[4].tolist()):
                rewards[self.uav_agents[m]] = r
                if r:
                    z = position[m]
                    rewards[self.user_agents[z]] = float(service[z])
        else:
            rewards = dict(zip(self.uav_agents, rows[4].tolist(), strict=True))
        obs = self._observe()
        terminations = self._false.copy()
        if self._horizon and self._slot >= self._horizon:  # the mission is over: a true end, not a cut
            self.agents, agents = [], self.agents
            terminations = self._true.copy()
            truncations = self._false.copy()
        elif self._slot >= self._max_slots:
            self.agents, agents = [], self.agents
            truncations = self._true.copy()
        else:
            agents = self.agents
            truncations = self._false.copy()
        if self.render_mode is not None:
            self._last_reward = float(rows[4].sum())
            self._return += self._last_reward
            if self.render_mode == "human":
                print(self._text())
        # terminations: only a finite mission's end; infos: fresh dicts (callers may write to them)
        return obs, rewards, terminations, truncations, {a: {} for a in agents}

    def _missing_action(self, agent: str) -> str:
        return (f"actions has no entry for {agent}; every UAV acts every slot "
                + ("(in flight: any action continues)" if self._neighbour_view else "(in flight: its target)"))

    def _check_extra_actions(self, actions: dict) -> None:
        for agent, a in actions.items():
            if agent in self._user_set:
                if a != 0:
                    raise ValueError(f"action of passive agent {agent} must be 0 (Discrete(1)), got {a!r}")
            elif agent not in self._uav_set:
                raise ValueError(f"actions has an unknown agent {agent!r}; agents are {self.agents}")

    @property
    def last_user_service(self) -> np.ndarray:
        """``[N]`` float32: the service each user received in the last slot (its reward as a passive agent)."""
        return self._service.copy()

    def _observe(self) -> dict:
        """The observation dict of the current slot. Everything handed out is fresh or read-only: the UAVs'
        dicts and arrays are new every slot (copies of read-only table rows, or row views of a fresh kernel
        output), the users' arrays are two shared read-only ones, so a caller holding an earlier slot's dict
        never sees it change."""
        position_row, remaining_row, covered_row, user_row, _, _ = self._rows
        position = position_row.tolist()
        flying = remaining_row.tolist()
        self._where = (position, flying)
        states = self._states
        if states is not None:  # "local": one table row per (z, r, c), no kernel call
            S = self._span
            if self._n_uav_agents == 1:
                o, k = states[(position[0] * S + flying[0]) * 2 + (covered_row.item() == 1)]
                k = k.copy()
                mask = (k,)
                uav = {"observation": o.copy(), "action_mask": k}
                self._live[0] = mask
                if not self.passive_users:
                    return {"uav_0": uav}
                template = self._users_obs.get(user_row.tobytes())
                if template is not None:
                    obs = template.copy()
                    obs["uav_0"] = uav
                    return obs
                uavs = (uav,)
            else:
                pairs = [states[(z * S + r) * 2 + (c == 1)]
                         for z, r, c in zip(position, flying, covered_row.tolist(), strict=True)]
                mask = tuple(k.copy() for _, k in pairs)
                uavs = tuple({"observation": o.copy(), "action_mask": k}
                             for (o, _), k in zip(pairs, mask, strict=True))
        else:
            vec = self._core.observations()[0]  # a fresh array every slot: handing out row views is safe
            if self._mission:
                mask = self._mission_masks(position)
            else:
                rows = self._mask_rows
                mask = tuple(rows[2 * z + (f > 0)].copy() for z, f in zip(position, flying, strict=True))
            uavs = tuple({"observation": vec[m], "action_mask": mask[m]} for m in range(len(position)))
        self._live[0] = mask
        if not self.passive_users:
            return {"uav_0": uavs[0]} if len(uavs) == 1 else dict(zip(self.uav_agents, uavs, strict=True))
        # the users' entries by their joint state, cached (bounded) in dicts that start with placeholder UAV
        # keys (the agents' order): a copy and the UAVs' entries, no work per user
        key = user_row.tobytes()
        template = self._users_obs.get(key)
        if template is None:
            template = dict.fromkeys(self.uav_agents)
            template.update(zip(self.user_agents, map(self._state_obs.__getitem__, user_row.tolist()), strict=True))
            if len(self._users_obs) < 4096:
                self._users_obs[key] = template
        obs = template.copy()
        if len(uavs) == 1:
            obs["uav_0"] = uavs[0]
        else:
            obs.update(zip(self.uav_agents, uavs, strict=True))
        return obs

    def _mission_masks(self, position: list) -> tuple:
        """Each UAV's mask in this env's action view, from the core's own mask (a finite mission or a battery
        world: the mask depends on the battery). Neighbour view: index ``i`` is legal where its target is;
        in flight index 0 and while charging the landing index (any index continues both)."""
        core_mask = self._core.action_mask()[0]
        if not self._neighbour_view:
            return tuple(core_mask)
        out = []
        N = self.world.n_users
        for m, z in enumerate(position):
            k = np.zeros(self.n_actions, dtype=np.int8)
            if self._battery and self._charging[m]:
                k[self._land] = 1
            elif self._rows[1][m] > 0:
                k[0] = 1
            else:
                k[:self._land] = self._mask_rows[2 * z] & core_mask[m, self._targets[z]]
                if self._battery:
                    k[self._land] = core_mask[m, N]
            out.append(k)
        return tuple(out)

    def state(self) -> np.ndarray:
        """Global state: every user's activity, then each UAV's position and slots to arrival (and, on a
        battery world, each UAV's battery left and charging flag)."""
        c = self._core
        parts = [c.user_state[0], c.position[0], c.remaining[0]]
        if self._battery:
            parts += [c.battery[0], c.charging[0]]
        return np.concatenate(parts).astype(np.float32)

    def render(self) -> str | np.ndarray | None:
        """``"ansi"``: the slot as a text line; ``"rgb_array"``: the frame (``uint8[H, W, 3]``); ``"human"``:
        prints the text line and returns ``None``; no render mode: ``None``."""
        if self.render_mode is None:
            return None
        if self.render_mode == "rgb_array":
            if self._drawer is None:
                from cw_marl.viz.frames import FrameDrawer

                self._drawer = FrameDrawer(self.world)
            return self._drawer.draw(self._core, self._slot, self._last_reward, self._return)
        if self.render_mode == "human":
            print(self._text())
            return None
        return self._text()

    def _text(self) -> str:
        c = self._core
        users = "".join("#" if s else "." for s in c.user_state[0])
        def where(m: int) -> str:
            if c.charging[0, m]:
                return f"uav_{m} charging at {int(c.position[0, m])} ({int(c.remaining[0, m])} left)"
            if c.remaining[0, m] == 0:
                return f"uav_{m}@{int(c.position[0, m])}"
            return f"uav_{m} {int(c.origin[0, m])}->{int(c.position[0, m])} ({int(c.remaining[0, m])} left)"

        uavs = ", ".join(where(m) + (f" battery {int(c.battery[0, m])}" if self._battery else "")
                         for m in range(self.world.n_uavs))
        return f"slot {self._slot:4d}  users {users}  {uavs}  reward {self._last_reward:g}  return {self._return:g}"

    def close(self) -> None:
        if self._drawer is not None:
            self._drawer.close()
            self._drawer = None


def _local_observation_rows(world: WorldConfig, span: int) -> np.ndarray:
    """``[2 N span, N + 3]`` float32 "local" observations of one UAV by (user z, slots to arrival r < span,
    covered user active c), row ``(z span + r) 2 + c``, computed by the core's own observation kernel
    (:meth:`BatchedCore.observations`) on one copy per row."""
    N = world.n_users
    core = BatchedCore(make_world(world.topology, N, 1, world.activity.p, world.activity.q, world.reward, 1),
                       2 * N * span)
    z, r, c = np.unravel_index(np.arange(2 * N * span), (N, span, 2))
    core.position[:, 0] = core.origin[:, 0] = z
    core.remaining[:, 0] = core.edge_slots[:, 0] = r
    core.covered[:, 0] = c
    return core.observations("local")[:, 0].copy()


def _target_mask_rows(world: WorldConfig) -> np.ndarray:
    """``[2 N, N]`` int8 legal-target rows by (user z, in flight f), computed by the core's own mask rule
    (:meth:`BatchedCore.action_mask`) on one copy per row."""
    N = world.n_users
    core = BatchedCore(make_world(world.topology, N, 1, world.activity.p, world.activity.q, world.reward, 1), 2 * N)
    core.position[:, 0] = np.repeat(np.arange(N), 2)
    core.remaining[:, 0] = np.tile([0, 1], N)
    return core.action_mask()[:, 0].copy()


def parallel_env(**kwargs) -> ChaseOrWaitEnv:
    """PettingZoo-style factory: ``cw_marl.envs.pettingzoo_env.parallel_env(topology="ring", n_users=8)``."""
    return ChaseOrWaitEnv(**kwargs)
