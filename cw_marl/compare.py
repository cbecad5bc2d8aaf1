"""``cw-marl compare``: every policy on the same worlds, on common random numbers, in one table.

For each world (a topology at one user count) every policy is evaluated from the standard start with
the same evaluation seed, so all policies see the same user trajectories and differences are paired.
Policies that cannot run on a world (the optimum past the exact solver's size, a Q-table that does not
fit, a DQN with no checkpoint for that world) get a row saying why instead of a number.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cw_marl.evaluate import Evaluation, evaluate, paired_ratio
from cw_marl.model.config import WorldConfig, make_world
from cw_marl.model.validation import check_int

POLICIES = ("optimal", "threshold", "tabular_q", "dqn", "always_stay", "always_move", "round_robin", "myopic",
            "whittle", "random")
#: the exact solver is run up to this many users by default (ring N = 6 takes ~1 min and ~1 GiB here)
DEFAULT_MAX_EXACT_USERS = 5
#: Q-tables up to this many entries are trained on the spot (the memory cap is lowered to fit)
TABULAR_ENTRY_LIMIT = 3_000_000


@dataclass
class CompareSettings:
    episodes: int = 4000
    seed: int = 0
    search_episodes: int = 2000        # for the best k_th of the threshold rule (on seed + 1)
    policies: tuple[str, ...] = POLICIES
    models_dir: Path = Path("models")
    dqn_model: Path | None = None      # this checkpoint is the dqn row (instead of a search of models_dir)
    train: bool = False                # train a DQN where no checkpoint matches the world
    train_minutes: float = 10.0
    tabular_updates: int = 200_000_000
    max_exact_users: int = DEFAULT_MAX_EXACT_USERS
    progress: bool = True

    def validated(self) -> CompareSettings:
        check_int("episodes", self.episodes, 2)
        check_int("search_episodes", self.search_episodes, 2)
        check_int("tabular_updates", self.tabular_updates, 1)
        check_int("max_exact_users", self.max_exact_users, 2, 8)
        unknown = [p for p in self.policies if p not in POLICIES]
        if unknown or not self.policies:
            raise ValueError(f"policies must be a non-empty subset of {', '.join(POLICIES)}; got {unknown}")
        if not (self.train_minutes > 0):
            raise ValueError(f"train_minutes must be > 0, got {self.train_minutes}")
        return self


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


# ---------------------------------------------------------------------------------------------- worlds
def expand_pattern(values: float | Sequence[float], n_users: int, name: str, repeat: bool) -> float | list[float]:
    """A scalar stays a scalar; a list must have ``n_users`` entries, or with ``repeat`` is repeated cyclically."""
    if np.isscalar(values):
        return float(values)
    values = [float(v) for v in values]
    if len(values) == n_users:
        return values
    if not repeat:
        raise ValueError(f"{name} has {len(values)} values for {n_users} users: give one per user, one value, "
                         f"or --repeat to repeat the list as a pattern")
    return [values[i % len(values)] for i in range(n_users)]


def worlds_for(topology: str, n_users: Sequence[int], travel_slots=2, p=0.2, q=0.8, reward: float = 1.0,
               repeat: bool = False) -> list[WorldConfig]:
    out = []
    for N in n_users:
        out.append(make_world(topology, N, travel_slots, expand_pattern(p, N, "p", repeat),
                              expand_pattern(q, N, "q", repeat), reward=reward))
    return out


def world_key(world: WorldConfig) -> dict:
    """The part of the env config that defines the decision problem (not obs_mode / max_slots)."""
    kw = world.env_kwargs()
    kw.pop("obs_mode")
    kw.pop("max_slots")
    return kw


def world_label(world: WorldConfig) -> str:
    digest = hashlib.sha1(json.dumps(world_key(world), sort_keys=True).encode()).hexdigest()[:6]
    return f"{world.topology.name}{world.n_users}_{digest}"


def find_checkpoint(world: WorldConfig, models_dir: Path, gamma: float) -> Path | None:
    """A checkpoint in ``models_dir`` trained on this decision problem (same users, graph and gamma);
    ``local``-observation ones first, then by name."""
    from cw_marl.learners.dqn_policy import read_checkpoint

    want = world_key(world)
    found = []
    for path in sorted(Path(models_dir).glob("*.pt")):
        try:
            blob = read_checkpoint(path)
        except ValueError:
            continue
        kw = dict(blob["world"])
        obs_mode = kw.pop("obs_mode", "local")
        kw.pop("max_slots", None)
        if not math.isclose(float(blob["learner"].get("gamma", -1)), gamma):
            continue
        if _same(kw, want):
            found.append((obs_mode != "local", path.name, path))
    return min(found)[2] if found else None


def _same(a: dict, b: dict) -> bool:
    if set(a) != set(b):
        return False
    for k in a:
        x, y = a[k], b[k]
        if isinstance(x, list) and isinstance(y, list):
            if len(x) != len(y) or not np.allclose(x, y, rtol=0, atol=1e-12):
                return False
        elif x != y:
            return False
    return True


# --------------------------------------------------------------------------------------------- policies
def exact_cap(world: WorldConfig, max_users: int) -> int | None:
    """Memory cap for the exact solver, or None where the world is past what we solve on the spot."""
    from cw_marl.solvers.api import DEFAULT_STATE_BUDGET, default_memory_cap

    if world.n_users > max_users or world.n_uavs != 1:
        return None
    K = default_memory_cap(world, tolerance=3e-3)
    N = world.n_users
    return K if N * 2 * (2 * K - 1) ** (N - 1) <= DEFAULT_STATE_BUDGET else None


def tabular_cap(world: WorldConfig) -> int | None:
    """Largest memory cap ``K <= 12`` whose Q-table has at most TABULAR_ENTRY_LIMIT entries."""
    from cw_marl.learners.tabular import table_entries

    n_min = int(world.topology.travel.max()) + 1
    for K in range(12, n_min - 1, -1):
        if world.n_uavs == 1 and table_entries(world, K) <= TABULAR_ENTRY_LIMIT:
            return K
    return None


class PolicyUnavailableError(Exception):
    """A policy that cannot run on this world; the message goes into the table."""


def make_policy(name: str, world: WorldConfig, gamma: float, s: CompareSettings):
    """The batched policy called ``name`` on ``world`` and a detail string for the table."""
    from cw_marl.policies import baselines as bl
    from cw_marl.policies.index import Myopic, Whittle

    if name == "optimal":
        from cw_marl.policies.optimal import TablePolicy
        from cw_marl.solvers.value_iteration import solve

        K = exact_cap(world, s.max_exact_users)
        if K is None:
            raise PolicyUnavailableError(f"not solved: N > {s.max_exact_users} (raise --max-exact-users, up to 8)")
        sol = solve(world, gamma, K, tolerance=1e-7)
        return TablePolicy(sol), f"value iteration, K={K}, V={sol.value_stationary():.4f}"
    if name == "threshold":
        from cw_marl.policies.search import best_round_robin_threshold

        pol, _ = best_round_robin_threshold(world, gamma, episodes=s.search_episodes, seed=s.seed + 1)
        return pol, f"k_th={pol.k_th}, tie={pol.tie_break}"
    if name == "tabular_q":
        from cw_marl.learners.tabular import TabularConfig, TabularQLearner
        from cw_marl.learners.tabular_policy import TabularPolicy

        K = tabular_cap(world)
        if K is None:
            raise PolicyUnavailableError(f"no Q-table: over {TABULAR_ENTRY_LIMIT:,} entries at the smallest memory cap")
        learner = TabularQLearner(world, TabularConfig(gamma=gamma, memory_cap=K, seed=s.seed))
        learner.train(s.tabular_updates)
        return TabularPolicy(world, learner.greedy(), K), f"K={K}, {s.tabular_updates:.2g} updates"
    if name == "dqn":
        from cw_marl.learners.dqn_policy import load_policy

        path = s.dqn_model if s.dqn_model is not None else find_checkpoint(world, s.models_dir, gamma)
        if path is None and s.train:
            path = train_dqn(world, gamma, s)
        if path is None:
            raise PolicyUnavailableError(f"no checkpoint in {s.models_dir}/ for this world (pass --train to train one)")
        pol = load_policy(path)
        return pol.batched, str(path)
    if name == "always_stay":
        return bl.AlwaysStay(), ""
    if name == "always_move":
        return bl.AlwaysMove(), ""
    if name == "round_robin":
        return bl.RoundRobin(k_th=0, tie_break="low"), "tie=low"
    if name == "myopic":
        return Myopic(gamma), ""
    if name == "whittle":
        return Whittle(gamma), ""
    if name == "random":
        return bl.RandomPolicy(seed=s.seed), ""
    raise ValueError(f"unknown policy {name!r}; known: {', '.join(POLICIES)}")


def train_dqn(world: WorldConfig, gamma: float, s: CompareSettings) -> Path:
    """Train the recurrent DQN with the default learner settings for ``train_minutes``."""
    from cw_marl.learners.dqn import DQNConfig
    from cw_marl.learners.dqn_train import train

    cfg = DQNConfig(gamma=gamma)
    train_world = make_world(**{**world.env_kwargs(), "obs_mode": "local", "max_slots": cfg.max_slots})
    run = f"compare_{world_label(world)}"
    out = Path(s.models_dir) / f"{run}.pt"
    train(train_world, cfg, run, minutes=s.train_minutes, out=out, progress=s.progress)
    return out


# ------------------------------------------------------------------------------------------------- run
def compare(worlds: Sequence[WorldConfig], gamma: float, settings: CompareSettings | None = None,
            on_step: Callable[[str], None] | None = None) -> CompareResult:
    s = (settings or CompareSettings()).validated()
    result = CompareResult(gamma, s, list(worlds))
    bar = None
    if s.progress:
        from tqdm import tqdm

        bar = tqdm(total=len(worlds) * len(s.policies), unit="run", desc="compare", disable=None)
    try:
        for world in worlds:
            evals: dict[str, Evaluation] = {}
            rows = []
            for name in s.policies:
                if bar is not None:
                    bar.set_postfix(N=world.n_users, policy=name)
                row = Row(world.topology.name, world.n_users, name)
                try:
                    pol, row.detail = make_policy(name, world, gamma, s)
                    ev = evaluate(world, pol, gamma, episodes=s.episodes, seed=s.seed)
                    evals[name] = ev
                    row.mean_return, row.ci95, row.hit_rate, row.episodes = (ev.mean_return, ev.ci95, ev.hit_rate,
                                                                             ev.episodes)
                except PolicyUnavailableError as e:
                    row.detail = str(e)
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


def markdown_table(result: CompareResult) -> str:
    """One row per world and policy: return ± CI, hit rate, fraction of the optimum, detail."""
    lines = ["| topology | N | policy | mean discounted return ± 95% CI | hit rate / slot | fraction of optimum "
             "| detail |", "|---|---|---|---|---|---|---|"]
    for r in result.rows:
        frac = "" if math.isnan(r.fraction_of_optimal) else f"{100 * r.fraction_of_optimal:.2f}% ± " \
                                                               f"{100 * r.fraction_ci95:.2f}"
        ret = _pm(r.mean_return, r.ci95) or "n/a"
        hit = "" if math.isnan(r.hit_rate) else f"{r.hit_rate:.3f}"
        lines.append(f"| {r.topology} | {r.n_users} | {r.policy} | {ret} | {hit} | {frac} | {r.detail} |")
    return "\n".join(lines) + "\n"


def wide_table(result: CompareResult) -> str:
    """Policies as columns, one row per world (the summary for docs/RESULTS.md)."""
    names = [p for p in result.settings.policies]
    lines = ["| N | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    by = {(r.n_users, r.policy): r for r in result.rows}
    for w in result.worlds:
        cells = []
        for p in names:
            r = by[(w.n_users, p)]
            cell = "n/a" if math.isnan(r.mean_return) else f"{r.mean_return:.3f} ± {r.ci95:.3f}"
            if not math.isnan(r.fraction_of_optimal) and p != "optimal":
                cell += f" ({100 * r.fraction_of_optimal:.1f}%)"
            cells.append(cell)
        lines.append(f"| {w.n_users} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_csv(result: CompareResult, path: Path) -> None:
    cols = list(Row("", 0, "").to_dict())
    with Path(path).open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in result.rows:
            w.writerow({k: ("" if v is None else v) for k, v in r.to_dict().items()})


def plot(result: CompareResult, path: Path, title: str) -> None:
    """Left: mean return vs N per policy. Right: the same as a fraction of the best policy at each N
    (the optimum where solved), zoomed on the top 25% so close policies stay apart."""
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.4))
    Ns = sorted({w.n_users for w in result.worlds})
    best = {N: max((r.mean_return for r in result.rows if r.n_users == N and not math.isnan(r.mean_return)),
                   default=math.nan) for N in Ns}
    for name in result.settings.policies:
        pts = [(r.n_users, r.mean_return, r.ci95) for r in result.rows if r.policy == name
               and not math.isnan(r.mean_return)]
        if not pts:
            continue
        x, y, e = (np.array(v) for v in zip(*sorted(pts), strict=True))
        style = {"marker": "o", "ms": 4, "capsize": 2, "label": name, "linestyle": "--" if name == "optimal" else "-"}
        ax.errorbar(x, y, yerr=e, **style)
        ref = np.array([best[n] for n in x])
        ax2.errorbar(x, y / ref, yerr=e / ref, **style)
    for a in (ax, ax2):
        a.set_xscale("log", base=2)
        a.set_xticks(Ns)
        a.set_xticklabels([str(n) for n in Ns])
        a.set_xlabel("number of users N")
        a.grid(alpha=0.3)
    ax.set_ylabel(f"mean discounted return (gamma = {result.gamma})")
    ax2.set_ylabel("fraction of the best policy at this N")
    ax2.set_ylim(0.75, 1.01)
    ax2.legend(fontsize=7, ncol=2, loc="lower left")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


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
    plot(result, paths["plot"], title)
    return {k: str(v) for k, v in paths.items()}
