"""What every checkpoint becomes once loaded: one :class:`LoadedPolicy` type, whatever the learner.

:func:`cw_marl.checkpoints.load` (and ``cw_marl.load_policy``) return one of its subclasses, chosen by the
checkpoint's format in :data:`cw_marl.checkpoints.FORMATS`, the one place that picks a loader by format.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path

import numpy as np

from cw_marl.model.config import WorldConfig


class LoadedPolicy(ABC):
    """A trained checkpoint ready to act.

    - ``world``: the world it flies (its own, or the one it was loaded for); ``gamma``: the discount it was
      trained for; ``config``: its learner config; ``metadata``: the checkpoint's other entries;
    - ``env_config``: keywords for :class:`cw_marl.ChaseOrWaitEnv` whose observations :meth:`act` reads;
    - ``reset(seed)`` / ``act(observations) -> {agent: target}``: the PettingZoo form, memory kept between
      calls;
    - ``batched``: the form for the batched core and the evaluators (:func:`cw_marl.evaluate.evaluate`);
    - ``new_memory()`` / ``forward_rows(...)``: one UAV's memory and a batch of single-UAV rows, each with
      its own memory: what the policy service runs (``uav_world`` is what one row's observation is
      checked against; ``reads_others``: a row also needs the users the other UAVs hover over or fly to).
    """

    kind: str            # the registry name of the policy it is ("dqn", "fleet_dqn")
    format_version: int
    path: Path
    world: WorldConfig
    uav_world: WorldConfig
    config: object
    env_config: dict
    metadata: dict
    batched: object
    n_uavs: int = 1
    reads_others: bool = False

    @property
    def gamma(self) -> float:
        return float(self.config.gamma)

    @abstractmethod
    def reset(self, seed: int | None = None) -> None:
        ...

    @abstractmethod
    def act(self, observations: dict) -> dict:
        ...

    @abstractmethod
    def new_memory(self):
        ...

    @abstractmethod
    def forward_rows(self, uav: np.ndarray, obs: np.ndarray, mask: np.ndarray, position: np.ndarray,
                     deciding: np.ndarray, memories: list, others: list | None = None
                     ) -> tuple[np.ndarray, np.ndarray, list]:
        """Rows of single UAVs -> ``(target [B], q [B, N] (masked targets below every legal one), next memories)``;
        the memories given are not changed."""
        ...
