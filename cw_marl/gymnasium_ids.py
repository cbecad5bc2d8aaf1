"""The registered gymnasium id of the single-UAV view, ``cw_marl/ChaseOrWait-v1``.

Three ways to reach it, all through gymnasium's own registry::

    import gymnasium
    env = gymnasium.make("cw_marl:cw_marl/ChaseOrWait-v1", topology="ring", n_users=8)  # no import needed
    import cw_marl                     # or: any import of cw_marl, before or after gymnasium
    env = gymnasium.make("cw_marl/ChaseOrWait-v1", topology="ring", n_users=8)
    envs = gymnasium.make_vec("cw_marl/ChaseOrWait-v1", num_envs=4, vectorization_mode="sync")

The ``module:id`` form is gymnasium's mechanism for ids of packages nobody imported: gymnasium 1.x imports
the module named before the colon, and importing ``cw_marl`` registers the id. (Gymnasium 1.0 removed the
``gymnasium.envs`` entry-point plugins of 0.26-0.29; gymnasium 1.4 reads no entry points, so an entry point
would be dead metadata.) Importing ``cw_marl`` does not import gymnasium (about 0.2 s): when gymnasium is
not loaded yet, the id is registered the moment its registry module is, by a one-shot import hook.

Keywords of ``gymnasium.make`` are those of :class:`cw_marl.envs.gym_env.ChaseOrWaitGymEnv`. The env
truncates its own episodes at ``max_slots`` (default 200), so the spec sets no ``max_episode_steps``.

Version history: ``ChaseOrWait-v1`` is the view of PettingZoo's ``chase_or_wait_v1`` with one UAV
(neighbour actions by default, ``action_space="target"`` for target users).
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import sys

ENV_ID = "cw_marl/ChaseOrWait-v1"
ENTRY_POINT = "cw_marl.envs.gym_env:ChaseOrWaitGymEnv"
_REGISTRY_MODULE = "gymnasium.envs.registration"


def register() -> None:
    """Register :data:`ENV_ID` in gymnasium's registry (idempotent; imports gymnasium)."""
    from gymnasium.envs.registration import register as gym_register
    from gymnasium.envs.registration import registry

    if ENV_ID not in registry:
        gym_register(id=ENV_ID, entry_point=ENTRY_POINT, disable_env_checker=False)


class _RegisterAfterImport(importlib.abc.MetaPathFinder):
    """Finds nothing itself; when gymnasium's registry module is about to load, wraps its loader so that
    :func:`register` runs right after it, then removes itself from ``sys.meta_path``."""

    def find_spec(self, fullname, path, target=None):
        if fullname != _REGISTRY_MODULE:
            return None
        sys.meta_path.remove(self)
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is None or spec.loader is None:
            return spec
        loader = spec.loader
        exec_module = loader.exec_module

        def exec_then_register(module):
            exec_module(module)
            # gymnasium's own envs register after this module; ours can register now (the registry exists)
            module.register(id=ENV_ID, entry_point=ENTRY_POINT, disable_env_checker=False)

        loader.exec_module = exec_then_register
        return spec


def register_when_gymnasium_loads() -> None:
    """Register now if gymnasium's registry is loaded, else as soon as it is (no gymnasium import here)."""
    if _REGISTRY_MODULE in sys.modules:
        register()
    elif not any(isinstance(f, _RegisterAfterImport) for f in sys.meta_path):
        sys.meta_path.insert(0, _RegisterAfterImport())
