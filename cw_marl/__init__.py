"""cw-marl: learning when to chase and when to wait (Wang & Duan, "Chase or Wait").

The package's top-level names are imported lazily (PEP 562): ``import cw_marl.client`` pulls in neither
numba, pettingzoo nor torch, so a UAV controller can use the service client alone.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from cw_marl import gymnasium_ids as _gymnasium_ids

if TYPE_CHECKING:
    from cw_marl.envs.pettingzoo_env import ChaseOrWaitEnv
    from cw_marl.learners.loaded import LoadedPolicy
    from cw_marl.model import make_world

__version__ = "0.1.0"

# top-level name -> the module that defines it (imported on first access)
_LAZY = {"ChaseOrWaitEnv": "cw_marl.envs.pettingzoo_env", "make_world": "cw_marl.model"}

# gymnasium.make("cw_marl/ChaseOrWait-v1"): registered now if gymnasium is loaded, else when it loads
_gymnasium_ids.register_when_gymnasium_loads()


def load_policy(path, world=None, gamma=None) -> LoadedPolicy:
    """Load any cw-marl checkpoint, one UAV or a fleet (:func:`cw_marl.checkpoints.load`), from a path or by
    the name of a shipped checkpoint (``load_policy("ring4_hetero")``; models/README.md lists them); ``world`` (a
    ``make_world(...)``) flies it on another world than its own where its network can (a per_user DQN on any
    N and graph); ``gamma`` is the discount a universal network acts for (``load_policy("universal",
    world=make_world("line", 128), gamma=0.99)``: one network for any world, docs/dqn.md)."""
    from cw_marl.checkpoints import load

    return load(path, world, gamma)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value  # later look-ups skip this function
        return value
    raise AttributeError(f"module 'cw_marl' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = ["ChaseOrWaitEnv", "__version__", "load_policy", "make_world"]
