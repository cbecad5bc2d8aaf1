"""cw-marl: learning when to chase and when to wait (Wang & Duan, "Chase or Wait")."""

from cw_marl.envs.pettingzoo_env import ChaseOrWaitEnv
from cw_marl.model import make_world

__version__ = "0.1.0"

__all__ = ["ChaseOrWaitEnv", "__version__", "make_world"]
