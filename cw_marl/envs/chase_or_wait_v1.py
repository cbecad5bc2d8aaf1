"""``chase_or_wait_v1`` in PettingZoo's module form, as PettingZoo's own envs are imported::

    from cw_marl.envs import chase_or_wait_v1
    env = chase_or_wait_v1.parallel_env(topology="ring", n_users=8)   # ParallelEnv (native)
    aec = chase_or_wait_v1.env(topology="ring", n_users=8)            # AEC view (parallel_to_aec)

``raw_env`` is the class, :class:`cw_marl.envs.pettingzoo_env.ChaseOrWaitEnv`, whose docstring holds the
contract and the version history. The module's name changes with the env's version (``metadata["name"]``).
"""

from __future__ import annotations

from pettingzoo.utils.conversions import parallel_to_aec

from cw_marl.envs.pettingzoo_env import ChaseOrWaitEnv

raw_env = ChaseOrWaitEnv


def parallel_env(**kwargs) -> ChaseOrWaitEnv:
    """The parallel env (keywords of :class:`ChaseOrWaitEnv`)."""
    return ChaseOrWaitEnv(**kwargs)


def env(**kwargs):
    """The AEC view of the parallel env (PettingZoo's ``parallel_to_aec``): UAVs act one after another within a
    slot, the slot advances when the last agent has acted."""
    return parallel_to_aec(ChaseOrWaitEnv(**kwargs))


__all__ = ["env", "parallel_env", "raw_env"]
