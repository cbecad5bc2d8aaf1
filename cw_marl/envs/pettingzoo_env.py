"""PettingZoo ``ParallelEnv`` adapter over the batched core (one copy).

Agents ``uav_0 .. uav_{M-1}`` learn; ``user_0 .. user_{N-1}`` are passive (action space ``Discrete(1)``;
they observe their own state; their reward is the service they received in the slot).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from cw_marl.core import BatchedCore, observation_bounds
from cw_marl.model.config import WorldConfig, make_world
from cw_marl.model.topology import Topology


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


class ChaseOrWaitEnv(ParallelEnv):
    """The chase-or-wait world as a PettingZoo parallel environment.

    Keywords (all with defaults) are those of :func:`cw_marl.model.make_world`: ``topology`` (``"two_user"``,
    ``"line"``, ``"ring"`` or a :class:`~cw_marl.model.Topology`), ``n_users``, ``travel_slots``, ``p``,
    ``q`` (float or per-user sequence), ``reward``, ``n_uavs``, ``obs_mode`` (``"local"`` or ``"memory"``),
    ``max_slots``, ``share_observations`` (one team memory), plus ``render_mode`` (``"ansi"`` or ``"human"``).

    A UAV's action is the user to head for (``Discrete(N)``); its observation is
    ``{"observation": float32 Box, "action_mask": int8[N]}``. Episodes end by truncation at ``max_slots``.
    """

    metadata = {"name": "chase_or_wait_v0", "render_modes": ["ansi", "human"], "is_parallelizable": True}

    def __init__(self, topology: str | Topology | dict = "ring", n_users: int | None = None,
                 travel_slots: int | Sequence[int] = 2, p: float | Sequence[float] = 0.2,
                 q: float | Sequence[float] = 0.8, reward: float = 1.0, n_uavs: int = 1,
                 obs_mode: str = "local", max_slots: int = 200, render_mode: str | None = None,
                 share_observations: bool = False):
        self.world: WorldConfig = make_world(topology, n_users, travel_slots, p, q, reward, n_uavs,
                                             obs_mode, max_slots, share_observations)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None, 'ansi' or 'human', got {render_mode!r}")
        self.render_mode = render_mode
        N, M = self.world.n_users, self.world.n_uavs
        self.uav_agents = [f"uav_{m}" for m in range(M)]
        self.user_agents = [f"user_{j}" for j in range(N)]
        self.possible_agents = self.uav_agents + self.user_agents
        self._user_set = frozenset(self.user_agents)
        self.agents: list[str] = []
        self.np_random, _ = seeding.np_random(None)
        self._core = BatchedCore(self.world, 1, self.np_random)
        self._mask = self._core.action_mask()[0]
        self._slot = 0
        low, high = observation_bounds(self.world, self.world.obs_mode)
        self._uav_obs_space = spaces.Dict({"observation": spaces.Box(low, high, dtype=np.float32),
                                           "action_mask": spaces.Box(0, 1, (N,), dtype=np.int8)})
        self._uav_act_spaces = {a: MaskedDiscrete(N, functools.partial(self._uav_mask, m))
                                for m, a in enumerate(self.uav_agents)}
        self._user_obs_space = spaces.Box(0.0, 1.0, (1,), dtype=np.float32)
        self._user_act_space = spaces.Discrete(1)

    # ------------------------------------------------------------- spaces
    @functools.cache  # noqa: B019 - the same object every call, as PettingZoo requires
    def observation_space(self, agent: str) -> spaces.Space:
        self._check_agent(agent)
        return self._uav_obs_space if agent.startswith("uav_") else self._user_obs_space

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Space:
        self._check_agent(agent)
        return self._uav_act_spaces[agent] if agent.startswith("uav_") else self._user_act_space

    def _check_agent(self, agent: str) -> None:
        if agent not in self.possible_agents:
            raise ValueError(f"agent must be one of {self.possible_agents}, got {agent!r}")

    def _uav_mask(self, m: int) -> np.ndarray:
        return self._mask[m]

    # ---------------------------------------------------------- episodes
    @property
    def core(self) -> BatchedCore:
        """The underlying one-copy core (read it, do not step it behind the env's back)."""
        return self._core

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.np_random, _ = seeding.np_random(seed)
            self._core.rng = self.np_random
        self._core.reset()
        self.agents = list(self.possible_agents)
        self._slot = 0
        obs = self._observe()
        return obs, {a: {} for a in self.agents}

    def step(self, actions: dict):
        if not self.agents:
            raise ValueError("step() called on a finished episode (all agents truncated): call reset() first")
        M = self.world.n_uavs
        uav_actions = np.empty((1, M), dtype=np.int64)
        for m, agent in enumerate(self.uav_agents):
            if agent not in actions:
                raise ValueError(f"actions has no entry for {agent}; every UAV acts every slot "
                                 "(in flight: its target)")
            a = actions[agent]
            try:
                uav_actions[0, m] = int(a)
            except (TypeError, ValueError):
                raise ValueError(f"action of {agent} must be an integer in [0, {self.world.n_users - 1}], "
                                 f"got {a!r}") from None
        for agent, a in actions.items():
            if agent in self._user_set:
                if a != 0:
                    raise ValueError(f"action of passive agent {agent} must be 0 (Discrete(1)), got {a!r}")
            elif agent not in self.uav_agents:
                raise ValueError(f"actions has an unknown agent {agent!r}; agents are {self.agents}")
        result = self._core.step(uav_actions)
        self._slot += 1
        flat = np.concatenate([result.uav_reward[0], result.user_service[0]]).tolist()
        rewards = dict(zip(self.possible_agents, flat, strict=True))
        obs = self._observe()
        done = self._slot >= self.world.max_slots
        terminations = dict.fromkeys(self.agents, False)
        truncations = dict.fromkeys(self.agents, done)
        infos = {a: {} for a in self.agents}
        if done:
            self.agents = []
        if self.render_mode == "human":
            print(self.render())
        return obs, rewards, terminations, truncations, infos

    def _observe(self) -> dict:
        core = self._core
        self._mask = core.action_mask()[0]  # fresh arrays every slot: handing out row views is safe
        vec = core.observations()[0]
        obs = {a: {"observation": vec[m], "action_mask": self._mask[m]} for m, a in enumerate(self.uav_agents)}
        obs.update(zip(self.user_agents, core.user_state[0].astype(np.float32).reshape(-1, 1), strict=True))
        return obs

    def state(self) -> np.ndarray:
        """Global state: every user's activity, then each UAV's position and slots to arrival."""
        c = self._core
        return np.concatenate([c.user_state[0], c.position[0], c.remaining[0]]).astype(np.float32)

    def render(self) -> str | None:
        if self.render_mode is None:
            return None
        c = self._core
        users = "".join("#" if s else "." for s in c.user_state[0])
        uavs = ", ".join(
            f"uav_{m}@{int(c.position[0, m])}" if c.remaining[0, m] == 0
            else f"uav_{m} {int(c.origin[0, m])}->{int(c.position[0, m])} ({int(c.remaining[0, m])} left)"
            for m in range(self.world.n_uavs))
        return f"slot {self._slot:4d}  users {users}  {uavs}"

    def close(self) -> None:
        pass


def parallel_env(**kwargs) -> ChaseOrWaitEnv:
    """PettingZoo-style factory: ``cw_marl.envs.pettingzoo_env.parallel_env(topology="ring", n_users=8)``."""
    return ChaseOrWaitEnv(**kwargs)
