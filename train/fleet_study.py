"""The learned fleet against the exact team optimum and every fleet baseline (issue 15, must-shows).

Trains the learned fleet (:mod:`cw_marl.learners.fleet_train`, default settings ``FleetDQNConfig()``: one
shared recurrent Q-network, VDN) on each world for ``--minutes`` of one core's CPU time into
``OUT/runs/<world>-<time>/`` (never into models/), then evaluates on the same episodes (common random
numbers, ``--episodes`` from ``--eval-seed``) the learned fleet's ``best.pt``, the exact team optimum where
it exists (M = 2, N <= 5: ``optimal``, team value iteration on the shared-memory belief MDP) and every
fleet baseline of ``cw-marl compare`` (:data:`cw_marl.registry.FLEET_POLICIES` but ``random``).
Per world: the learned fleet as a paired fraction of the optimum and of the best baseline, and the
baselines above it beyond the CI.

Worlds (:data:`WORLDS`), rings with travel slots 2 and gamma 0.9, the UAVs starting evenly spaced:

- ``ring{4,5}_homogeneous`` (p = 0.2, q = 0.8), ``ring{4,5}_hotcold`` (p = 0.3, 0.05, q = 0.9, 0.6
  repeated), ``ring{4,5}_mixed`` (a heterogeneous draw the team solver holds, :func:`_mixed`), M = 2 with
  shared observations: against the team optimum; ``ring{4,5}_hetero`` (the users of
  ``draw_users(N, default_rng(15))``, the many-users mixture with sticky users: no optimum fits the solver
  there, so against the baselines);
- ``ring{4,5}_homogeneous_decentralised``: each UAV its own memory, against the shared-observation
  optimum (the reference for decentralised fleets, docs/RESULTS.md "Fleet");
- ``ring8_m2``, ``ring16_m3``, ``ring32_m4`` (homogeneous, shared): beyond the optimum, against the
  baselines.

Writes ``OUT/<world>.json`` per finished world (a rerun skips it when the world and the settings match;
a finished training run is reused), ``OUT/results.json`` and ``OUT/results.md``; ``--write-docs`` puts the
table into docs/RESULTS.md (section ``fleet_learned``).

    python train/fleet_study.py --minutes 12 --workers 2                    # the study
    python train/fleet_study.py --only ring4_homogeneous --minutes 1 --episodes 500 --out logs/fleet_smoke
    python train/fleet_study.py --minutes 12 --workers 2 --report-only --write-docs
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from cw_marl import registry  # noqa: E402
from cw_marl.evaluate import Evaluation, evaluate, paired_ratio  # noqa: E402
from cw_marl.model.config import make_world  # noqa: E402
from cw_marl.model.draws import draw_users  # noqa: E402
from cw_marl.viz.results_doc import add_doc_arguments, doc_path, write_study_doc  # noqa: E402

GAMMA = 0.9
TRAVEL_SLOTS = 2
HETERO_SEED = 15  # the users of the fleet-size study's heterogeneous draw come from the same recipe
MIXED_SEED = 15
#: the baselines: every fleet policy of ``cw-marl compare`` but ``optimal`` (the reference) and ``random``
BASELINES = tuple(n for n in registry.FLEET_POLICIES if n not in ("optimal", "random"))
TRAIN_CLOCK = "cpu"  # what --minutes counts: one core's CPU minutes (train_fleet(clock="cpu"))


def _hetero(n: int) -> tuple[list[float], list[float]]:
    _, p, q = draw_users(n, np.random.default_rng(HETERO_SEED))
    return [round(v, 3) for v in p], [round(v, 3) for v in q]


def _mixed(n: int) -> tuple[list[float], list[float]]:
    """A heterogeneous draw the team solver holds at N = 5: ``p ~ U(0.05, 0.35)``, ``q = min(p + U(0.2, 0.55),
    0.9)``, two decimals (``q - p <= 0.55``, so the memory cap stays near 10; the many-users mixture's sticky
    users, q >= 0.95, need caps near 100, over the solver's memory at N = 4 and 5)."""
    rng = np.random.default_rng(MIXED_SEED)
    p = rng.uniform(0.05, 0.35, n)
    q = np.minimum(p + rng.uniform(0.2, 0.55, n), 0.9)
    return [round(float(v), 2) for v in p], [round(float(v), 2) for v in q]


def _world_specs() -> dict[str, dict]:
    specs: dict[str, dict] = {}
    for n in (4, 5):
        hot_p = [0.3 if j % 2 == 0 else 0.05 for j in range(n)]
        hot_q = [0.9 if j % 2 == 0 else 0.6 for j in range(n)]
        hp, hq = _hetero(n)
        specs[f"ring{n}_homogeneous"] = dict(n_users=n, n_uavs=2, p=0.2, q=0.8, share=True)
        specs[f"ring{n}_hotcold"] = dict(n_users=n, n_uavs=2, p=hot_p, q=hot_q, share=True)
        specs[f"ring{n}_hetero"] = dict(n_users=n, n_uavs=2, p=hp, q=hq, share=True)
        mp, mq = _mixed(n)
        specs[f"ring{n}_mixed"] = dict(n_users=n, n_uavs=2, p=mp, q=mq, share=True)
    for n in (4, 5):
        specs[f"ring{n}_homogeneous_decentralised"] = dict(n_users=n, n_uavs=2, p=0.2, q=0.8, share=False)
    for n, m in ((8, 2), (16, 3), (32, 4)):
        specs[f"ring{n}_m{m}"] = dict(n_users=n, n_uavs=m, p=0.2, q=0.8, share=True)
    return specs


WORLDS = _world_specs()
DEFAULT_WORLDS = tuple(WORLDS)


def world_of(spec: dict):
    return make_world("ring", spec["n_users"], TRAVEL_SLOTS, spec["p"], spec["q"], n_uavs=spec["n_uavs"],
                      share_observations=spec["share"])


def settings_key(args: argparse.Namespace) -> dict:
    key = {"minutes": args.minutes, "clock": TRAIN_CLOCK, "episodes": args.episodes, "eval_seed": args.eval_seed,
           "search_episodes": args.search_episodes, "train_seed": args.train_seed}
    if args.set:
        key["learner"] = learner_changes(args.set)
    return key


def learner_changes(pairs: list[str]) -> dict:
    """``--set KEY=VALUE`` pairs as ``FleetDQNConfig`` changes (VALUE read as JSON: true, 0.5, 64)."""
    from cw_marl.learners.fleet_dqn import FleetDQNConfig
    from cw_marl.model.validation import parse_settings

    out = parse_settings(pairs)
    FleetDQNConfig.from_dict({**FleetDQNConfig().to_dict(), **out})  # unknown keys and bad values: one line
    return out


def train_world(name: str, world, args: argparse.Namespace, out: Path) -> dict:
    """Train (or reuse a finished run with these settings) and return the run's summary."""
    from cw_marl.learners.fleet_dqn import FleetDQNConfig
    from cw_marl.learners.fleet_train import train_fleet

    for run_dir in sorted((out / "runs").glob(f"{name}-*"), reverse=True):
        info_path = run_dir / "run.json"
        if not info_path.is_file():
            continue
        info = json.loads(info_path.read_text())
        if (info.get("status") == "finished" and info.get("world") == world.env_kwargs()
                and info.get("study") == settings_key(args) and (run_dir / "best.pt").is_file()):
            return {"run_dir": str(run_dir), "model": str(run_dir / "best.pt"), "frames": info["frames"],
                    "updates": info["updates"], "seconds": info["seconds"], "cpu_seconds": info.get("cpu_seconds"),
                    "reused": True}
    cfg = FleetDQNConfig(**{**learner_changes(args.set or []), "gamma": GAMMA, "seed": args.train_seed})
    res = train_fleet(world, cfg, name, logs_dir=out, minutes=args.minutes, clock=TRAIN_CLOCK)
    info_path = res.run_dir / "run.json"
    info = json.loads(info_path.read_text())
    info["study"] = settings_key(args)
    info_path.write_text(json.dumps(info, indent=2))
    return {"run_dir": str(res.run_dir), "model": str(res.model_path), "frames": res.frames,
            "updates": res.updates, "seconds": res.seconds, "cpu_seconds": info.get("cpu_seconds"), "reused": False}


def run_world(name: str, args: argparse.Namespace, out: Path) -> dict:
    """Train and evaluate one world; returns (and writes) its result."""
    spec = WORLDS[name]
    world = world_of(spec)
    trained = train_world(name, world, args, out)
    settings = registry.PolicySettings(episodes=args.episodes, seed=args.eval_seed,
                                       search_episodes=args.search_episodes, dqn_model=Path(trained["model"]),
                                       progress=False).validated()
    evals: dict[str, Evaluation] = {}
    rows: dict[str, dict] = {}
    names = ("fleet_dqn", "optimal", *BASELINES)
    for pname in names:
        t = time.perf_counter()
        try:
            policy, detail = registry.make_policy(pname, world, GAMMA, settings)
        except registry.PolicyUnavailableError as exc:
            rows[pname] = {"detail": str(exc)}
            continue
        evals[pname] = ev = evaluate(world, policy, GAMMA, episodes=args.episodes, seed=args.eval_seed)
        rows[pname] = {"detail": detail, "mean_return": ev.mean_return, "ci95": ev.ci95,
                       "seconds": round(time.perf_counter() - t, 1)}
    baselines = [b for b in BASELINES if b in evals]
    best = max(baselines, key=lambda b: evals[b].mean_return)
    for pname, ev in evals.items():
        rows[pname]["of_best_baseline"], rows[pname]["of_best_baseline_ci95"] = paired_ratio(ev, evals[best])
        if "optimal" in evals:
            rows[pname]["of_optimum"], rows[pname]["of_optimum_ci95"] = paired_ratio(ev, evals["optimal"])
    learned = evals["fleet_dqn"]
    above = [b for b in baselines if (r := paired_ratio(evals[b], learned))[0] - 1 > r[1]]
    result = {"world": name, "spec": spec, "env": world.env_kwargs(), "gamma": GAMMA, "settings": settings_key(args),
              "train": trained, "policies": rows, "best_baseline": best, "baselines_above_learned_beyond_ci": above}
    (out / f"{name}.json").write_text(json.dumps(result, indent=2))
    return result


def finished(name: str, args: argparse.Namespace, out: Path) -> dict | None:
    path = out / f"{name}.json"
    if not path.is_file():
        return None
    r = json.loads(path.read_text())
    return r if r.get("spec") == WORLDS[name] and r.get("settings") == settings_key(args) else None


def _pct(v: float | None, ci: float | None = None) -> str:
    if v is None:
        return "-"
    return f"{100 * v:.1f}%" + ("" if ci is None else f" ± {100 * ci:.1f}")


def _describe(spec: dict) -> str:
    memory = "shared" if spec["share"] else "decentralised"
    return f"N = {spec['n_users']}, M = {spec['n_uavs']}, {memory}"


def report(results: list[dict]) -> str:
    lines = ["| world | learned fleet | of the team optimum | best baseline | learned / best baseline | "
             "baselines above it beyond the CI | training (frames, updates, CPU min) |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        rows = r["policies"]
        dqn = rows["fleet_dqn"]
        best = r["best_baseline"]
        opt = _pct(dqn.get("of_optimum"), dqn.get("of_optimum_ci95")) if "of_optimum" in dqn else "- (no optimum)"
        t = r["train"]
        cpu = t.get("cpu_seconds")
        lines.append(
            f"| {r['world']} ({_describe(r['spec'])}) | {dqn['mean_return']:.3f} ± {dqn['ci95']:.3f} | {opt} | "
            f"{best} {rows[best]['mean_return']:.3f} | {_pct(dqn['of_best_baseline'], dqn['of_best_baseline_ci95'])} | "
            f"{', '.join(r['baselines_above_learned_beyond_ci']) or 'none'} | "
            f"{t['frames'] / 1e6:.1f}M, {t['updates']:,}, {'-' if cpu is None else f'{cpu / 60:.1f}'} |")
    detail = ["", "Every policy, as a paired fraction of the team optimum (where there is one) or of the best "
              "baseline:", "", "| world | " + " | ".join(("fleet_dqn", "optimal", *BASELINES)) + " |",
              "|---" * (3 + len(BASELINES)) + "|"]
    for r in results:
        cells = []
        key = "of_optimum" if "of_optimum" in r["policies"]["fleet_dqn"] else "of_best_baseline"
        for pname in ("fleet_dqn", "optimal", *BASELINES):
            row = r["policies"].get(pname, {})
            cells.append(_pct(row[key]) if key in row else "-")
        detail.append(f"| {r['world']} | " + " | ".join(cells) + " |")
    return "\n".join(lines + detail) + "\n"


def _one_thread() -> None:
    import torch

    torch.set_num_threads(1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=None, help=f"comma-separated worlds of {', '.join(WORLDS)}")
    ap.add_argument("--minutes", type=float, default=12.0, help="training per world: one core's CPU minutes")
    ap.add_argument("--episodes", type=int, default=10_000, help="evaluation episodes per policy")
    ap.add_argument("--search-episodes", type=int, default=2000, help="episodes per k_th candidate of threshold")
    ap.add_argument("--eval-seed", type=int, default=0, help="seed of the evaluation episodes")
    ap.add_argument("--train-seed", type=int, default=0, help="seed of the training runs")
    ap.add_argument("--out", default="logs/fleet_study", help="results and training runs (OUT/runs/)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a learner setting changed from FleetDQNConfig() (repeatable), e.g. previous_position=true")
    ap.add_argument("--workers", type=int, default=1, help="worlds run side by side (one process and core each)")
    add_doc_arguments(ap, "fleet_learned",
                      "The learned fleet against the team optimum and the fleet baselines (issue 15)",
                      "docs/RESULTS.md")
    ap.add_argument("--report-only", action="store_true", help="re-render the report from finished worlds in --out")
    args = ap.parse_args()
    try:
        doc_path(args)
    except ValueError as exc:
        ap.error(str(exc))
    if args.workers < 1:
        ap.error(f"--workers must be >= 1, got {args.workers}")
    if not args.minutes > 0:
        ap.error(f"--minutes must be > 0, got {args.minutes}")
    try:
        learner_changes(args.set)
    except ValueError as exc:  # ConfigError is a ValueError: it names the key
        ap.error(str(exc))
    names = list(DEFAULT_WORLDS)
    if args.only:
        names = [v.strip() for v in args.only.split(",") if v.strip()]
        bad = [v for v in names if v not in WORLDS]
        if bad:
            ap.error(f"--only: unknown world(s) {bad}; worlds are {', '.join(WORLDS)}")
    out = ROOT / args.out
    if out.resolve().is_relative_to((ROOT / "models").resolve()):
        ap.error("--out must not be under models/ (the study never writes there)")
    out.mkdir(parents=True, exist_ok=True)
    _one_thread()
    t0 = time.perf_counter()
    done = {n: r for n in names if (r := finished(n, args, out)) is not None}
    if args.report_only:
        names = [n for n in names if n in done]
        if not names:
            ap.error(f"--report-only: no finished world in {out} matches these flags")
    from tqdm import tqdm

    # the costliest first (larger fleets and worlds evaluate longer)
    todo = sorted((n for n in names if n not in done), key=lambda n: -WORLDS[n]["n_users"] * WORLDS[n]["n_uavs"])
    with tqdm(total=len(names), initial=len(done), desc="fleet study", unit="world") as bar:
        if args.workers == 1:
            for n in todo:
                bar.set_postfix(world=n)
                done[n] = run_world(n, args, out)
                bar.update(1)
        else:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn"),
                                     initializer=_one_thread) as pool:
                jobs = {pool.submit(run_world, n, args, out): n for n in todo}
                for job in as_completed(jobs):
                    done[jobs[job]] = job.result()
                    bar.set_postfix(finished=jobs[job])
                    bar.update(1)
    results = [done[n] for n in names]
    (out / "results.json").write_text(json.dumps(results, indent=2))
    cmd = shlex.join(["python", "train/fleet_study.py", *(a for a in sys.argv[1:] if a != "--report-only")])
    head = (f"Made by `{cmd}` (rings, travel slots {TRAVEL_SLOTS}, gamma {GAMMA}; {args.minutes:g} CPU-minutes of "
            f"training per world with the fleet learner `FleetDQNConfig("
            + ", ".join(f"{k}={v!r}" for k, v in learner_changes(args.set).items()) + f")`, seed {args.train_seed}; "
            f"{args.episodes:,} evaluation episodes per policy from seed {args.eval_seed}, common random numbers, "
            "paired 95% CIs).\n\n")
    md = head + report(results)
    (out / "results.md").write_text(md)
    write_study_doc(args, md)
    print(md)
    print(f"{len(results)} world(s) in {time.perf_counter() - t0:.0f} s; files in {out}/")


if __name__ == "__main__":
    main()
