"""Upper bounds on the optimal return of a world at any number of users (docs/theory.md, "Upper bounds").

- :mod:`.arm`: one user's relaxed problem, solved exactly (no memory cap);
- :mod:`.lagrangian`: the Lagrangian (Whittle) relaxation, plain and with travel;
- :mod:`.fully_observed`: the MDP in which the UAV sees every user (small N);
- :mod:`.api`: all of them and the smallest (``cw-marl bound``).
"""

from cw_marl.bounds.api import upper_bounds

__all__ = ["upper_bounds"]
