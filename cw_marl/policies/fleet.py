"""Fleet policies: several UAVs, batched over ``[B, M]``, acting on the core's state.

Each UAV reads its own memory (``core.last_seen[:, m]``, ``core.k_since_seen[:, m]``); with
``share_observations`` the core keeps those memories identical (one team memory), so the same classes run
decentralised or shared. The single-UAV rules of :mod:`cw_marl.policies.baselines` and
:mod:`cw_marl.policies.index` already act per UAV on ``[B, M]`` arrays: on a fleet world they *are* the
independent rules (each UAV on its own, nothing shared but what the world shares). This module adds

- :class:`CoordinatedRule`: a single-UAV rule (round robin / threshold, myopic, Whittle) scored per UAV,
  with one coordination rule: no two UAVs head for the same user. UAVs in flight claim their targets;
  hovering UAVs then claim, most urgent first (the UAV whose best unclaimed option scores highest), their
  best unclaimed target, staying included (a UAV staying over a user claims it). A UAV with every option
  claimed falls back to its own best choice;
- :class:`Partition`: each UAV patrols its own part of the graph (an arc of a ring, a segment of a line:
  the users from its start to the next UAV's start; other graphs: the users nearest to its start), round
  robin inside it;
- :class:`SpacedRoundRobin`: on a ring, UAVs start evenly spaced (the standard start) and all fly the same
  way round (increasing user index): stay over an active user, from an idle one fly on to the next user
  unless another UAV is over it or heading for it (then wait), so they never bunch on one user;
- :class:`TeamOptimal`: the exact team optimum (:mod:`cw_marl.solvers.team_value_iteration`) as a
  policy. It acts on the team memory; on a decentralised world it merges the UAVs' memories itself
  (a centralised controller: the reference every decentralised fleet is measured against).

:func:`collisions` measures how often a fleet policy puts two UAVs on one user.
"""

from __future__ import annotations

import math

import numpy as np

from cw_marl.core import BatchedCore
from cw_marl.model.topology import shortest_travel
from cw_marl.policies.base import covered_idle, memory_age, target_mask

RULES = ("round_robin", "myopic", "whittle")
#: stand-in for "never seen" ages in round-robin scores (finite so that ties can be broken by index)
_NEVER_AGE = 1e6


def team_memory(core: BatchedCore) -> tuple[np.ndarray, np.ndarray]:
    """``(last_seen [B, N], k_since_seen [B, N])``: each user's most recent observation by any UAV (the
    merge the core applies every slot with ``share_observations``; a no-op there)."""
    k = core.k_since_seen
    key = np.where(k < 0, np.iinfo(np.int32).max, k)
    best = key.argmin(axis=1)                                    # [B, N]: the UAV that saw it last
    last = np.take_along_axis(core.last_seen, best[:, None, :], axis=1)[:, 0]
    ks = np.take_along_axis(k, best[:, None, :], axis=1)[:, 0]
    return last, ks


def round_robin_scores(core: BatchedCore, k_th: int = 0, tie_break: str = "low") -> np.ndarray:
    """``[B, M, N]`` scores whose argmax is :class:`~cw_marl.policies.baselines.RoundRobin`'s action.

    Over an active user staying scores highest (Lemma 1); over an idle one each neighbour scores its
    memory age (never seen: oldest), minus ``1e-3 x`` its index (``"low"``: ties to the lowest index) or
    plus it (``"high"``), and staying scores ``k_th - 1/2``: the oldest neighbour wins iff its age is at
    least ``k_th`` (ages are integers), the threshold rule of eqs. (46)-(47). ``-inf`` where illegal."""
    if tie_break not in ("low", "high"):
        raise ValueError(f"tie_break must be 'low' or 'high', got {tie_break!r}")
    mask = target_mask(core)
    N = core.world.n_users
    age = np.minimum(memory_age(core), _NEVER_AGE)
    idx = np.arange(N) * 1e-3
    score = age - idx if tie_break == "low" else age + idx
    b, m = np.indices(core.position.shape)
    idle = covered_idle(core)
    score[b, m, core.position] = np.where(idle, k_th - 0.5, 2 * _NEVER_AGE)
    return np.where(mask, score, -np.inf)


def choose(scores: np.ndarray, position: np.ndarray) -> np.ndarray:
    """``[B, M]`` argmax of ``[B, M, N]`` scores; ties go to staying, then to the lowest user index (the
    rule of :class:`cw_marl.policies.index._IndexPolicy`)."""
    best = scores.max(axis=-1, keepdims=True)
    near = scores >= best - 1e-12
    target = np.argmax(near, axis=-1)
    stay = np.take_along_axis(near, position[..., None], axis=-1)[..., 0]
    return np.where(stay, position, target)


def coordinate(scores: np.ndarray, position: np.ndarray, remaining: np.ndarray) -> np.ndarray:
    """``[B, M]`` targets from ``[B, M, N]`` scores with no two UAVs heading for the same user (greedy).

    UAVs in flight keep (and claim) their targets. Then, ``M`` rounds: among the hovering UAVs not yet
    assigned, the one whose best unclaimed option scores highest (ties: lowest UAV index) takes it (ties
    between its options as in :func:`choose`) and claims it. A UAV left with every option claimed takes
    its own best choice (the only way two UAVs can still meet)."""
    B, M, N = scores.shape
    rows = np.arange(B)
    flying = remaining > 0
    out = np.where(flying, position, -1)
    claimed = np.zeros((B, N), dtype=bool)
    for m in range(M):
        claimed[rows[flying[:, m]], position[flying[:, m], m]] = True
    done = flying.copy()
    for _ in range(M):
        avail = np.where(claimed[:, None, :] | done[:, :, None], -np.inf, scores)
        best = avail.max(axis=-1)                                          # [B, M]
        pick = np.argmax(best, axis=1)                                     # most urgent UAV
        ok = np.isfinite(best[rows, pick])
        if not ok.any():
            break
        r = rows[ok]
        mm = pick[ok]
        target = choose(avail[r, mm][:, None, :], position[r, mm][:, None])[:, 0]
        out[r, mm] = target
        claimed[r, target] = True
        done[r, mm] = True
    left = out < 0
    if left.any():
        fallback = choose(scores, position)
        out = np.where(left, fallback, out)
    return out


class CoordinatedRule:
    """A single-UAV rule run by every UAV on its own memory; ``coordinated=True`` adds the coordination
    rule of :func:`coordinate` (no two UAVs head for the same user). ``coordinated=False`` acts exactly as
    the single-UAV rule does on ``[B, M]`` (a test checks it), so it is the *independent* fleet rule.

    ``rule``: ``"round_robin"`` (with ``k_th`` and ``tie_break``: the threshold rule), ``"myopic"`` or
    ``"whittle"`` (travel-discounted indices, :mod:`cw_marl.policies.index`; they need ``gamma``).
    """

    def __init__(self, rule: str, gamma: float | None = None, coordinated: bool = True, k_th: int = 0,
                 tie_break: str = "low", name: str | None = None):
        if rule not in RULES:
            raise ValueError(f"rule must be one of {', '.join(RULES)}, got {rule!r}")
        if rule != "round_robin" and gamma is None:
            raise ValueError(f"rule {rule!r} needs gamma (the index policies discount travel)")
        if tie_break not in ("low", "high"):
            raise ValueError(f"tie_break must be 'low' or 'high', got {tie_break!r}")
        self.rule = rule
        self.gamma = gamma
        self.coordinated = bool(coordinated)
        self.k_th = int(k_th)
        self.tie_break = tie_break
        self.name = name or f"{rule}_{'coordinated' if coordinated else 'independent'}"
        self._index = None
        if rule == "myopic":
            from cw_marl.policies.index import Myopic

            self._index = Myopic(gamma)
        elif rule == "whittle":
            from cw_marl.policies.index import Whittle

            self._index = Whittle(gamma)

    def reset(self, core: BatchedCore) -> None:
        if self._index is not None:
            self._index.reset(core)

    def scores(self, core: BatchedCore) -> np.ndarray:
        """``[B, M, N]`` each UAV's score of every target (``-inf`` where illegal)."""
        if self._index is not None:
            return self._index.scores(core)
        return round_robin_scores(core, self.k_th, self.tie_break)

    def act(self, core: BatchedCore) -> np.ndarray:
        s = self.scores(core)
        if self.coordinated:
            return coordinate(s, core.position, core.remaining)
        return np.where(core.remaining > 0, core.position, choose(s, core.position))


def partition(world) -> np.ndarray:
    """``[N]`` the UAV whose part each user belongs to.

    Ring and line: contiguous blocks from each UAV's start (``floor(m N / M)``) up to the next UAV's start.
    Other graphs: the nearest start by travel slots (ties to the lower UAV index)."""
    N = world.n_users
    start = world.start_positions()
    if world.topology.name in ("ring", "line", "two_user"):
        return np.searchsorted(start, np.arange(N), side="right") - 1
    return np.argmin(shortest_travel(world.topology.travel)[start], axis=0)


class Partition:
    """Each UAV patrols its own part (:func:`partition`) with round robin inside it: stay over an active
    user, from an idle one fly to the neighbour *in its part* seen longest ago (``k_th`` as in the
    threshold rule); a part of one user is held by staying."""

    name = "partition"

    def __init__(self, k_th: int = 0, tie_break: str = "low"):
        self.k_th = int(k_th)
        self.tie_break = tie_break

    def reset(self, core: BatchedCore) -> None:
        self.part = partition(core.world)

    def act(self, core: BatchedCore) -> np.ndarray:
        if getattr(self, "part", None) is None or self.part.shape[0] != core.world.n_users:
            self.reset(core)
        s = round_robin_scores(core, self.k_th, self.tie_break)
        mine = self.part[None, None, :] == np.arange(core.world.n_uavs)[None, :, None]   # [1, M, N]
        b, m = np.indices(core.position.shape)
        mine = np.broadcast_to(mine, s.shape).copy()
        mine[b, m, core.position] = True  # staying is always allowed
        s = np.where(mine, s, -np.inf)
        return np.where(core.remaining > 0, core.position, choose(s, core.position))


class SpacedRoundRobin:
    """Ring only: UAVs evenly spaced at the start, all flying the same way round (toward ``z + 1``): stay
    over an active user; from an idle one fly on to ``z + 1`` unless another UAV is over it or heading for
    it, else wait. UAVs decide in index order, so a UAV also yields to a decision made earlier this slot."""

    name = "spaced_round_robin"

    def reset(self, core: BatchedCore) -> None:
        if core.world.topology.name != "ring":
            raise ValueError(f"spaced_round_robin needs a ring (got topology {core.world.topology.name!r}); "
                             "use partition on other graphs")

    def act(self, core: BatchedCore) -> np.ndarray:
        N, M = core.world.n_users, core.world.n_uavs
        pos = core.position
        flying = core.remaining > 0
        nxt = (pos + 1) % N
        want = ~flying & covered_idle(core)
        out = pos.copy()
        rows = np.arange(core.batch_size)
        heading = pos.copy()  # every UAV's current heading: its user, or its flight target
        for m in range(M):
            others = np.delete(heading, m, axis=1)                                 # [B, M - 1]
            free = ~(others == nxt[:, m, None]).any(axis=1)
            go = want[:, m] & free
            out[:, m] = np.where(go, nxt[:, m], pos[:, m])
            heading[rows, m] = out[:, m]
        return out


class TeamOptimal:
    """The exact team optimum (greedy joint action of a :class:`~cw_marl.solvers.team_value_iteration.
    TeamSolution`) read off the team memory; ``table`` replaces the greedy joint policy (any joint table of
    the same shape runs the same way, for Monte Carlo beside exact policy evaluation)."""

    def __init__(self, solution, table: np.ndarray | None = None, name: str = "optimal"):
        self.solution = solution
        self.table = table
        self.name = name

    def reset(self, core: BatchedCore) -> None:
        w = self.solution.space.world
        if core.world.n_users != w.n_users or core.world.n_uavs != w.n_uavs:
            raise ValueError(f"the team optimum was solved for n_users={w.n_users}, n_uavs={w.n_uavs}; the world "
                             f"has n_users={core.world.n_users}, n_uavs={core.world.n_uavs}")

    def act(self, core: BatchedCore) -> np.ndarray:
        last, k = team_memory(core)
        return self.solution.joint_actions(core.position, core.remaining, last, k, self.table)


# ------------------------------------------------------------------------------------------ measures
def collisions(world, policy, gamma: float, episodes: int = 2000, seed: int = 0, batch_size: int = 2000,
               horizon: int | None = None) -> dict:
    """How often ``policy`` puts UAVs on one user, from the standard start on common random numbers.

    Returns, per slot over the horizon (``gamma^T < 1e-6``): ``co_located`` (fraction of slots with two or
    more UAVs hovering over one user), ``same_heading`` (two or more UAVs with the same user as position
    or flight target), ``wasted_stays`` (fraction of slots where a UAV stays over an active user another
    UAV serves, so it earns nothing) and the mean discounted return."""
    from cw_marl.evaluate import horizon_for

    T = horizon or horizon_for(gamma)
    co = same = wasted = 0.0
    ret = []
    done = 0
    seeds = np.random.SeedSequence(seed)
    while done < episodes:
        B = min(batch_size, episodes - done)
        core = BatchedCore(world, B, np.random.default_rng(seeds.spawn(1)[0]))
        policy.reset(core)
        r = np.zeros(B)
        disc = 1.0
        for _ in range(T):
            pos = core.position
            hover = core.remaining == 0
            srt = np.sort(np.where(hover, pos, -1 - np.arange(world.n_uavs)), axis=1)
            co += float((np.diff(srt, axis=1) == 0).any(axis=1).sum())
            srt2 = np.sort(pos, axis=1)
            same += float((np.diff(srt2, axis=1) == 0).any(axis=1).sum())
            a = policy.act(core)
            stay_active = hover & (a == pos) & (core.covered == 1)
            res = core.step(a)
            wasted += float((stay_active & (res.uav_reward == 0)).sum())
            r += disc * res.uav_reward.sum(axis=1)
            disc *= gamma
        ret.append(r)
        done += B
    returns = np.concatenate(ret)
    n = episodes * T
    return {"policy": policy.name, "co_located": co / n, "same_heading": same / n,
            "wasted_stays": wasted / (n * world.n_uavs), "mean_return": float(returns.mean()),
            "ci95": float(1.96 * returns.std(ddof=1) / math.sqrt(episodes)), "episodes": episodes, "horizon": T}


# ------------------------------------------------------------------------------------------ builders
# registry builders: ``build(world, gamma, settings) -> (policy, detail)`` (cw_marl.registry)
def _unavailable(msg: str) -> Exception:
    from cw_marl.policies.base import PolicyUnavailableError

    return PolicyUnavailableError(msg)


def build_myopic_coordinated(world, gamma, settings):
    return CoordinatedRule("myopic", gamma, coordinated=True), "no two UAVs head for one user"


def build_whittle_coordinated(world, gamma, settings):
    return CoordinatedRule("whittle", gamma, coordinated=True), "no two UAVs head for one user"


def build_round_robin_coordinated(world, gamma, settings):
    return CoordinatedRule("round_robin", coordinated=True), "tie=low, no two UAVs head for one user"


def best_coordinated_threshold(world, gamma: float, k_max: int = 12, episodes: int = 2000, seed: int = 0):
    """The coordinated round-robin threshold rule with the best ``k_th`` in ``0..k_max`` and tie-break
    (Monte Carlo on one seed, as :func:`cw_marl.policies.search.best_round_robin_threshold`)."""
    from cw_marl.evaluate import evaluate

    best, best_v = None, -np.inf
    for tie in ("low", "high"):
        for k in range(k_max + 1):
            pol = CoordinatedRule("round_robin", coordinated=True, k_th=k, tie_break=tie,
                                  name="threshold_coordinated")
            v = evaluate(world, pol, gamma, episodes=episodes, seed=seed).mean_return
            if v > best_v:
                best, best_v = pol, v
    return best, best_v


def build_threshold_coordinated(world, gamma, settings):
    pol, _ = best_coordinated_threshold(world, gamma, episodes=settings.search_episodes, seed=settings.seed + 1)
    return pol, f"k_th={pol.k_th}, tie={pol.tie_break}, no two UAVs head for one user"


def build_partition(world, gamma, settings):
    part = partition(world)
    sizes = np.bincount(part, minlength=world.n_uavs).tolist()
    return Partition(), f"round robin inside parts of {sizes} users"


def build_spaced_round_robin(world, gamma, settings):
    if world.topology.name != "ring":
        raise _unavailable(f"needs a ring (topology {world.topology.name!r})")
    return SpacedRoundRobin(), "one way round, never onto a claimed user"


def build_team_optimal(world, gamma, settings):
    """The exact team optimum (shared observations) of a fleet, solved at the team cap rule."""
    from cw_marl.solvers.team_value_iteration import TEAM_CAP_ERROR, check_team_solvable, solve_team, team_memory_cap

    max_users = getattr(settings, "max_exact_users", 5)
    if world.n_users > max_users:
        raise _unavailable(f"not solved: N > {max_users} (raise --max-exact-users)")
    K = team_memory_cap(world, TEAM_CAP_ERROR)
    shared = world if world.share_observations else _shared(world)
    try:
        check_team_solvable(shared, K)
    except ValueError as exc:
        raise _unavailable(f"not solved: {exc}") from None
    sol = solve_team(shared, gamma, K, tolerance=1e-7, evaluation_sweeps=5)
    where = "" if world.share_observations else ", centralised (merged memories)"
    return TeamOptimal(sol), f"team value iteration, K={K}, V={sol.value_stationary():.4f}{where}"


def _shared(world):
    from dataclasses import replace

    return replace(world, share_observations=True)


def collision_table(worlds, gamma: float, episodes: int = 2000, seed: int = 0) -> list[dict]:
    """:func:`collisions` of every independent single-UAV rule and its coordinated twin on each world."""
    rows = []
    for w in worlds:
        for rule in RULES:
            for coordinated in (False, True):
                pol = CoordinatedRule(rule, gamma, coordinated=coordinated)
                row = collisions(w, pol, gamma, episodes=episodes, seed=seed)
                rows.append({"n_users": w.n_users, "n_uavs": w.n_uavs, "share_observations": w.share_observations,
                             **row})
    return rows


def main(argv=None) -> int:
    """``python -m cw_marl.policies.fleet --n-users 4,5 --n-uavs 2 [--share-observations]``: how often the
    independent single-UAV rules put two UAVs on one user, beside their coordinated twins (JSON lines)."""
    import argparse
    import json

    from cw_marl.model.config import make_world

    ap = argparse.ArgumentParser(prog="python -m cw_marl.policies.fleet", description=main.__doc__)
    ap.add_argument("--n-users", default="4,5")
    ap.add_argument("--n-uavs", default="2")
    ap.add_argument("--p", type=float, default=0.2)
    ap.add_argument("--q", type=float, default=0.8)
    ap.add_argument("--travel-slots", type=int, default=2)
    ap.add_argument("--gamma", type=float, default=0.9)
    ap.add_argument("--share-observations", action="store_true")
    ap.add_argument("--episodes", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    try:
        worlds = [make_world("ring", int(n), args.travel_slots, args.p, args.q, n_uavs=int(m),
                             share_observations=args.share_observations)
                  for n in args.n_users.split(",") for m in args.n_uavs.split(",")]
    except ValueError as exc:
        print(f"python -m cw_marl.policies.fleet: error: {exc}", file=__import__("sys").stderr)
        return 2
    for row in collision_table(worlds, args.gamma, args.episodes, args.seed):
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
