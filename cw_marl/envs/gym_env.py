"""Gymnasium single-UAV view: the PettingZoo env with one UAV and no passive user agents."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.utils import EzPickle

from cw_marl.envs.pettingzoo_env import ChaseOrWaitEnv


class ChaseOrWaitGymEnv(gym.Env, EzPickle):
    """One UAV as a ``gymnasium.Env``: Dict observation (``observation``, ``action_mask``).

    Takes the keywords of :class:`ChaseOrWaitEnv` (``n_uavs`` must be 1), including ``action_space``:
    ``"neighbour"`` (the default, ``Discrete(1 + max_degree)``, every action legal: what Stable-Baselines3's
    ``PPO``/``DQN`` need) or ``"target"`` (``Discrete(N)``, illegal targets are errors). :meth:`action_masks`
    returns the current mask for sb3-contrib's ``MaskablePPO``. The episode is truncated at ``max_slots``
    (terminated at ``horizon`` on a finite mission; a battery world adds the landing action, last);
    ``info["user_service"]`` holds the users' rewards of the slot.
    """

    metadata = {"render_modes": ChaseOrWaitEnv.metadata["render_modes"],
                "render_fps": ChaseOrWaitEnv.metadata["render_fps"]}

    def __init__(self, **kwargs):
        if kwargs.get("n_uavs", 1) != 1:
            raise ValueError(f"n_uavs must be 1 for the single-UAV gymnasium view, got {kwargs['n_uavs']!r}; "
                             "use ChaseOrWaitEnv (PettingZoo) for several UAVs")
        if "passive_users" in kwargs:
            raise ValueError("passive_users is not an option of the gymnasium view (it has one agent, the UAV); "
                             "info['user_service'] holds the users' rewards")
        EzPickle.__init__(self, **kwargs)
        self._env = ChaseOrWaitEnv(**kwargs, passive_users=False)
        self.world = self._env.world
        self.render_mode = self._env.render_mode
        self.observation_space = self._env.observation_space("uav_0")
        self.action_space = self._env.action_space("uav_0")

    @property
    def pettingzoo_env(self) -> ChaseOrWaitEnv:
        """The PettingZoo env underneath (its ``core``, ``to_target`` ...)."""
        return self._env

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, _ = self._env.reset(seed=seed, options=options)
        self.np_random = self._env.np_random
        return obs["uav_0"], {}

    def step(self, action):
        if isinstance(action, np.ndarray) and action.size == 1:
            action = action.reshape(()).item()
        obs, rewards, terms, truncs, _ = self._env.step({"uav_0": action})
        info = {"user_service": self._env.last_user_service.tolist()}
        return obs["uav_0"], rewards["uav_0"], terms["uav_0"], truncs["uav_0"], info

    def action_masks(self) -> np.ndarray:
        """``bool[n_actions]``: the actions the current observation's ``action_mask`` allows (sb3-contrib's
        ``MaskablePPO`` calls this; in the neighbour view it marks the distinct actions)."""
        return self._env._live[0][0].astype(bool)

    def render(self):
        """As :meth:`ChaseOrWaitEnv.render`: a text line (``"ansi"``), a ``uint8[H, W, 3]`` frame
        (``"rgb_array"``, what ``RecordVideo`` records) or ``None`` (``"human"`` prints)."""
        return self._env.render()

    def close(self):
        self._env.close()
