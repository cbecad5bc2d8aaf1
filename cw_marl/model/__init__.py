"""The model: users' activity chains, topologies and the validated world description."""

from cw_marl.model.activity import Activity, backward, forward, lowest_belief, stationary_belief
from cw_marl.model.config import OBS_MODES, WorldConfig, make_world
from cw_marl.model.topology import Topology, graph, line, make_topology, ring, two_user

__all__ = ["Activity", "OBS_MODES", "Topology", "WorldConfig", "backward", "forward", "graph", "line",
           "lowest_belief", "make_topology", "make_world", "ring", "stationary_belief", "two_user"]
