"""``cw-marl compare``: every policy on the same worlds, on common random numbers, in one table.

For each world (a topology at one user count) every policy is evaluated from the standard start with
the same evaluation seed, so all policies see the same user trajectories and differences are paired.
Policies that cannot run on a world (the optimum past the exact solver's size, a Q-table that does not
fit, a DQN with no checkpoint for that world) get a row saying why instead of a number.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cw_marl import registry
from cw_marl.evaluate import Evaluation, paired_ratio
from cw_marl.model.config import WorldConfig, with_mission
from cw_marl.model.validation import ConfigError
from cw_marl.model.worlds import RING_PATTERNS, RING_USERS, ring_worlds, worlds_for
from cw_marl.models import FOLDER as SHIPPED_MODELS
from cw_marl.registry import PolicySettings, PolicyUnavailableError

__all__ = ["CompareResult", "CompareSettings", "PolicyUnavailableError", "Row", "compare", "markdown_table",
           "versus_optimal", "wide_table", "worlds_for", "write_csv", "write_outputs"]


def _default_policies() -> tuple[str, ...]:
    return registry.compare_defaults()


@dataclass
class CompareSettings(PolicySettings):
    """The defaults of ``cw-marl compare``, in one place: the CLI's flags and a ``--config`` file fall back
    to these (an explicit flag beats the file, the file beats these). What
    :class:`~cw_marl.registry.PolicySettings` holds, the policies in table order, and the worlds
    (:meth:`worlds`) with their discount factor."""

    policies: tuple[str, ...] = field(default_factory=_default_policies)
    topology: str = "ring"
    n_users: tuple[int, ...] = ()                 # user counts; two_user: always 2; graph, grid: the graph's
    travel_slots: int | list[int] | None = None   # None: the topology's default (2; geometric: 4)
    edges: str | list | None = None               # graph: an edge file or a list of (i, j[, travel_slots])
    graph_seed: int | None = None                 # geometric: the graph's seed (default 0)
    grid: str | list[int] | None = None           # grid: "ROWSxCOLS" or [rows, cols]
    p: float | list[float] = 0.2
    q: float | list[float] = 0.8
    reward: float = 1.0
    n_uavs: int | tuple[int, ...] = 1             # a fleet size, or a list: one world per (N, M)
    share_observations: bool = False              # a fleet's one team memory (docs/model.md, "Several UAVs")
    repeat: bool = False                          # repeat p / q lists cyclically to each user count
    horizon: int | None = None                    # a finite mission of this many slots (None: endless)
    battery_slots: int | tuple[int, ...] | None = None   # a battery, or a list: one world per battery size
    base: int | None = None                       # the charging pad's user (default 0)
    recharge_slots: int | None = None             # a recharge's slots (default 5)
    gamma: float = 0.9
    out: Path = Path("logs/compare")

    def validated(self) -> CompareSettings:
        from cw_marl.model.validation import check_real

        super().validated()
        self.policies = registry.check_names(self.policies)
        check_real("gamma", self.gamma, 0.0, 1.0, low_open=True, high_open=True)
        if not isinstance(self.repeat, bool):
            raise ConfigError(f"repeat must be true or false, got {self.repeat!r}")
        if not isinstance(self.share_observations, bool):
            raise ConfigError(f"share_observations must be true or false, got {self.share_observations!r}")
        if not isinstance(self.n_uavs, int) and not self.n_uavs:
            raise ConfigError("n_uavs: give one or more fleet sizes, e.g. --n-uavs 1,2,3,4")
        if isinstance(self.battery_slots, tuple) and not self.battery_slots:
            raise ConfigError("battery_slots: give one or more battery sizes, e.g. --battery-slots 20,40,80")
        return self

    def battery_sizes(self) -> tuple[int | None, ...]:
        """The battery sizes asked for (None: no battery)."""
        b = self.battery_slots
        return b if isinstance(b, tuple) else (b,)

    def fleet_sizes(self) -> tuple[int, ...]:
        """The fleet sizes asked for (one or several)."""
        return (self.n_uavs,) if isinstance(self.n_uavs, int) else tuple(self.n_uavs)

    def worlds(self) -> list[WorldConfig]:
        """One world per user count and fleet size (``ValueError`` naming ``n_users`` where none is given)."""
        if self.topology == "two_user":
            n_users = [2]
        elif not self.n_users and self.topology in ("graph", "grid"):
            n_users = [None]  # the edge file's or the grid's own users
        else:
            n_users = list(self.n_users)
        if not n_users:
            raise ConfigError("n_users: give one or more user counts, e.g. --n-users 3,4,5")
        plain = worlds_for(self.topology, n_users, self.travel_slots, self.p, self.q, self.reward,
                           repeat=bool(self.repeat), n_uavs=self.n_uavs, share_observations=self.share_observations,
                           edges=self.edges, graph_seed=self.graph_seed, grid=self.grid)
        return [with_mission(w, self.horizon, b, self.base, self.recharge_slots) for w in plain
                for b in self.battery_sizes()]


@dataclass
class Row:
    topology: str
    n_users: int
    policy: str
    mean_return: float = math.nan
    ci95: float = math.nan
    hit_rate: float = math.nan
    fraction_of_optimal: float = math.nan
    fraction_ci95: float = math.nan
    episodes: int = 0
    detail: str = ""                    # k_th of the threshold rule, the checkpoint, or why there is no number
    n_uavs: int = 1                     # the fleet size M of this row's world
    battery_slots: int | None = None    # this row's world's battery (None: none)

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()}


@dataclass
class CompareResult:
    gamma: float
    settings: CompareSettings
    worlds: list[WorldConfig]
    rows: list[Row] = field(default_factory=list)

    def to_json(self) -> dict:
        return {"gamma": self.gamma, "episodes": self.settings.episodes, "seed": self.settings.seed,
                "worlds": [w.env_kwargs() for w in self.worlds], "rows": [r.to_dict() for r in self.rows]}


#: the keys a ``--config`` file may set (a ``[compare]`` table, or the file's top level)
CONFIG_KEYS = ("topology", "n_users", "travel_slots", "edges", "graph_seed", "grid", "p", "q", "reward", "n_uavs",
               "share_observations", "gamma", "horizon", "battery_slots", "base", "recharge_slots",
               "repeat", "episodes",
               "seed", "policies", "train", "train_minutes", "tabular_updates", "max_exact_users", "search_episodes")


def read_config(path: str | Path) -> dict:
    """The ``[compare]`` table of a TOML file (or its top level), with its keys checked."""
    import tomllib

    try:
        raw = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise ConfigError(f"--config {path}: cannot read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--config {path}: not valid TOML ({exc})") from None
    table = raw.get("compare", raw)
    unknown = sorted(set(table) - set(CONFIG_KEYS))
    if unknown:
        raise ConfigError(f"--config {path}: unknown key(s) {unknown}; known keys: {sorted(CONFIG_KEYS)}")
    return dict(table)


def resolve_settings(explicit: dict, config: dict | None = None) -> CompareSettings:
    """:class:`CompareSettings` from explicit flags (``None`` = not given), a config table and the defaults,
    in that order of precedence: a flag on the command line beats the file, the file beats the defaults."""
    values = {**(config or {}), **{k: v for k, v in explicit.items() if v is not None}}
    if isinstance(values.get("n_users"), int):
        values["n_users"] = (values["n_users"],)
    elif "n_users" in values:
        values["n_users"] = tuple(values["n_users"])
    if isinstance(values.get("policies"), str):
        values["policies"] = tuple(p.strip() for p in values["policies"].split(",") if p.strip())
    for key in ("n_uavs", "battery_slots"):  # a list of one is that one
        if isinstance(values.get(key), (list, tuple)):
            values[key] = tuple(values[key])
            if len(values[key]) == 1:
                values[key] = values[key][0]
    fleets = values.get("n_uavs", 1)
    if "policies" not in values and max(fleets if isinstance(fleets, tuple) else (fleets,), default=1) > 1:
        values["policies"] = registry.FLEET_POLICIES  # a fleet: the fleet table's policies by default
    for k in ("models_dir", "dqn_model", "out"):
        if values.get(k) is not None:
            values[k] = Path(values[k])
    return CompareSettings(**values).validated()


# ------------------------------------------------------------------------------------------------- run
def compare(worlds: Sequence[WorldConfig], gamma: float, settings: CompareSettings | None = None,
            on_step: Callable[[str], None] | None = None) -> CompareResult:
    """Every policy of ``settings.policies`` on every world (built by :mod:`cw_marl.registry`),
    one evaluation seed for all (common random numbers), the paired fraction of the optimum where solved.

    On a one-UAV world a fleet policy is its single-UAV rule (:func:`~cw_marl.registry.version_for`):
    that rule is evaluated once and its numbers fill both rows, so each rule is one curve over the fleet size."""
    s = (settings or CompareSettings()).validated()
    result = CompareResult(gamma, s, list(worlds))
    bar = None
    if s.progress:
        from tqdm import tqdm

        bar = tqdm(total=len(worlds) * len(s.policies), unit="run", desc="compare", disable=None)
    try:
        for world in worlds:
            evals: dict[str, Evaluation] = {}
            runs: dict[str, tuple] = {}            # by the name actually built on this world
            rows = []
            for name in s.policies:
                if bar is not None:
                    bar.set_postfix(N=world.n_users, M=world.n_uavs, policy=name)
                row = Row(world.topology.name, world.n_users, name, n_uavs=world.n_uavs,
                          battery_slots=world.battery_slots)
                built = registry.version_for(name, world.n_uavs)
                if built not in runs:
                    runs[built] = registry.run_policy(built, world, gamma, s)
                ev, row.detail = runs[built]
                if built != name:
                    row.detail = f"= {built} with one UAV; {row.detail}"
                if ev is not None:
                    evals[name] = ev
                    row.mean_return, row.ci95, row.hit_rate, row.episodes = (ev.mean_return, ev.ci95, ev.hit_rate,
                                                                             ev.episodes)
                rows.append(row)
                if on_step is not None:
                    on_step(name)
                if bar is not None:
                    bar.update(1)
            if "optimal" in evals:
                for row in rows:
                    if row.policy in evals:
                        row.fraction_of_optimal, row.fraction_ci95 = paired_ratio(evals[row.policy],
                                                                                  evals["optimal"])
            result.rows.extend(rows)
    finally:
        if bar is not None:
            bar.close()
    return result


# --------------------------------------------------------------------------------------------- outputs
def _pm(v: float, ci: float, digits: int = 3) -> str:
    return "" if math.isnan(v) else f"{v:.{digits}f} ± {ci:.{digits}f}"


def _fleet(result: CompareResult) -> bool:
    """Whether the tables carry a fleet-size column M (any world with more than one UAV)."""
    return any(w.n_uavs != 1 for w in result.worlds)


def _battery(result: CompareResult) -> bool:
    """Whether the tables carry a battery column B (any battery world)."""
    return any(w.has_battery for w in result.worlds)


def markdown_table(result: CompareResult) -> str:
    """One row per world and policy: return ± CI, hit rate, fraction of the optimum, detail (and the fleet
    size M where any world has several UAVs, the battery B where any world has one)."""
    fleet, battery = _fleet(result), _battery(result)
    lines = ["| topology | N | " + ("M | " if fleet else "") + ("B | " if battery else "")
             + "policy | mean discounted return ± 95% CI | hit rate / slot | fraction of optimum | detail |",
             "|---|---|---|---|---|---|---|" + "---|" * (fleet + battery)]
    for r in result.rows:
        frac = "" if math.isnan(r.fraction_of_optimal) else f"{100 * r.fraction_of_optimal:.2f}% ± " \
                                                               f"{100 * r.fraction_ci95:.2f}"
        ret = _pm(r.mean_return, r.ci95) or "n/a"
        hit = "" if math.isnan(r.hit_rate) else f"{r.hit_rate:.3f}"
        m = (f" {r.n_uavs} |" if fleet else "") + (f" {r.battery_slots} |" if battery else "")
        lines.append(f"| {r.topology} | {r.n_users} |{m} {r.policy} | {ret} | {hit} | {frac} | {r.detail} |")
    return "\n".join(lines) + "\n"


def wide_table(result: CompareResult) -> str:
    """Policies as columns, one row per world (the summary for docs/RESULTS.md); a column M where any world
    has several UAVs, a column B where any world has a battery."""
    names = [p for p in result.settings.policies]
    fleet, battery = _fleet(result), _battery(result)
    lines = ["| N | " + ("M | " if fleet else "") + ("B | " if battery else "") + " | ".join(names) + " |",
             "|---|" + "---|" * (len(names) + fleet + battery)]
    by = {(r.n_users, r.n_uavs, r.battery_slots, r.policy): r for r in result.rows}
    for w in result.worlds:
        cells = []
        for p in names:
            r = by[(w.n_users, w.n_uavs, w.battery_slots, p)]
            cell = "n/a" if math.isnan(r.mean_return) else f"{r.mean_return:.3f} ± {r.ci95:.3f}"
            if not math.isnan(r.fraction_of_optimal) and p != "optimal":
                cell += f" ({100 * r.fraction_of_optimal:.1f}%)"
            cells.append(cell)
        lines.append(f"| {w.n_users} | " + (f"{w.n_uavs} | " if fleet else "")
                     + (f"{w.battery_slots} | " if battery else "") + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_csv(result: CompareResult, path: Path) -> None:
    cols = list(Row("", 0, "").to_dict())
    with Path(path).open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in result.rows:
            w.writerow({k: ("" if v is None else v) for k, v in r.to_dict().items()})


def write_outputs(result: CompareResult, out_dir: Path, title: str = "policies vs number of users",
                  stem: str = "compare") -> dict:
    """``STEM.md`` (wide and long tables), ``STEM.csv``, ``STEM.json`` and ``STEM.png`` in ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {k: out_dir / f"{stem}.{ext}" for k, ext in (("markdown", "md"), ("csv", "csv"), ("json", "json"),
                                                          ("plot", "png"))}
    paths["markdown"].write_text(f"# {title}\n\n{wide_table(result)}\n{markdown_table(result)}")
    write_csv(result, paths["csv"])
    paths["json"].write_text(json.dumps(result.to_json(), indent=2))
    if len({w.battery_slots for w in result.worlds}) > 1:  # several batteries: return against B per policy
        from cw_marl.viz.battery_plot import plot_battery_result

        plot_battery_result(result, paths["plot"], title)
    elif len({w.n_uavs for w in result.worlds}) > 1:  # several fleet sizes: return against M per policy
        from cw_marl.viz.fleet_plot import plot_fleet_result

        plot_fleet_result(result, paths["plot"], title)
    else:
        from cw_marl.viz.compare_plot import plot_result

        plot_result(result, paths["plot"], title)
    return {k: str(v) for k, v in paths.items()}


# ------------------------------------------------------------------------------------ one checkpoint
def versus_optimal(world: WorldConfig, gamma: float, ev: Evaluation, episodes: int, seed: int,
                   state_budget: float | None = None) -> dict:
    """The exact optimum (:func:`~cw_marl.registry.optimal_policy`, its one cap rule) beside a
    Monte Carlo evaluation ``ev``, and the ratio of the two Monte Carlo means on common random numbers with
    a paired (delta-method) 95% CI. Raises :class:`PolicyUnavailableError` where the optimum is not solved."""
    from cw_marl.evaluate import evaluate
    from cw_marl.solvers.belief_mdp import MAX_EXACT_USERS

    if world.has_battery:  # the battery optimum (cw_marl.solvers.battery), the same cap rule
        policy, sol = registry.battery_optimal_policy(world, gamma, max_users=MAX_EXACT_USERS)
    else:
        policy, sol = registry.optimal_policy(world, gamma, max_users=MAX_EXACT_USERS, state_budget=state_budget)
    opt = evaluate(world, policy, gamma, episodes=episodes, seed=seed)
    ratio, ci = paired_ratio(ev, opt)
    return {"optimal_value_exact": sol.value_stationary(), "optimal_mean_return": opt.mean_return,
            "ratio_to_optimal": ratio, "ratio_ci95": float(ci), "memory_cap": sol.memory_cap,
            "cap_error": sol.cap_error}


def evaluate_checkpoint(path: Path, episodes: int, seed: int = 0):
    """``(LoadedPolicy, Evaluation)``: a checkpoint (one UAV or a fleet) on its own world and gamma, from the
    standard start."""
    from cw_marl.checkpoints import load
    from cw_marl.evaluate import evaluate

    pol = load(path)
    return pol, evaluate(pol.world, pol.batched, pol.gamma, episodes=episodes, seed=seed)


def checkpoint_comparison(path: Path, episodes: int, seed: int = 0, search_episodes: int = 8000) -> dict:
    """A DQN checkpoint beside the optimum (where solved), the best memoryless rule, the best threshold rule,
    round robin (both tie breaks) and always-stay on its own world, all on common random numbers from
    ``seed`` (the searches on ``seed + 1``). Rows are :class:`~cw_marl.evaluate.Evaluation`."""
    from cw_marl.checkpoints import load
    from cw_marl.evaluate import evaluate
    from cw_marl.policies.baselines import RoundRobin
    from cw_marl.policies.search import MemorylessPolicy, best_memoryless

    pol = load(path)
    world, gamma = pol.world, pol.gamma
    settings = PolicySettings(episodes=episodes, seed=seed, search_episodes=search_episodes, progress=False)

    def run(policy):
        return evaluate(world, policy, gamma, episodes=episodes, seed=seed)

    rows: dict[str, Evaluation] = {"dqn": run(pol.batched)}
    exact = None
    try:
        opt, sol = registry.optimal_policy(world, gamma)
        exact = (sol.value_stationary(), sol.memory_cap, sol.cap_error)
        rows["optimal"] = run(opt)
    except PolicyUnavailableError:
        pass
    table, _ = best_memoryless(world, gamma, episodes=search_episodes, seed=seed + 1)
    rows["memoryless"] = run(MemorylessPolicy(table))
    thr, _ = registry.make_policy("threshold", world, gamma, settings)
    rows["threshold"] = run(thr)
    for tie in ("low", "high"):
        rows[f"round_robin_{tie}"] = run(RoundRobin(0, tie))
    rows["always_stay"] = run(registry.make_policy("always_stay", world, gamma, settings)[0])
    return {"path": path, "world": world, "rows": rows, "exact": exact, "threshold": thr,
            "memoryless": table, "meta": pol.metadata}


# ------------------------------------------------------------------------------------------- the rings
@dataclass
class RingComparison:
    """The comparison rings (:data:`~cw_marl.model.worlds.RING_PATTERNS` on
    :data:`~cw_marl.model.worlds.RING_USERS` users, travel slots 2, gamma 0.9): docs/RESULTS.md's
    compare section and ``cw-marl demo``."""

    label: str
    p: float | list[float]
    q: float | list[float]
    result: CompareResult

    @property
    def title(self) -> str:
        return f"ring, {self.label} users (p = {self.p}, q = {self.q}), n = 2, gamma = {RING_GAMMA}"


RING_GAMMA = 0.9


def compare_ring(label: str, settings: CompareSettings, users: Sequence[int] = RING_USERS) -> RingComparison:
    """:func:`compare` on the comparison rings of one pattern of :data:`~cw_marl.model.worlds.RING_PATTERNS`."""
    p, q = RING_PATTERNS[label]
    return RingComparison(label, p, q, compare(ring_worlds(label, users), RING_GAMMA, settings))


def compare_rings(settings: CompareSettings, users: Sequence[int] = RING_USERS) -> list[RingComparison]:
    """:func:`compare_ring` for every pattern."""
    return [compare_ring(label, settings, users) for label in RING_PATTERNS]


#: the checkpoint ``cw-marl demo`` records one episode of (in its models folder)
DEMO_RECORDING = "ring5_hotcold.pt"


def demo_settings(episodes: int = 2000, models_dir: Path | None = None, train: bool = False,
                  train_minutes: float = 10.0) -> CompareSettings:
    """``cw-marl demo``'s comparison: shorter searches and half the Q-updates of ``compare``'s defaults,
    so the whole demo stays within minutes. ``models_dir=None``: the shipped checkpoints."""
    models_dir = SHIPPED_MODELS if models_dir is None else Path(models_dir)
    return CompareSettings(episodes=episodes, models_dir=models_dir, train=train, train_minutes=train_minutes,
                           search_episodes=1000, tabular_updates=100_000_000)
