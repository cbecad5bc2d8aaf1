"""One entry point: every valid upper bound on the optimum of a world, and the smallest (``cw-marl bound``).

The JSON shape is stable: ``upper_bound`` (the smallest valid bound), ``bounds`` (name -> value),
``seconds``, and ``details`` (per bound: the multiplier, the sweeps, or why a bound was skipped).
"""

from __future__ import annotations

import time

from cw_marl.bounds.coupled import DEFAULT_MEMORY, DEFAULT_WINDOW, ProgramTooLargeError, coupled_bound
from cw_marl.bounds.fully_observed import MAX_FULL_USERS, fully_observed_bound
from cw_marl.bounds.lagrangian import lagrangian_bound
from cw_marl.model.config import WorldConfig
from cw_marl.model.validation import check_int, check_real

#: ``cw-marl bound`` solves the fully observed MDP up to this many users by default (N 2^N states; 12 users
#: took 2.4 s and 16 users 208 s on this machine's shared, loaded cores: ``--full-max-users 16`` asks for it)
DEFAULT_FULL_MAX_USERS = 12


def upper_bounds(world: WorldConfig, gamma: float, full_max_users: int = DEFAULT_FULL_MAX_USERS,
                 progress: bool = False, coupled: bool = True, window: int | None = None,
                 memory: int | None = None) -> dict:
    """Every bound that applies to ``world`` (docs/theory.md, "Upper bounds on the optimum").

    ``coupled``: also the position-coupled bound (one UAV; :mod:`cw_marl.bounds.coupled`) with ``window``
    and ``memory`` (defaults :data:`~cw_marl.bounds.coupled.DEFAULT_WINDOW`, ``DEFAULT_MEMORY``). A
    program too large for memory is skipped with its estimated size under the defaults, and refused
    (``ValueError``) when ``window`` or ``memory`` was asked for.

    A finite mission or a battery world gets the bounds of the same world without them, which stay valid
    (docs/theory.md section 8: rewards are never negative, and hovering over the base in place of a recharge
    loses nothing), and says so under ``"mission"``; they are loose where the battery binds."""
    gamma = check_real("gamma", gamma, 0.0, 1.0, low_open=True, high_open=True)
    mission = None
    if world.horizon is not None or world.has_battery:
        from dataclasses import replace

        mission = ("the bounds of the same world with no horizon and no battery: valid here (a mission's end or "
                   "a battery only removes reward), not tight where the battery binds")
        world = replace(world, horizon=None, battery_slots=None, base=None, recharge_slots=None)
    full_max_users = check_int("full_max_users", full_max_users, 0, MAX_FULL_USERS)
    asked = window is not None or memory is not None
    window = check_int("window", DEFAULT_WINDOW if window is None else window, 1)
    memory = check_int("memory", DEFAULT_MEMORY if memory is None else memory, 1)
    t0 = time.perf_counter()
    bounds: dict[str, float] = {}
    details: dict[str, dict | str] = {}
    for travel in (False, True):
        t = time.perf_counter()
        lb = lagrangian_bound(world, gamma, travel=travel)
        bounds[lb.name] = lb.value
        details[lb.name] = {"lambda": lb.lam, "theta": lb.theta if travel else None,
                            "evaluations": lb.evaluations, "seconds": time.perf_counter() - t}
    if world.n_uavs != 1:
        details["fully_observed"] = f"skipped: n_uavs = {world.n_uavs} (one UAV only)"
    elif world.n_users > full_max_users:
        details["fully_observed"] = (f"skipped: N = {world.n_users} > full_max_users = {full_max_users} "
                                     f"(N 2^N states; at most {MAX_FULL_USERS})")
    else:
        fo = fully_observed_bound(world, gamma, progress=progress)
        bounds["fully_observed"] = fo.value
        details["fully_observed"] = {"sweeps": fo.sweeps, "iterate": fo.iterate, "seconds": fo.seconds}
    if not coupled:
        details["coupled"] = "skipped: not asked for"
    elif world.n_uavs != 1:
        details["coupled"] = (f"skipped: n_uavs = {world.n_uavs} (one UAV only: the bound ties every user to "
                              f"one UAV's position)")
    else:
        try:
            cb = coupled_bound(world, gamma, window=window, memory=memory, progress=progress)
            bounds["coupled"] = cb.value
            details["coupled"] = {"window": cb.window, "memory": cb.memory, "program_value": cb.lp_value,
                                  "residual": cb.residual, "variables": cb.variables,
                                  "constraints": cb.constraints, "nonzeros": cb.nonzeros, "seconds": cb.seconds,
                                  "method": cb.method}
        except ProgramTooLargeError as exc:
            if asked:
                raise
            details["coupled"] = f"skipped: {exc}"
    best = min(bounds, key=bounds.get)
    out = {"upper_bound": bounds[best], "best": best, "bounds": bounds, "gamma": gamma,
           "n_users": world.n_users, "seconds": time.perf_counter() - t0, "details": details}
    if mission is not None:
        out["mission"] = mission
    return out
