"""Adapters over the batched core: PettingZoo (parallel), torchrl (batched) and gymnasium (single UAV)."""

from cw_marl.envs.pettingzoo_env import ChaseOrWaitEnv, parallel_env

__all__ = ["ChaseOrWaitEnv", "parallel_env"]
