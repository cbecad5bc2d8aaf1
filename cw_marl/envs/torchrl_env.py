"""Batched torchrl ``EnvBase`` over the core: ``batch_size=[B]``, nested ``"uav"`` keys, action mask in the spec.

Layout (``M`` UAVs, ``N`` users, ``D`` observation size)::

    ("uav", "observation")  float32 [B, M, D]      ("uav", "action_mask")  bool [B, M, A]
    ("uav", "action")       int64   [B, M]         ("uav", "reward")       float32 [B, M, 1]
    "done", "terminated", "truncated"  bool [B, 1] (truncation at ``max_slots``; termination at ``horizon``)

``A = N`` targets, and on a battery world ``N + 1``: action ``N`` lands at the base (docs/model.md, "A
battery and a charging base"; the mask keeps only actions after which the base stays in reach).

The action spec's mask follows the current ``action_mask`` after every reset and step, so ``rand_action``
and ``check_env_specs`` only draw legal actions. Stepping an illegal action raises ``ValueError``.

``decision_level=True`` (one UAV): a step is one decision, a stay (1 slot) or a whole flight (``n``
slots, eq. 12); ``"slots"`` (int64 ``[B, 1]``) says how many slots it took, so returns are discounted by
``gamma ** slots``. Slot level (the default) steps one slot, with "continue" forced in flight. Both views
run the same core and give the same returns (``tests/test_envs.py``).

``random_start`` (a probability, default 0): each reset copy starts with its UAVs over uniformly drawn
users with this probability, else at the standard start (exploring starts, for training:
``DQNConfig.random_start``). The draws come from a generator of their own, so the users' chains are the
same as with ``random_start = 0``.

``render(copy=0)`` returns one copy's frame (``uint8[H, W, 3]``, :mod:`cw_marl.viz.frames`: the graph, the
UAVs and their flight, the beliefs, the slot, the reward and the return so far), the hook torchrl's
``PixelRenderTransform`` calls, so ``env.append_transform(PixelRenderTransform())`` with a
``VideoRecorder`` records copy 0's episode.
"""

from __future__ import annotations

import numpy as np
import torch
from gymnasium.utils import seeding
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from cw_marl.core import BatchedCore, observation_bounds
from cw_marl.model.config import WorldConfig, make_world

#: the exploring starts' generator is ``default_rng([seed, START_STREAM])``
START_STREAM = 1


class ChaseOrWaitTorchEnv(EnvBase):
    """``B`` copies of one world (keywords of :func:`cw_marl.make_world`) as a batched torchrl env."""

    def __init__(self, batch_size: int = 256, seed: int | None = None, world: WorldConfig | None = None,
                 decision_level: bool = False, random_start: float = 0.0, **world_kwargs):
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
        if isinstance(random_start, bool) or not isinstance(random_start, (int, float)) \
                or not 0.0 <= random_start <= 1.0:
            raise ValueError(f"random_start must be a probability in [0, 1], got {random_start!r}")
        self.random_start = float(random_start)
        self.world = world if world is not None else make_world(**world_kwargs)
        if decision_level and self.world.n_uavs != 1:
            raise ValueError(f"decision_level needs n_uavs = 1 (got {self.world.n_uavs})")
        self.decision_level = bool(decision_level)
        super().__init__(batch_size=torch.Size([batch_size]), device="cpu")
        B, M, N = batch_size, self.world.n_uavs, self.world.n_actions
        self.core = BatchedCore(self.world, B)
        self._set_seed(seed)  # the first reset after seeding makes the first draw, as in the PettingZoo env
        low, high = observation_bounds(self.world, self.world.obs_mode)
        D = low.shape[0]
        self.observation_spec = Composite(
            uav=Composite(
                observation=Bounded(torch.from_numpy(low).expand(B, M, D), torch.from_numpy(high).expand(B, M, D),
                                    shape=(B, M, D), dtype=torch.float32),
                action_mask=Binary(n=N, shape=(B, M, N), dtype=torch.bool),
                shape=(B, M)),
            **({"slots": Unbounded(shape=(B, 1), dtype=torch.int64)} if decision_level else {}),
            shape=(B,))
        self.action_spec = Composite(uav=Composite(action=Categorical(N, shape=(B, M), dtype=torch.int64),
                                                   shape=(B, M)), shape=(B,))
        self.reward_spec = Composite(uav=Composite(reward=Unbounded(shape=(B, M, 1), dtype=torch.float32),
                                                   shape=(B, M)), shape=(B,))
        self.done_spec = Composite(
            done=Categorical(2, shape=(B, 1), dtype=torch.bool),
            terminated=Categorical(2, shape=(B, 1), dtype=torch.bool),
            truncated=Categorical(2, shape=(B, 1), dtype=torch.bool),
            shape=(B,))
        self._action_leaf = self.full_action_spec["uav", "action"]
        # per copy: the team's reward of the last step and the undiscounted return so far (for render)
        self._last_reward = np.zeros(B)
        self._return = np.zeros(B)
        self._drawer = None

    # ------------------------------------------------------------------ torchrl API
    def _set_seed(self, seed: int | None) -> None:
        self.core.rng, _ = seeding.np_random(seed)
        # exploring starts draw from a stream of their own (a seed sequence of another length)
        self._start_rng = np.random.default_rng(None if seed is None else [int(seed), START_STREAM])

    def _start_positions(self) -> np.ndarray | None:
        """``[B, M]`` start users for a reset: None (the standard start) unless ``random_start > 0``."""
        if self.random_start == 0.0:
            return None
        B, M, N = self.batch_size[0], self.world.n_uavs, self.world.n_users
        position = np.broadcast_to(self.world.start_positions(), (B, M)).copy()
        moved = self._start_rng.random(B) < self.random_start
        if self.world.has_battery:  # only starts a full battery can fly back from (the round trip of make_world)
            users = np.flatnonzero(2 * self.world.slots_to_base() <= self.world.battery_slots)
        else:
            users = np.arange(N)
        position[moved] = users[self._start_rng.integers(0, users.size, size=(int(moved.sum()), M))]
        return position

    def _observe(self) -> tuple[torch.Tensor, torch.Tensor]:
        mask = torch.from_numpy(self.core.action_mask().astype(bool))
        self._action_leaf.update_mask(mask)
        return torch.from_numpy(self.core.observations()), mask

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        reset_mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            reset_mask = tensordict.get("_reset").reshape(self.batch_size).cpu().numpy()
        self.core.reset(reset_mask, position=self._start_positions())
        done = slice(None) if reset_mask is None else reset_mask
        self._last_reward[done] = 0.0
        self._return[done] = 0.0
        obs, mask = self._observe()
        B = self.batch_size[0]
        false = torch.zeros(B, 1, dtype=torch.bool)
        out = {"uav": self._uav_td(obs=obs, mask=mask), "done": false, "terminated": false.clone(),
               "truncated": false.clone()}
        if self.decision_level:
            out["slots"] = torch.zeros(B, 1, dtype=torch.int64)
        return TensorDict(out, batch_size=self.batch_size)

    def _uav_td(self, obs: torch.Tensor, mask: torch.Tensor, reward: torch.Tensor | None = None) -> TensorDict:
        entries = {"observation": obs, "action_mask": mask}
        if reward is not None:
            entries["reward"] = reward
        return TensorDict(entries, batch_size=(self.batch_size[0], self.world.n_uavs))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get(("uav", "action")).cpu().numpy()
        extra = {}
        if self.decision_level:
            r, slots = self.core.step_decision(actions)
            reward = torch.from_numpy(r).reshape(-1, 1, 1)
            extra["slots"] = torch.from_numpy(slots).reshape(-1, 1)
        else:
            reward = torch.from_numpy(self.core.step(actions).uav_reward).unsqueeze(-1)
        team = reward.reshape(reward.shape[0], -1).sum(dim=1).numpy()
        self._last_reward[:] = team
        self._return += team
        obs, mask = self._observe()
        # a decision under way when max_slots is reached completes first (episodes may run n - 1 slots over);
        # a finite mission's end cuts it (the core stops a decision at slot horizon) and terminates
        terminated = torch.from_numpy(self.core.terminated()).reshape(-1, 1)
        truncated = torch.from_numpy(self.core.slot >= self.world.max_slots).reshape(-1, 1) & ~terminated
        return TensorDict({"uav": self._uav_td(obs, mask, reward), "done": truncated | terminated,
                           "terminated": terminated, "truncated": truncated, **extra},
                          batch_size=self.batch_size)

    def render(self, copy: int = 0) -> np.ndarray:
        """``uint8[H, W, 3]``: the frame of copy ``copy`` now (see the module docstring)."""
        B = self.batch_size[0]
        if isinstance(copy, bool) or not isinstance(copy, (int, np.integer)) or not 0 <= copy < B:
            raise ValueError(f"copy must be an integer in [0, {B - 1}], got {copy!r}")
        if self._drawer is None:
            from cw_marl.viz.frames import FrameDrawer

            self._drawer = FrameDrawer(self.world)
        return self._drawer.draw(self.core, int(self.core.slot[copy]), float(self._last_reward[copy]),
                                 float(self._return[copy]), copy)
