"""Every policy by name: how to build it on a world, and what building it needs.

``cw-marl compare``, sweeps (``method = [...]``), ``cw-marl inspect --policy``, ``evaluate --vs-optimal``
and the figures all build policies here, so a name means the same policy everywhere.

**Registering a policy is one entry** in :data:`REGISTRY` below (in table order)::

    PolicySpec("planner", "cw_marl.policies.planner:build_planner", needs=("solve",),
               summary="one line for --help and docs/baselines.md"),

``build`` is a function, or ``"module:function"`` imported on first use (so this module stays light and
a new policy needs no import here). It is called as ``build(world, gamma, settings)`` with a
:class:`PolicySettings` and returns ``(policy, detail)``: a :class:`~cw_marl.policies.base.BatchedPolicy`
and a short string for the table's detail column. Where the policy cannot run on this world (too many
users for the solver, several UAVs for a one-UAV rule, no checkpoint ...) it raises
:class:`PolicyUnavailableError` with the reason, which goes into the table instead of a number.
``needs`` says what building costs (``solve``: the exact solver, ``search``: a Monte Carlo search,
``train``: a learner, ``load``: a checkpoint; empty: nothing), and ``compare_default`` whether the name
is in ``cw-marl compare``'s default table (the docs/RESULTS.md tables list exactly those).
A policy that ``needs`` ``load`` is taken from a file (``inspect --model``), not by name.

The optimum as a policy has one home, :func:`optimal_policy`, with one memory-cap rule
(:data:`OPTIMAL_CAP_ERROR`).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from cw_marl.model.config import WorldConfig
from cw_marl.model.validation import ConfigError
from cw_marl.policies.base import DEFAULT_MAX_EXACT_USERS, PolicySettings, PolicyUnavailableError

NEEDS = ("solve", "search", "train", "load")
#: Q-tables up to this many entries are trained on the spot (the memory cap is lowered to fit).
TABULAR_ENTRY_LIMIT = 3_000_000
#: The one memory-cap rule of :func:`optimal_policy`: the smallest cap ``K`` whose belief error
#: ``max_i |q_i - p_i|^K`` (``cap_error``, eq. 3 truncated at ``K``) is at most this.
#:
#: Why 3e-3 and not the 1e-3 ``evaluate --vs-optimal`` used: every optimum in docs/RESULTS.md (the compare
#: tables, the DQN section) was solved at 3e-3, and the tighter cap moves the optimum far less than any
#: Monte Carlo CI we report (about 0.02 at 20,000 episodes): ring N = 4, p = 0.2, q = 0.8, n = 2 gives
#: V = 5.33241 at K = 12 (3e-3) and 5.33237 at K = 14 (1e-3) (``cw-marl solve --topology ring --n-users 4
#: --memory-cap 12``, then ``--memory-cap 14``; tests/test_policies.py checks the same on N = 3), while the
#: state count grows as ``(2K - 1)^(N - 1)``: at N = 5 the 1e-3 cap has 1.9x the states of the 3e-3 one.
#: The cap is never lowered to fit: a world whose capped MDP is over the solver's state budget has no
#: optimum row (a silently looser cap would be a different problem).
OPTIMAL_CAP_ERROR = 3e-3


#: the fields of :class:`PolicySettings` a sweep file's ``[evaluate]`` table may set
SWEEP_SETTINGS = ("episodes", "search_episodes", "tabular_updates", "max_exact_users", "train", "train_minutes")

Build = Callable[[WorldConfig, float, PolicySettings], tuple]


@dataclass(frozen=True)
class PolicySpec:
    name: str
    build: Build | str
    needs: tuple[str, ...] = ()
    summary: str = ""
    compare_default: bool = False

    def builder(self) -> Build:
        if callable(self.build):
            return self.build
        module, _, func = self.build.partition(":")
        return getattr(importlib.import_module(module), func)


# ------------------------------------------------------------------------------------ the optimum
def optimal_cap(world: WorldConfig, max_users: int = DEFAULT_MAX_EXACT_USERS, state_budget: float | None = None
                ) -> int:
    """The memory cap of :func:`optimal_policy` on ``world`` (:data:`OPTIMAL_CAP_ERROR`), or
    :class:`PolicyUnavailableError` where the exact solver is not run on it: more users than ``max_users``,
    or more belief states than ``state_budget`` (default the solver's, 3e7: about 1 GiB here)."""
    from cw_marl.solvers.api import DEFAULT_STATE_BUDGET
    from cw_marl.solvers.belief_mdp import memory_cap_for
    from cw_marl.solvers.memory import belief_state_count

    if world.n_uavs != 1:
        raise PolicyUnavailableError(f"not solved: the exact solver drives one UAV (n_uavs = {world.n_uavs})")
    if world.n_users > max_users:
        raise PolicyUnavailableError(f"not solved: N > {max_users} (raise --max-exact-users, up to 8)")
    budget = DEFAULT_STATE_BUDGET if state_budget is None else state_budget
    K = memory_cap_for(world, OPTIMAL_CAP_ERROR)
    states = belief_state_count(world.n_users, K)
    if states > budget:
        raise PolicyUnavailableError(f"not solved: {states:,} states at K={K} (cap error {OPTIMAL_CAP_ERROR}), over "
                                     f"the budget of {budget:,.0f} (raise it with --state-budget)")
    return K


def optimal_policy(world: WorldConfig, gamma: float, max_users: int = DEFAULT_MAX_EXACT_USERS,
                   state_budget: float | None = None):
    """The exact optimum as a batched policy: ``(TablePolicy, BeliefMDPSolution)``, value iteration to
    1e-7 at :func:`optimal_cap`. The one place the optimum is built (compare, sweeps, inspect,
    ``evaluate --vs-optimal`` and the figures)."""
    from cw_marl.policies.optimal import TablePolicy
    from cw_marl.solvers.value_iteration import solve

    if world.horizon is not None or world.has_battery:  # value iteration's MDP has neither
        raise PolicyUnavailableError("not solved: value iteration is the endless mission without a battery (a "
                                     "battery world: battery_optimal_policy; a finite mission: cw-marl solve "
                                     "--horizon)")
    sol = solve(world, gamma, optimal_cap(world, max_users, state_budget), tolerance=1e-7)
    return TablePolicy(sol), sol


def battery_optimal_policy(world: WorldConfig, gamma: float, max_users: int = DEFAULT_MAX_EXACT_USERS):
    """The exact optimum of a battery world as a policy: ``(BatteryTablePolicy, BatterySolution)``, battery
    value iteration to 1e-7 at :func:`optimal_cap` (:mod:`cw_marl.solvers.battery`: at most 4 users)."""
    from cw_marl.policies.battery import BatteryTablePolicy
    from cw_marl.solvers.battery import MAX_BATTERY_USERS, solve_battery

    if world.horizon is not None:
        raise PolicyUnavailableError("not solved as a policy: a finite mission's optimum depends on the slots left "
                                     "(its value: cw-marl solve --horizon)")
    if world.n_users > MAX_BATTERY_USERS:
        raise PolicyUnavailableError(f"not solved: the battery solver holds N <= {MAX_BATTERY_USERS}")
    sol = solve_battery(world, gamma, optimal_cap(world, max_users), tolerance=1e-7)
    return BatteryTablePolicy(sol), sol


def _optimal(world, gamma, s):
    if world.has_battery or world.horizon is not None:
        if world.n_uavs > 1:
            raise PolicyUnavailableError("not solved: the battery and mission solvers drive one UAV")
        if not world.has_battery:
            raise PolicyUnavailableError("not solved as a policy: a finite mission's optimum depends on the slots "
                                         "left (its value: cw-marl solve --horizon)")
        pol, sol = battery_optimal_policy(world, gamma, s.max_exact_users)
        return pol, f"battery value iteration, K={sol.memory_cap}, V={sol.value_stationary():.4f}"
    if world.n_uavs > 1:  # a fleet: the exact team optimum with one shared memory (issue 15)
        from cw_marl.policies.fleet import build_team_optimal

        return build_team_optimal(world, gamma, s)
    pol, sol = optimal_policy(world, gamma, s.max_exact_users)
    return pol, f"value iteration, K={sol.memory_cap}, V={sol.value_stationary():.4f}"


# ---------------------------------------------------------------------------------- other builders
def _threshold(world, gamma, s):
    from cw_marl.policies.search import best_round_robin_threshold

    pol, _ = best_round_robin_threshold(world, gamma, episodes=s.search_episodes, seed=s.seed + 1)
    return pol, f"k_th={pol.k_th}, tie={pol.tie_break}"


def tabular_cap(world: WorldConfig) -> int | None:
    """Largest memory cap ``K <= 12`` whose Q-table has at most :data:`TABULAR_ENTRY_LIMIT` entries."""
    from cw_marl.learners.tabular import table_entries

    n_min = int(world.topology.travel.max()) + 1
    for K in range(12, n_min - 1, -1):
        if world.n_uavs == 1 and table_entries(world, K) <= TABULAR_ENTRY_LIMIT:
            return K
    return None


def _tabular_q(world, gamma, s):
    from cw_marl.learners.tabular import TabularConfig, TabularQLearner
    from cw_marl.learners.tabular_policy import TabularPolicy

    if world.n_uavs != 1:
        raise PolicyUnavailableError(f"Algorithm 1 learns one UAV's table (n_uavs = {world.n_uavs})")
    K = tabular_cap(world)
    if K is None:
        raise PolicyUnavailableError(f"no Q-table: over {TABULAR_ENTRY_LIMIT:,} entries at the smallest memory cap")
    learner = TabularQLearner(world, TabularConfig(gamma=gamma, memory_cap=K, seed=s.seed))
    learner.train(s.tabular_updates)
    return TabularPolicy(world, learner.greedy(), K), f"K={K}, {s.tabular_updates:.2g} updates"


def train_dqn(world: WorldConfig, gamma: float, s: PolicySettings, run: str | None = None) -> Path:
    """Train the recurrent DQN with the default learner settings for ``train_minutes`` in a run folder of its
    own, ``logs/runs/<run>-<time>/`` (``run`` defaults to ``compare_<world label>``), and return that run's
    ``best.pt``. Nothing is written to ``models_dir``: ``cw-marl promote RUN`` publishes it."""
    from cw_marl.learners.dqn import DQNConfig
    from cw_marl.learners.dqn_train import train
    from cw_marl.model.config import make_world
    from cw_marl.model.worlds import world_label

    cfg = DQNConfig(gamma=gamma)
    train_world = make_world(**{**world.env_kwargs(), "obs_mode": "local", "max_slots": cfg.max_slots})
    res = train(train_world, cfg, run or f"compare_{world_label(world)}", minutes=s.train_minutes,
                progress=s.progress, reference=False)
    return res.model_path


def _learned(kind: str, trainer: str):
    """The builder of a learned policy (``dqn``, ``fleet_dqn``): ``settings.dqn_model`` if it holds this
    kind, else the checkpoint of this world in ``settings.models_dir`` (:func:`cw_marl.checkpoints.find`),
    else, with ``settings.train``, a fresh run of ``settings.train_minutes`` (``trainer``, a function of this
    module)."""

    def build(world, gamma, s):
        from cw_marl import checkpoints

        if kind == "fleet_dqn" and world.n_uavs < 2:
            raise PolicyUnavailableError("the learned fleet needs n_uavs >= 2 (one UAV: dqn)")
        path = s.dqn_model
        if path is not None and checkpoints.format_of(path).kind != kind:
            path = None
        path = path or checkpoints.find(world, gamma, s.models_dir, kind)
        if path is None and s.train:
            path = globals()[trainer](world, gamma, s)
        if path is None:
            raise PolicyUnavailableError(f"no checkpoint in {s.models_dir}/ for this world (pass --train to train "
                                         f"one)")
        return checkpoints.load(path).batched, str(path)

    return build


def train_fleet(world: WorldConfig, gamma: float, s: PolicySettings) -> Path:
    """:func:`train_dqn` for a fleet: the fleet learner's defaults, ``train_minutes``, its run's ``best.pt``."""
    from cw_marl.learners.fleet_dqn import FleetDQNConfig
    from cw_marl.learners.fleet_train import train_fleet as train

    name = f"fleet_{world.topology.name}{world.n_users}_m{world.n_uavs}"
    return train(world, FleetDQNConfig(gamma=gamma), name, minutes=s.train_minutes).model_path


def _simple(make: Callable[[WorldConfig, float, PolicySettings], object], detail: str = "") -> Build:
    def build(world, gamma, s):
        return make(world, gamma, s), detail

    return build


def _always_stay(world, gamma, s):
    from cw_marl.policies.baselines import AlwaysStay

    return AlwaysStay()


def _always_move(world, gamma, s):
    from cw_marl.policies.baselines import AlwaysMove

    return AlwaysMove()


def _round_robin(world, gamma, s):
    from cw_marl.policies.baselines import RoundRobin

    return RoundRobin(k_th=0, tie_break="low")


def _myopic(world, gamma, s):
    from cw_marl.policies.index import Myopic

    return Myopic(gamma)


def _whittle(world, gamma, s):
    from cw_marl.policies.index import Whittle

    return Whittle(gamma)


def _head_for_best(world, gamma, s):
    from cw_marl.policies.baselines import HeadForBest

    return HeadForBest(gamma)


def _planner_dqn(world, gamma, s):
    """The rollout planner whose base is this world's DQN checkpoint (one-step improvement on the learner)."""
    from cw_marl.policies.planner import RolloutPlanner, decision_latency

    dqn, detail = make_policy("dqn", world, gamma, s)
    planner = RolloutPlanner(world, gamma, dqn, seed=s.seed)
    latency = decision_latency(RolloutPlanner(world, gamma, make_policy("dqn", world, gamma, s)[0], seed=s.seed + 2))
    return planner, (f"rollout of the dqn ({detail}), {planner.rollouts} rollouts x {planner.horizon} slots, "
                     f"{latency * 1e3:.1f} ms/decision (B=1)")


#: the shipped universal network (``train/universal.py``): one belief network for any world
UNIVERSAL_MODEL = "universal.pt"


def _universal(world, gamma, s):
    """The shipped universal network (models/universal.pt) on this world, acting for ``gamma``, untrained
    here; a one-line warning where the world lies outside its trained range."""
    from cw_marl import checkpoints

    if world.n_uavs != 1:
        raise PolicyUnavailableError(f"the universal network drives one UAV (n_uavs = {world.n_uavs})")
    if world.has_battery or world.horizon is not None:
        raise PolicyUnavailableError("the universal network reads no battery or mission (the belief network)")
    path = checkpoints.shipped_models() / UNIVERSAL_MODEL
    if not path.is_file():
        raise PolicyUnavailableError(f"no {path} (train it: python train/universal.py train, then publish)")
    return checkpoints.load(path, world, gamma).batched, f"{UNIVERSAL_MODEL}, zero-shot"


def _random(world, gamma, s):
    from cw_marl.policies.baselines import RandomPolicy

    return RandomPolicy(seed=s.seed)


# ---------------------------------------------------------------------------------------- registry
#: Every policy, in table order. Add one entry to register a new one (see the module docstring).
REGISTRY: dict[str, PolicySpec] = {spec.name: spec for spec in (
    PolicySpec("optimal", _optimal, ("solve",), "the exact optimum: value iteration on the capped belief MDP",
               compare_default=True),
    PolicySpec("threshold", _threshold, ("search",), "round robin that waits until k >= k_th (best k_th searched)",
               compare_default=True),
    PolicySpec("tabular_q", _tabular_q, ("train",), "the greedy table of Algorithm 1 (refined Q-learning)",
               compare_default=True),
    PolicySpec("dqn", _learned("dqn", "train_dqn"), ("load", "train"), "the recurrent DQN checkpoint of this world",
               compare_default=True),
    PolicySpec("always_stay", _simple(_always_stay), (), "never leave the start user", compare_default=True),
    PolicySpec("always_move", _simple(_always_move), (), "fly on after every slot", compare_default=True),
    PolicySpec("round_robin", _simple(_round_robin, "tie=low"), (), "leave an idle user for the one seen longest ago",
               compare_default=True),
    PolicySpec("myopic", _simple(_myopic), (), "the largest expected reward per slot of travel",
               compare_default=True),
    PolicySpec("whittle", _simple(_whittle), (), "the largest Whittle index", compare_default=True),
    PolicySpec("random", _simple(_random), (), "a uniformly random legal action", compare_default=True),
    PolicySpec("planner", "cw_marl.policies.planner:build_planner", ("search",),
               "rollouts of the best baseline from the exact belief, one-decision lookahead (issue 14)"),
    PolicySpec("planner_dqn", _planner_dqn, ("load",),
               "the planner with this world's DQN checkpoint as its base: one-step improvement on the learner"),
    PolicySpec("universal", _universal, (),
               "the shipped universal network (models/universal.pt): any world, no training (issue 32)"),
    PolicySpec("head_for_best", _simple(_head_for_best), (),
               "fly to the user where staying for ever is worth most, and stay (a planner base)"),
    # fleets (issue 15; cw_marl/policies/fleet.py): on a world with n_uavs > 1 the rules above are the
    # independent ones (each UAV on its own memory); these add coordination, parts or spacing
    PolicySpec("threshold_coordinated", "cw_marl.policies.fleet:build_threshold_coordinated", ("search",),
               "threshold with no two UAVs heading for one user (best k_th searched)"),
    PolicySpec("round_robin_coordinated", "cw_marl.policies.fleet:build_round_robin_coordinated", (),
               "round robin with no two UAVs heading for one user"),
    PolicySpec("myopic_coordinated", "cw_marl.policies.fleet:build_myopic_coordinated", (),
               "myopic with no two UAVs heading for one user"),
    PolicySpec("whittle_coordinated", "cw_marl.policies.fleet:build_whittle_coordinated", (),
               "Whittle with no two UAVs heading for one user"),
    PolicySpec("partition", "cw_marl.policies.fleet:build_partition", (),
               "each UAV patrols its own arc or segment, round robin inside it"),
    PolicySpec("fleet_dqn", _learned("fleet_dqn", "train_fleet"), ("load", "train"),
               "the learned fleet: one recurrent Q-network shared by the UAVs, VDN (cw_marl/learners/fleet_dqn.py)"),
    PolicySpec("spaced_round_robin", "cw_marl.policies.fleet:build_spaced_round_robin", (),
               "ring: UAVs evenly spaced, all flying the same way round, never onto a claimed user"),
)}

#: the fleet table of docs/RESULTS.md ("Fleet"): the optimum, the independent rules and the fleet ones
FLEET_POLICIES = ("optimal", "threshold", "threshold_coordinated", "round_robin", "round_robin_coordinated",
                  "myopic", "myopic_coordinated", "whittle", "whittle_coordinated", "partition", "spaced_round_robin",
                  "always_stay", "random")


#: The one mapping of a fleet policy to its single-UAV rule (``cw-marl compare --n-uavs 1,2,3,4``): with one
#: UAV the coordination rule has nobody to yield to, one part is the whole graph and a lone UAV flying one way
#: round from user 0 is round robin with ties to the lower index (the single rules' own tie break), so each of
#: these *is* the named single-UAV rule at M = 1 and its row there is that rule's evaluation: one curve per
#: rule over the fleet size. A name not listed here is its own version at every M (the single-UAV rules are
#: the independent fleet rules at M > 1; the optimum is the single-UAV solver at M = 1, the team one above).
SINGLE_UAV_VERSION: dict[str, str] = {
    "threshold_coordinated": "threshold",
    "round_robin_coordinated": "round_robin",
    "myopic_coordinated": "myopic",
    "whittle_coordinated": "whittle",
    "partition": "round_robin",
    "spaced_round_robin": "round_robin",
}


def version_for(name: str, n_uavs: int) -> str:
    """The registry name that ``name`` stands for on a world of ``n_uavs`` UAVs (:data:`SINGLE_UAV_VERSION`
    at one UAV, ``name`` itself otherwise)."""
    spec(name)
    return SINGLE_UAV_VERSION.get(name, name) if n_uavs == 1 else name


def names() -> tuple[str, ...]:
    """Every registered name, in table order."""
    return tuple(REGISTRY)


def compare_defaults() -> tuple[str, ...]:
    """The names in ``cw-marl compare``'s default table, in table order."""
    return tuple(n for n, spec in REGISTRY.items() if spec.compare_default)


def by_name() -> tuple[str, ...]:
    """Names that can be built from a world alone (not from a checkpoint file): ``inspect --policy``."""
    return tuple(n for n, spec in REGISTRY.items() if "load" not in spec.needs)


def spec(name: str) -> PolicySpec:
    try:
        return REGISTRY[name]
    except KeyError:
        raise ConfigError(f"unknown policy {name!r}; known: {', '.join(REGISTRY)}") from None


def check_names(policies, what: str = "policies") -> tuple[str, ...]:
    """A non-empty tuple of registered names, or a ValueError naming the unknown ones."""
    policies = tuple(policies)
    unknown = [p for p in policies if p not in REGISTRY]
    if unknown or not policies:
        raise ConfigError(f"{what} must be a non-empty subset of {', '.join(REGISTRY)}; got {unknown or 'none'}")
    return policies


def make_policy(name: str, world: WorldConfig, gamma: float, settings: PolicySettings | None = None):
    """The batched policy called ``name`` on ``world`` and a detail string for the table
    (:class:`PolicyUnavailableError` where it cannot run there). On a battery world a policy that does not
    plan with the battery itself runs inside :class:`~cw_marl.policies.battery.ReturnToBase` (margin 0:
    home only when its own action would strand the UAV)."""
    from cw_marl.policies.battery import battery_safe

    built, detail = spec(name).builder()(world, gamma, settings or PolicySettings())
    policy = battery_safe(world, built)
    if policy is not built:
        detail = f"{detail}; returns to base" if detail else "returns to base"
    return policy, detail


def run_policy(name: str, world: WorldConfig, gamma: float, settings: PolicySettings):
    """Build ``name`` and evaluate it on common random numbers from ``settings.seed``:
    ``(Evaluation or None, detail)``; ``None`` with the reason as detail where it is unavailable."""
    from cw_marl.evaluate import evaluate

    try:
        policy, detail = make_policy(name, world, gamma, settings)
    except PolicyUnavailableError as exc:
        return None, str(exc)
    return evaluate(world, policy, gamma, episodes=settings.episodes, seed=settings.seed), detail
