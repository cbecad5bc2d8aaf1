"""A model-based planner: one-decision lookahead with rollouts of a base policy on the batched core.

The planner knows ``p`` and ``q`` and keeps the exact product belief of each user, ``T^k(u)`` from its own
memory (eqs. 2-5, :func:`cw_marl.policies.base.belief`): given the UAV's memory the users are independent,
each active with its belief. At each decision over an idle user it scores every legal action ``a`` (stay or
fly to a neighbour) by Monte Carlo: ``rollouts`` copies of the world are drawn from the belief, the UAV
takes ``a``, then follows the base policy for ``horizon`` slots, and the discounted returns (eq. 12 at
decision level) are compared in pairs with the base policy's own action: it deviates from the base only to
an action whose mean advantage exceeds ``margin`` standard errors (the best such one).

Simulation is the dynamics core itself (:class:`cw_marl.core.BatchedCore`, ``step_decision``): a core is
built on the same world, reset with user states sampled from the belief, and given the UAV's position and
memory. The candidate actions of one decision share their sampled users and random streams (common random
numbers), so their comparison is not blurred by sampling noise. Rollout with the exact expectation never
does worse than its base policy (Bertsekas, "Rollout algorithms"); here the expectation is sampled and the
horizon truncated, so that holds up to the Monte Carlo and truncation errors.

The base may have memory (a recurrent checkpoint, registry policy ``planner_dqn``): it then implements
``fork(rows, repeats)`` (its memory of ``rows``, each repeated, for the rollouts, taken before it sees the
decision) and ``took(actions, position, deciding)`` (the decision actually taken), and the planner is one-step
policy improvement on the learner. Bases searched by :func:`best_base`: :data:`BASE_CANDIDATES`, among them
``head_for_best`` (fly to the user where staying for ever is worth most, and stay).

Over an active user it stays without planning (Lemma 1; value iteration confirms it on rings and lines,
``tests/test_solver_oracle.py``); ``stay_if_active=False`` plans there too.

A battery world (docs/model.md, "A battery and a charging base"): the candidates are the legal actions of
the core's mask, landing at the base included; the simulated copies carry the UAV's battery; the base runs
inside the return-to-base rule (:class:`cw_marl.policies.battery.ReturnToBase`) where it does not plan with
the battery itself, and where the planner does not plan (over an active user, one legal action, a recharge)
it takes the base's action. A finite mission (``horizon``): no reward after its end counts in a rollout.
"""

from __future__ import annotations

import math
import time

import numpy as np

from cw_marl.core import BatchedCore
from cw_marl.model.config import WorldConfig
from cw_marl.model.validation import check_int, check_real
from cw_marl.policies.base import BatchedPolicy, belief
from cw_marl.policies.battery import battery_safe


def _has_memory(base) -> bool:
    """A base with memory implements ``fork`` and ``took`` (module docstring)."""
    return hasattr(base, "fork")


def default_horizon(gamma: float, tail: float = 0.02) -> int:
    """Slots after which ``gamma^T < tail`` (at most 400): the rollouts' truncation."""
    return min(400, int(math.ceil(math.log(tail) / math.log(gamma))))


class RolloutPlanner:
    """One-decision lookahead over a base policy's rollouts (see the module docstring); one UAV."""

    name = "planner"
    respects_battery = True  # its candidates are the core's mask; its base runs inside ReturnToBase

    def __init__(self, world: WorldConfig, gamma: float, base: BatchedPolicy, rollouts: int = 64,
                 horizon: int | None = None, seed: int = 0, stay_if_active: bool = True,
                 margin: float = 2.0, max_sim_copies: int = 200_000):
        if world.n_uavs != 1:
            raise ValueError(f"n_uavs must be 1 for the planner (got {world.n_uavs}): it plans one UAV's decisions")
        self.world = world
        self.gamma = check_real("gamma", gamma, 0.0, 1.0, low_open=True, high_open=True)
        self.base = base
        self.rollouts = check_int("rollouts", rollouts, 1)
        self.horizon = check_int("horizon", horizon if horizon is not None else default_horizon(gamma), 1)
        self.stay_if_active = bool(stay_if_active)
        self.margin = check_real("margin", margin, 0.0, 1e3)
        self.max_sim_copies = check_int("max_sim_copies", max_sim_copies, 1)
        self._rng = np.random.default_rng(seed)
        self.decisions = 0
        self.planning_seconds = 0.0

    def reset(self, core: BatchedCore) -> None:
        if core.world.n_users != self.world.n_users or core.world.n_uavs != 1:
            raise ValueError("the planner was built for another world (number of users or UAVs)")
        self.base.reset(core)

    # ----------------------------------------------------------------------------- planning
    def sample_users(self, core: BatchedCore, rows: np.ndarray) -> np.ndarray:
        """``[D, R, N]`` int8 user states drawn from the UAV's exact product belief (eqs. 2-5): given its
        memory the users are independent, user ``i`` active with ``T_i^k(u)``; the covered user's belief is
        its observed state."""
        b = belief(core)[rows, 0, :]  # [D, N]
        return (self._rng.random((rows.size, self.rollouts, b.shape[1])) < b[:, None, :]).astype(np.int8)

    def action_values(self, core: BatchedCore, rows: np.ndarray, base: BatchedPolicy | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
        """``(targets [D, A], returns [D, A, R])`` for the copies ``rows`` of ``core`` (all hovering):
        the candidate targets (index 0 = stay; padding repeats stay and gets ``-inf``) and each one's
        rollout returns (rollout ``r`` of every candidate shares its users and streams). ``base``: the
        policy the rollouts follow (default the planner's; a base with memory passes its fork, made
        before it saw this decision)."""
        topo = self.world.topology
        pos = core.position[rows, 0]
        targets = topo.action_targets[pos]  # [D, A]
        illegal = None
        if self.world.has_battery:  # landing is a candidate; actions the battery forbids are not
            targets = np.concatenate([targets, np.full((targets.shape[0], 1), self.world.land_action)], axis=1)
            legal = np.take_along_axis(core.action_mask()[rows, 0], targets, axis=1).astype(bool)
            illegal = ~legal
        D, A = targets.shape
        R = self.rollouts
        N = self.world.n_users
        users = self.sample_users(core, rows)
        S = D * A * R
        sim = BatchedCore(self.world, S, self._rng)
        sim.reset(user_state=np.broadcast_to(users[:, None], (D, A, R, N)).reshape(S, N))
        # common random numbers: every candidate action of a decision sees the same streams
        streams = sim.stream.reshape(D, A, R)
        streams[:] = streams[:, :1, :]

        def tile(x: np.ndarray) -> np.ndarray:
            return np.broadcast_to(x[:, None, None], (D, A, R) + x.shape[1:]).reshape((S,) + x.shape[1:])

        sim.position[:] = tile(core.position[rows])
        sim.origin[:] = sim.position
        sim.remaining[:] = 0
        sim.edge_slots[:] = 0
        sim.last_seen[:] = tile(core.last_seen[rows])
        sim.k_since_seen[:] = tile(core.k_since_seen[rows])
        sim.covered[:] = tile(core.covered[rows])
        sim.slot[:] = tile(core.slot[rows])
        sim.battery[:] = tile(core.battery[rows])
        end = self.world.horizon if self.world.horizon is not None else np.iinfo(np.int64).max
        simulated = targets  # an illegal candidate is simulated as the first legal one, and scores -inf
        if illegal is not None:
            simulated = np.where(illegal, targets[np.arange(D), np.argmax(~illegal, axis=1)][:, None], targets)
        first = np.broadcast_to(simulated[:, :, None], (D, A, R)).reshape(S, 1)
        ret = np.zeros(S)
        discount = np.ones(S)
        elapsed = np.zeros(S, dtype=np.int64)
        action = first
        # a base with memory (a recurrent checkpoint) continues from each row's real history; it sees the
        # first decision (its memory moves) but the candidate is what is taken
        if base is None:
            base = self.base.fork(rows, A * R) if _has_memory(self.base) else self.base
        if _has_memory(base):
            base.act(sim)
            base.took(first[:, 0], sim.position[:, 0], np.ones(S, dtype=bool))
        while True:
            before = sim.slot < end  # a finite mission: nothing after its end counts
            r, slots = sim.step_decision(action)
            live = (elapsed < self.horizon) & before
            ret += np.where(live, discount * r, 0.0)
            discount *= self.gamma ** slots
            elapsed += slots
            if elapsed.min() >= self.horizon:
                break
            action = base.act(sim)
        returns = ret.reshape(D, A, R)
        duplicate = (np.arange(A)[None, :] > 0) & (targets == pos[:, None])
        if illegal is not None:
            duplicate |= illegal
        return targets, np.where(duplicate[..., None], -np.inf, returns)

    def choose(self, targets: np.ndarray, returns: np.ndarray, base_target: np.ndarray) -> np.ndarray:
        """The base policy's target unless another candidate beats it on the paired rollouts by more than
        ``margin`` standard errors (then the best such candidate): sampled rollouts with a small ``R`` are
        noisy, and a rollout only improves on its base where the estimate is trusted."""
        D, A, R = returns.shape
        i = np.arange(D)
        base_idx = np.argmax(targets == base_target[:, None], axis=1)
        diff = returns - returns[i, base_idx][:, None, :]  # paired: same users and streams
        with np.errstate(invalid="ignore"):
            mean = diff.mean(axis=2)
            se = diff.std(axis=2, ddof=1) / math.sqrt(R) if R > 1 else np.zeros_like(mean)
        better = np.isfinite(mean) & (mean > self.margin * se) & (mean > 0)
        score = np.where(better, mean, -np.inf)
        best = np.argmax(score, axis=1)
        pick = np.where(better[i, best], best, base_idx)
        return targets[i, pick]

    def act(self, core: BatchedCore) -> np.ndarray:
        t0 = time.perf_counter()
        out = core.position.copy()
        hovering = core.remaining[:, 0] == 0
        plan = hovering & ((core.covered[:, 0] == 0) if self.stay_if_active else True)
        if self.world.has_battery:  # the battery's mask (landing included) decides what there is to plan
            plan &= core.action_mask()[:, 0].sum(axis=1) > 1
        else:
            plan &= core.world.topology.stay_or_neighbour[core.position[:, 0]].sum(axis=1) > 1
        rows = np.flatnonzero(plan)
        A = self.world.topology.action_targets.shape[1]
        per_chunk = max(1, self.max_sim_copies // (A * self.rollouts))
        chunks = [rows[lo:lo + per_chunk] for lo in range(0, rows.size, per_chunk)]
        # a base with memory: fork it for the rollouts before it sees this slot, and let it see every slot
        stateful = _has_memory(self.base)
        forks = [self.base.fork(c, A * self.rollouts) if stateful else self.base for c in chunks]
        battery = self.world.has_battery
        base_action = self.base.act(core)[:, 0] if (rows.size or stateful or battery) else None
        if battery:  # where it does not plan, the base's (battery-safe) action: a recharge, the way home ...
            out[:, 0] = base_action
        for chunk, base in zip(chunks, forks, strict=True):
            targets, returns = self.action_values(core, chunk, base)
            out[chunk, 0] = self.choose(targets, returns, base_action[chunk])
        if stateful:
            self.base.took(out[:, 0], core.position[:, 0], hovering)
        self.decisions += int(rows.size)
        self.planning_seconds += time.perf_counter() - t0
        return out


def decision_latency(planner: RolloutPlanner, decisions: int = 20, seed: int = 0) -> float:
    """Median seconds of one planned decision for a single environment (``B = 1``): the planner's
    per-decision latency as a service would see it."""
    core = BatchedCore(planner.world, 1, np.random.default_rng(seed))
    planner.reset(core)
    times = []
    for _ in range(50 * decisions):
        t0 = time.perf_counter()
        before = planner.decisions
        action = planner.act(core)
        if planner.decisions > before:
            times.append(time.perf_counter() - t0)
            if len(times) >= decisions:
                break
        core.step(action)
    return float(np.median(times)) if times else 0.0


BASE_CANDIDATES = ("whittle", "myopic", "round_robin", "round_robin_high", "always_stay", "head_for_best")


def base_candidate(name: str, gamma: float) -> BatchedPolicy:
    from cw_marl.policies.baselines import AlwaysStay, HeadForBest, RoundRobin
    from cw_marl.policies.index import Myopic, Whittle

    if name == "whittle":
        return Whittle(gamma)
    if name == "myopic":
        return Myopic(gamma)
    if name == "round_robin":
        return RoundRobin(tie_break="low")
    if name == "round_robin_high":
        return RoundRobin(tie_break="high")
    if name == "always_stay":
        return AlwaysStay()
    if name == "head_for_best":
        return HeadForBest(gamma)
    raise ValueError(f"base must be one of {', '.join(BASE_CANDIDATES)}, got {name!r}")


def best_base(world: WorldConfig, gamma: float, episodes: int, seed: int) -> tuple[str, BatchedPolicy, float]:
    """The best stateless baseline on ``world`` by Monte Carlo return (common random numbers on ``seed``);
    on a battery world each inside the return-to-base rule."""
    from cw_marl.evaluate import evaluate

    best = None
    for name in BASE_CANDIDATES:
        pol = battery_safe(world, base_candidate(name, gamma))
        v = evaluate(world, pol, gamma, episodes=episodes, seed=seed).mean_return
        if best is None or v > best[2]:
            best = (name, pol, v)
    return best


def build_planner(world: WorldConfig, gamma: float, settings) -> tuple[RolloutPlanner, str]:
    """Registry builder: the rollout planner over the best baseline (searched on ``settings.seed + 1``),
    with its single-environment decision latency in the detail string."""
    from cw_marl.policies.base import PolicyUnavailableError

    if world.n_uavs != 1:
        raise PolicyUnavailableError(f"the planner plans one UAV (n_uavs = {world.n_uavs})")
    name, base, _ = best_base(world, gamma, settings.search_episodes, settings.seed + 1)
    planner = RolloutPlanner(world, gamma, base, seed=settings.seed)
    latency = decision_latency(RolloutPlanner(world, gamma, battery_safe(world, base_candidate(name, gamma)),
                                              seed=settings.seed + 2))
    return planner, (f"rollout of {name}, {planner.rollouts} rollouts x {planner.horizon} slots, "
                     f"{latency * 1e3:.1f} ms/decision (B=1)")
