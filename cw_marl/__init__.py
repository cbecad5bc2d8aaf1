"""cw-marl: learning when to chase and when to wait (Wang & Duan, "Chase or Wait")."""

from cw_marl.envs.pettingzoo_env import ChaseOrWaitEnv
from cw_marl.model import make_world


def load_policy(path):
    """Load a trained recurrent DQN checkpoint (see :mod:`cw_marl.learners.dqn_policy`)."""
    from cw_marl.learners.dqn_policy import load_policy as _load

    return _load(path)


__version__ = "0.1.0"

__all__ = ["ChaseOrWaitEnv", "__version__", "load_policy", "make_world"]
