"""Gymnasium single-UAV view: the PettingZoo env with one UAV, passive users hidden."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from cw_marl.envs.pettingzoo_env import ChaseOrWaitEnv


class ChaseOrWaitGymEnv(gym.Env):
    """One UAV as a ``gymnasium.Env``: Dict observation (``observation``, ``action_mask``), ``Discrete(N)``.

    Takes the keywords of :class:`ChaseOrWaitEnv` (``n_uavs`` must be 1). The episode is truncated at
    ``max_slots``; ``info["user_service"]`` holds the users' rewards of the slot.
    """

    metadata = {"render_modes": ["ansi", "human"]}

    def __init__(self, **kwargs):
        if kwargs.get("n_uavs", 1) != 1:
            raise ValueError(f"n_uavs must be 1 for the single-UAV gymnasium view, got {kwargs['n_uavs']!r}; "
                             "use ChaseOrWaitEnv (PettingZoo) for several UAVs")
        self._env = ChaseOrWaitEnv(**kwargs)
        self.world = self._env.world
        self.render_mode = self._env.render_mode
        self.observation_space = self._env.observation_space("uav_0")
        self.action_space = self._env.action_space("uav_0")

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, _ = self._env.reset(seed=seed, options=options)
        self.np_random = self._env.np_random
        return obs["uav_0"], {}

    def step(self, action):
        if isinstance(action, np.ndarray) and action.shape == ():
            action = int(action)
        obs, rewards, terms, truncs, _ = self._env.step({"uav_0": action})
        service = [rewards[a] for a in self._env.user_agents]
        return obs["uav_0"], rewards["uav_0"], terms["uav_0"], truncs["uav_0"], {"user_service": service}

    def render(self):
        return self._env.render()
