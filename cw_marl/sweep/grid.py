"""Sweep files (``sweeps/NAME.toml``) and their expansion into jobs with stable keys.

A sweep file::

    [sweep]
    name = "compare_rings"            # results go to logs/sweeps/<name>/
    retries = 2                       # extra attempts of a failed job before it is recorded as failed

    [grid]                            # the cross product of these lists is the job list
    topology = ["ring"]
    n_users = [3, 4, 5, 8, 16, 32]
    pattern = ["homogeneous", "hotcold"]
    travel_slots = [2]
    gamma = [0.9]
    seed = [0]
    method = ["optimal", "threshold", "tabular_q", "dqn", "always_stay", "always_move", "round_robin",
              "myopic", "whittle", "random"]

    [patterns.homogeneous]            # p and q per pattern: a number, or a list repeated around the graph
    p = 0.2
    q = 0.8
    [patterns.hotcold]
    p = [0.3, 0.05]
    q = [0.9, 0.6]

    [evaluate]                        # the settings of cw-marl compare (same names, same defaults)
    episodes = 4000
    search_episodes = 2000
    tabular_updates = 200_000_000
    max_exact_users = 5
    train = false
    train_minutes = 10.0

A grid may name general graphs with ``edges`` (edge files, relative to the sweep file's folder),
``graph_seed`` and ``grid`` (``"ROWSxCOLS"``), each a list: the same world keys as every command's
``--edges``, ``--graph-seed`` and ``--grid``. Each crosses only the jobs of the topology it belongs to
(``graph``, ``geometric``, ``grid``), which the ``topology`` list must hold; ``n_users`` may be left out
when every topology is ``graph`` or ``grid`` (the graph's own users).

A method is one of the compare policies: each job builds that policy on its world (solving, searching or
training as the policy needs) and evaluates it on common random numbers from ``seed``, exactly as
``cw-marl compare --seed S`` does, so a sweep reproduces a compare table number for number.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from cw_marl import registry
from cw_marl.model.validation import ConfigError
from cw_marl.model.worlds import expand_pattern
from cw_marl.models import FOLDER as SHIPPED_MODELS

GRID_KEYS = ("topology", "n_users", "pattern", "travel_slots", "gamma", "seed", "method")
#: the keys that name a general graph, and the topology each belongs to (make_world's keywords)
GRAPH_KEYS = {"edges": "graph", "graph_seed": "geometric", "grid": "grid"}


@dataclass(frozen=True)
class SweepSettings:
    """The defaults of ``cw-marl sweep`` (one home: the sweep file's keys and the CLI's flags fall back to
    these). ``[evaluate]`` defaults are ``cw-marl compare``'s, from
    :class:`~cw_marl.registry.PolicySettings`."""

    retries: int = 2
    topology: tuple = ("ring",)
    pattern: tuple = ("default",)
    travel_slots: tuple = (2,)
    gamma: tuple = (0.9,)
    seed: tuple = (0,)
    patterns: tuple = (("default", 0.2, 0.8),)   # (name, p, q) when the file has no [patterns]
    executor: str = "auto"
    workers: int | None = None                    # None: one per core
    models_dir: str = str(SHIPPED_MODELS)          # the shipped checkpoints (package data cw_marl.models)
    out_root: str = "logs/sweeps"

    @staticmethod
    def evaluate() -> dict:
        """The ``[evaluate]`` table's keys and defaults."""
        defaults = registry.PolicySettings()
        return {k: getattr(defaults, k) for k in registry.SWEEP_SETTINGS}


DEFAULTS = SweepSettings()
EVALUATE_KEYS = SweepSettings.evaluate()
#: bump when a job's meaning changes, so old results are not reused for new code
JOB_FORMAT = 1


@dataclass(frozen=True)
class Job:
    key: str
    config: dict    # topology, n_users, travel_slots, p, q, gamma, seed, method, pattern, evaluate settings

    @property
    def label(self) -> str:
        c = self.config
        graph = "".join(f"[{Path(str(c[k])).stem if k == 'edges' else c[k]}]" for k in GRAPH_KEYS if k in c)
        return (f"{c['topology']}{c['n_users']}{graph}/{c['pattern']}/n{c['travel_slots']}/g{c['gamma']}/"
                f"s{c['seed']}/{c['method']}")


@dataclass
class Sweep:
    name: str
    retries: int
    jobs: list[Job] = field(default_factory=list)
    path: Path | None = None


def _fail(path, msg: str):
    raise ConfigError(f"{path}: {msg}")


def graph_of(config: dict) -> dict:
    """The general-graph keywords of a job's config (``edges``, ``graph_seed``, ``grid``; none for a ring)."""
    return {k: config[k] for k in GRAPH_KEYS if k in config}


def job_key(config: dict) -> str:
    blob = json.dumps({"format": JOB_FORMAT, **config}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep file (errors name the key); expand the grid into jobs."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except OSError as exc:
        _fail(path, f"cannot read ({exc.strerror})")
    except tomllib.TOMLDecodeError as exc:
        _fail(path, f"not valid TOML ({exc})")
    unknown = sorted(set(raw) - {"sweep", "grid", "patterns", "evaluate"})
    if unknown:
        _fail(path, f"unknown table(s) {unknown}; known: sweep, grid, patterns, evaluate")
    meta = raw.get("sweep", {})
    bad = sorted(set(meta) - {"name", "retries"})
    if bad:
        _fail(path, f"[sweep]: unknown key(s) {bad}; known: name, retries")
    name = meta.get("name", path.stem)
    if not isinstance(name, str) or not name.replace("_", "").replace("-", "").isalnum():
        _fail(path, f"[sweep] name must be letters, digits, '_' or '-', got {name!r}")
    retries = meta.get("retries", DEFAULTS.retries)
    if not isinstance(retries, int) or not 0 <= retries <= 10:
        _fail(path, f"[sweep] retries must be an integer in 0..10, got {retries!r}")
    grid = raw.get("grid", {})
    bad = sorted(set(grid) - set(GRID_KEYS) - set(GRAPH_KEYS))
    if bad:
        _fail(path, f"[grid]: unknown key(s) {bad}; known: {', '.join((*GRID_KEYS, *GRAPH_KEYS))}")
    own_users = all(t in ("graph", "grid") for t in grid.get("topology", DEFAULTS.topology))
    missing = [k for k in ("n_users", "method") if k not in grid and not (k == "n_users" and own_users)]
    if missing:
        _fail(path, f"[grid]: missing {missing}")
    axes = {k: grid.get(k, list(getattr(DEFAULTS, k)) if hasattr(DEFAULTS, k) else None) for k in GRID_KEYS}
    if "n_users" not in grid:
        axes["n_users"] = [None]  # graph, grid: the graph's own users
    graphs = {}
    for key, owner in GRAPH_KEYS.items():
        if key not in grid:
            continue
        values = grid[key]
        if not isinstance(values, list) or not values:
            _fail(path, f"[grid] {key} must be a non-empty list, got {values!r}")
        if owner not in axes["topology"]:
            _fail(path, f"[grid] {key} applies to topology {owner!r}, which the topology list lacks")
        if key == "edges":  # files relative to the sweep file
            values = [str((path.parent / v).resolve()) if isinstance(v, str) else v for v in values]
        graphs[owner] = [(key, v) for v in values]
    for k, v in axes.items():
        if not isinstance(v, list) or not v:
            _fail(path, f"[grid] {k} must be a non-empty list, got {v!r}")
    for m in axes["method"]:
        if m not in registry.REGISTRY:
            _fail(path, f"[grid] method {m!r} unknown; methods: {', '.join(registry.names())}")
    patterns = raw.get("patterns", {name: {"p": p, "q": q} for name, p, q in DEFAULTS.patterns})
    for pname in axes["pattern"]:
        if pname not in patterns:
            _fail(path, f"[grid] pattern {pname!r} has no [patterns.{pname}] table")
        extra = sorted(set(patterns[pname]) - {"p", "q"})
        if extra or not {"p", "q"} <= set(patterns[pname]):
            _fail(path, f"[patterns.{pname}] needs exactly p and q")
    ev = dict(EVALUATE_KEYS)
    bad = sorted(set(raw.get("evaluate", {})) - set(EVALUATE_KEYS))
    if bad:
        _fail(path, f"[evaluate]: unknown key(s) {bad}; known: {', '.join(EVALUATE_KEYS)}")
    ev.update(raw.get("evaluate", {}))
    jobs = []
    from cw_marl.model.topology import make_topology

    for topo, N, pname, n, gamma, seed, method, graph in (
            (*combo, graph) for combo in itertools.product(*(axes[k] for k in GRID_KEYS))
            for graph in graphs.get(combo[0], [None])):
        pat = patterns[pname]
        extra = dict([graph]) if graph else {}
        if N is None:
            try:
                N = make_topology(topo, None, n, **extra).n_users
            except ValueError as exc:
                _fail(path, f"[grid] topology {topo!r}: {exc}")
        try:
            p = expand_pattern(pat["p"], N, "p", repeat=True)
            q = expand_pattern(pat["q"], N, "q", repeat=True)
        except (ValueError, TypeError) as exc:
            _fail(path, f"[patterns.{pname}]: {exc}")
        config = {"topology": topo, "n_users": N, "pattern": pname, "travel_slots": n, "p": p, "q": q,
                  "gamma": gamma, "seed": seed, "method": method, "evaluate": ev, **extra}
        jobs.append(Job(job_key(config), config))
    keys = [j.key for j in jobs]
    if len(set(keys)) != len(keys):
        _fail(path, "the grid repeats a job (duplicate values in a [grid] list)")
    # validate every world now, not in a worker half an hour later
    from cw_marl.model.config import make_world

    worlds = {json.dumps([j.config[k] for k in ("topology", "n_users", "travel_slots")] + [graph_of(j.config)]): j
              for j in jobs}
    for j in worlds.values():
        c = j.config
        try:
            make_world(c["topology"], c["n_users"], c["travel_slots"], c["p"], c["q"], **graph_of(c))
        except ValueError as exc:
            _fail(path, f"job {j.label}: {exc}")
    return Sweep(name, retries, jobs, path)
