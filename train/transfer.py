"""Transfer: one size-independent network trained on N = 16 worlds, run on unseen N = 64 and 128 (issue 14).

The must-show: the ``per_user`` network (:mod:`cw_marl.learners.networks`), trained on N = 16 worlds of a
family, then run on unseen N = 64 and N = 128 worlds of the same family, reaches >= 95% of a network
trained on that world for the same minutes.

- **Targets**: for each family (ring, line, geometric) and N in (64, 128) the world of the many-users study
  (:mod:`cw_marl.model.draws`, ``train/many_users.py``) with that N and topology: draws 9, 10, 11 (N = 64)
  and 12, 13, 14 (N = 128) of seed ``--seed``.
- **Reference**: the network trained on the target world itself: the many-users study's checkpoint of that
  draw (``STUDY/draw<id>.train.json``, the default GRU network and learner settings), used only where it
  was trained on that very draw for ``--minutes``; otherwise this script trains it the study's way
  (``many_users.train_draw``) into ``OUT``.
- **Training worlds**: N = 16, same family (topology, user mixture, travel rule) and the target's discount
  (a Q-network is trained for one ``gamma``). The study's N = 16 draw of a family (draw ``3 + b``) has the
  discount of its N = 128 draw (``12 + b``), so it is the N = 128 targets' training world; for the N = 64
  targets a fresh N = 16 world is drawn the draws' way (:func:`training_draw`). One ``per_user`` network per
  target (``DQNConfig(gamma=..., network="per_user", **PER_USER)``: the users' model as inputs and cells of
  32, default settings otherwise; ``--set KEY=VALUE`` changes them, e.g. ``--set user_model=false``),
  ``--minutes`` each, into ``OUT/runs/``. The per_user network never trains at N = 64 or 128 (its replay
  at N = 128 would be about 13.7 GB).
- **Evaluation**: the per_user checkpoint on the target world, the reference on it, on the same episodes
  (common random numbers: seed ``--eval-seed``, ``--episodes``, the evaluator's default batch size, as the
  study), the paired ratio per_user / reference with its 95% CI (delta method, ``paired_ratio``); pass =
  ratio >= 0.95. The per_user network on its own N = 16 world too (its in-distribution return).

Writes ``OUT/transfer-<family>-<N>.json`` per finished target (a rerun skips it when the settings and the
reference match: resumable; finished trainings are reused through their ``*.train.json`` markers), and
``OUT/results.json`` and ``OUT/results.md``. ``--write-docs`` puts the table into docs/RESULTS.md (section
``--section``, default ``many_users_transfer``); only the full study should do that.

    python train/transfer.py --minutes 10 --episodes 1000 --workers 2 --out logs/transfer_user_model --write-docs
    python train/transfer.py --minutes 0.2 --episodes 200 --only ring:64 --study logs/x --out logs/transfer_smoke
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "train"))

import many_users  # noqa: E402  (train/many_users.py: the study whose checkpoints are the references)

from cw_marl.evaluate import evaluate, paired_ratio  # noqa: E402
from cw_marl.model import draws as world_draws  # noqa: E402
from cw_marl.viz.results_doc import add_doc_arguments, doc_path, write_study_doc  # noqa: E402

#: the user count of the training worlds
TRAIN_USERS = 16
#: the unseen user counts of the targets
TARGET_USERS = (64, 128)
#: a per_user run must reach this fraction of the reference
PASS_RATIO = 0.95
#: the per_user network's settings here (``--set`` changes them): each cell fed its user's belief, b_H and
#: lambda (``user_model``, docs/dqn.md), and cells of 32 (about 2x the decisions of 64 in the same minutes);
#: measured in docs/RESULTS.md, "Many users: one network for any N"
PER_USER = {"user_model": True, "encoder": 32, "hidden": 32, "head": 32}
#: fresh N = 16 training worlds use ``numpy.random.default_rng([seed, TRANSFER_STREAM, b, gamma index])``
#: (a seed sequence of another length than the study's ``[seed, i]``: a stream of its own)
TRANSFER_STREAM = 14


def study_draw_id(n_users: int, b: int) -> int:
    """The many-users study's draw id of user count ``n_users`` and topology index ``b`` (``a * 3 + b``)."""
    return world_draws.DRAW_USERS.index(n_users) * len(world_draws.DRAW_TOPOLOGIES) + b


def targets(seed: int = world_draws.STUDY_SEED) -> list[dict]:
    """The six target draws: every family at every N of :data:`TARGET_USERS` (the study's draws 9 to 14)."""
    return [world_draws.draw(study_draw_id(n, b), seed) for n in TARGET_USERS
            for b in range(len(world_draws.DRAW_TOPOLOGIES))]


def training_draw(target: dict) -> dict:
    """The N = 16 training world of ``target``: same family and seed, the target's ``gamma``.

    The study's N = 16 draw of the family where its discount is the target's (the N = 128 targets);
    otherwise a fresh one drawn as :func:`cw_marl.model.draws.draw` does (travel slots from
    ``RING_TRAVEL_SLOTS`` or a graph seed, then the users of the mixture), from its own random stream
    ``[seed, TRANSFER_STREAM, b, gamma index]``: deterministic, and no draw of the study."""
    b = world_draws.DRAW_TOPOLOGIES.index(target["topology"])
    seed, gamma = target["seed"], target["gamma"]
    study = world_draws.draw(study_draw_id(TRAIN_USERS, b), seed)
    if study["gamma"] == gamma:
        return {**study, "source": f"study draw {study['id']}"}
    g = world_draws.DRAW_GAMMAS.index(gamma)
    rng = np.random.default_rng([seed, TRANSFER_STREAM, b, g])
    out: dict = {"id": f"t{b}{g}", "seed": seed, "topology": target["topology"], "n_users": TRAIN_USERS,
                 "gamma": gamma}
    if target["topology"] == "geometric":
        out["graph_seed"] = int(rng.integers(0, 2**31 - 1))
    else:
        out["travel_slots"] = int(rng.choice(world_draws.RING_TRAVEL_SLOTS))
    out["kinds"], out["p"], out["q"] = world_draws.draw_users(TRAIN_USERS, rng)
    out["source"] = f"fresh (stream [{seed}, {TRANSFER_STREAM}, {b}, {g}])"
    return out


def key(target: dict) -> str:
    return f"{target['topology']}-{target['n_users']}"


def settings_key(args: argparse.Namespace) -> dict:
    """What a finished target's numbers depend on besides the target and its reference (a match: skip it)."""
    key = {"minutes": args.minutes, "episodes": args.episodes, "eval_seed": args.eval_seed, "seed": args.seed,
           "clock": many_users.TRAIN_CLOCK}
    if args.per_user_changes:  # the per_user settings other than DQNConfig's defaults (absent: none, as before)
        key["per_user"] = args.per_user_changes
    return key


def per_user_changes(pairs: list[str]) -> dict:
    """The per_user network's changes from ``DQNConfig()``: :data:`PER_USER`, then the ``--set KEY=VALUE``
    pairs (VALUE read as JSON), checked at once; a key set back to ``DQNConfig``'s default drops out.
    ``gamma`` (the target's) and ``network`` (per_user) are not settings here."""
    from dataclasses import fields

    from cw_marl.learners.dqn import DQNConfig
    from cw_marl.model.validation import ConfigError, parse_settings

    out = parse_settings(pairs)
    for fixed in ("gamma", "network"):
        if fixed in out:
            raise ConfigError(f"--set: {fixed} is fixed here (the target's discount; the per_user network)")
    DQNConfig.from_dict({"gamma": 0.9, "network": "per_user", **PER_USER, **out})  # bad: one line
    # the fields' declared defaults, not a built config's: updates_per_collect = None resolves by gamma, so
    # an explicit value must stay even where it equals what gamma 0.9 would resolve to
    from cw_marl.learners.dqn import NETWORK_SIZES

    default = {f.name: f.default for f in fields(DQNConfig)}
    default["encoder"], default["head"] = NETWORK_SIZES["per_user"]  # a size left at None is the network's
    return {k: v for k, v in sorted({**PER_USER, **out}.items()) if v != default[k]}


def _marker_ok(path: Path, d: dict, minutes: float, learner: dict) -> dict | None:
    """A training marker (``*.train.json``) of draw ``d`` for ``minutes`` with the learner settings
    ``learner`` (as trained: :func:`many_users.trained_learner`, the checkpoint's where the marker has none)
    whose checkpoint exists, else None: a run of other learner defaults is not reused.

    The checkpoint is the recorded path, else the same run folder and file name under the marker's folder's
    ``runs/`` (an output folder moved or copied elsewhere); ``model`` is set to the one found."""
    if not path.is_file():
        return None
    done = json.loads(path.read_text())
    if (done.get("draw") != d or done.get("minutes") != minutes or done.get("clock") != many_users.TRAIN_CLOCK
            or not done.get("model")):
        return None
    model = Path(done["model"])
    moved = path.parent / "runs" / Path(done.get("run_dir", "")).name / model.name
    found = next((m for m in (model, moved) if m.is_file()), None)
    if found is None:
        return None
    done = {**done, "model": str(found)}
    return done if many_users.trained_learner(done, path.parent) == learner else None


def study_reference(target: dict, args: argparse.Namespace) -> dict | None:
    """The study's trained network of the target draw (``STUDY/draw<id>.train.json``), where it fits."""
    from cw_marl.learners.dqn import DQNConfig

    return _marker_ok(Path(args.study_dir) / f"draw{target['id']}.train.json", target, args.minutes,
                      DQNConfig(gamma=target["gamma"]).for_world(world_draws.world(target)).to_dict())


def reference(target: dict, world, args: argparse.Namespace, out: Path) -> dict:
    """The network trained on the target world for ``--minutes``: the study's, else one trained here the
    study's way (``many_users.train_draw``: default network and settings, into ``OUT``)."""
    found = study_reference(target, args)
    if found is not None:
        return {**found, "from": "study"}
    return {**many_users.train_draw(target, world, args, out), "from": "trained here"}


def train_per_user(d: dict, args: argparse.Namespace, out: Path) -> dict:
    """The per_user network of training world ``d`` (N = 16): a finished earlier run with the same minutes,
    or a new one (default learner settings, ``d``'s discount)."""
    from cw_marl.learners.dqn import DQNConfig
    from cw_marl.learners.dqn_train import train

    if d["n_users"] != TRAIN_USERS:  # its replay grows with N: about 13.7 GB at N = 128
        raise ValueError(f"per_user trains on N = {TRAIN_USERS} only, got n_users = {d['n_users']}")
    changes = args.per_user_changes
    name = f"per_user-{d['topology']}{d['n_users']}-g{d['gamma']}" + "".join(
        f"-{k}{str(v).lower()}" for k, v in sorted(changes.items()))  # another setting: another marker
    marker = out / f"{name}.train.json"
    # resolved as a run records it (the sizes left out are the per_user network's own)
    cfg = DQNConfig.from_dict({"gamma": d["gamma"], "network": "per_user", **changes}).for_world(world_draws.world(d))
    done = _marker_ok(marker, d, args.minutes, cfg.to_dict())
    if done is not None:
        return done
    res = train(world_draws.world(d), cfg, name, logs_dir=out, minutes=args.minutes, clock=many_users.TRAIN_CLOCK,
                progress=not args.quiet, reference=False)
    done = {"draw": d, "minutes": args.minutes, "clock": many_users.TRAIN_CLOCK, "network": "per_user",
            "model": str(res.model_path),
            "run_dir": str(res.run_dir), "frames": res.frames, "slots": res.slots, "updates": res.updates,
            "seconds": res.seconds, "best_eval_return": res.best_eval, "stopped_by": res.stopped_by,
            "learner": cfg.to_dict()}
    marker.write_text(json.dumps(done, indent=2))
    return done


def _ev(e) -> dict:
    return {"mean_return": e.mean_return, "ci95": e.ci95, "hit_rate": e.hit_rate, "episodes": e.episodes}


def run_target(target: dict, args: argparse.Namespace, out: Path) -> dict:
    """Train (or reuse) the per_user network and the reference of one target, evaluate, write the result."""
    from cw_marl import load_policy
    from cw_marl.learners.dqn_policy import read_checkpoint

    world = world_draws.world(target)
    gamma = target["gamma"]
    train_d = training_draw(target)
    per_user = train_per_user(train_d, args, out)
    ref = reference(target, world, args, out)
    ref_blob = read_checkpoint(ref["model"])
    if ref_blob["world"] != world.env_kwargs() or ref_blob["learner"]["gamma"] != gamma:
        raise ValueError(f"{ref['model']}: the reference was not trained on target {key(target)} at gamma {gamma}")
    ep = {"episodes": args.episodes, "seed": args.eval_seed}  # the study's episodes (common random numbers)
    t = time.perf_counter()
    own = evaluate(world_draws.world(train_d), load_policy(per_user["model"]).batched, gamma, **ep)
    t_own = time.perf_counter() - t
    t = time.perf_counter()
    moved = evaluate(world, load_policy(per_user["model"], world).batched, gamma, **ep)
    t_moved = time.perf_counter() - t
    t = time.perf_counter()
    refev = evaluate(world, load_policy(ref["model"]).batched, gamma, **ep)
    t_ref = time.perf_counter() - t
    ratio, ci = paired_ratio(moved, refev)
    result = {"key": key(target), "target": target, "training_world": train_d, "gamma": gamma,
              "settings": settings_key(args), "world": world.env_kwargs(),
              "per_user": {"train": per_user, "own_world": _ev(own), "target": _ev(moved)},
              "reference": {"train": ref, "network": ref_blob["learner"].get("network", "gru"), "target": _ev(refev)},
              "ratio": ratio, "ratio_ci95": ci, "pass": bool(ratio >= PASS_RATIO),
              "pass_beyond_ci": bool(ratio - ci >= PASS_RATIO),
              "eval_seconds": {"per_user_own": t_own, "per_user_target": t_moved, "reference": t_ref}}
    (out / f"transfer-{key(target)}.json").write_text(json.dumps(result, indent=2))
    return result


def train_target_only(target: dict, args: argparse.Namespace, out: Path) -> dict:
    """``--train-only``: the per_user network of ``target``'s training world, nothing evaluated."""
    return train_per_user(training_draw(target), args, out)


def finished(target: dict, args: argparse.Namespace, out: Path) -> dict | None:
    """The earlier result of ``target``, where its settings match and its reference is still the one to use
    (a study checkpoint that appeared since replaces one trained here)."""
    path = out / f"transfer-{key(target)}.json"
    if not path.is_file():
        return None
    r = json.loads(path.read_text())
    if r.get("target") != target or r.get("settings") != settings_key(args):
        return None
    study = study_reference(target, args)
    if study is not None and r["reference"]["train"]["model"] != study["model"]:
        return None
    return r


def _ret(e: dict) -> str:
    return f"{e['mean_return']:.3f} ± {e['ci95']:.3f}"


def table(results: list[dict]) -> str:
    lines = ["| family | N | gamma | travel (target / training world) | training world (N = 16) | per_user on its "
             "N = 16 world | reference on the target | per_user on the target | per_user / reference ± 95% CI | "
             f">= {PASS_RATIO:.0%} | decisions trained (per_user / reference) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]

    def travel(d: dict) -> str:
        return f"n = {d['travel_slots']}" if "travel_slots" in d else f"graph seed {d['graph_seed']}"

    for r in results:
        t, w = r["target"], r["training_world"]
        pu, ref = r["per_user"], r["reference"]
        verdict = ("yes" if r["pass_beyond_ci"] else "yes (point)") if r["pass"] else "no"
        lines.append(f"| {t['topology']} | {t['n_users']} | {t['gamma']} | {travel(t)} / {travel(w)} | "
                     f"{w['source']} | {_ret(pu['own_world'])} | {ref['network']} ({ref['train']['from']}) "
                     f"{_ret(ref['target'])} | {_ret(pu['target'])} | "
                     f"{100 * r['ratio']:.2f}% ± {100 * r['ratio_ci95']:.2f} | {verdict} | "
                     f"{pu['train']['frames']:,} / {ref['train']['frames']:,} |")
    n_pass = sum(r["pass"] for r in results)
    lines.append("")
    lines.append(f"{n_pass} of {len(results)} target(s) at >= {PASS_RATIO:.0%} of the reference (point estimate; "
                 f"'yes' where the ratio's 95% CI lies above it too).")
    return "\n".join(lines) + "\n"


def parse_only(spec: str, ap: argparse.ArgumentParser) -> set[str]:
    """``--only ring:128,line`` -> the keys ``ring-128``, ``line-64``, ``line-128``."""
    keys = set()
    for tok in filter(None, (s.strip() for s in spec.split(","))):
        family, _, n = tok.partition(":")
        if family not in world_draws.DRAW_TOPOLOGIES:
            ap.error(f"--only: unknown family {family!r} in {tok!r}; families: "
                     f"{', '.join(world_draws.DRAW_TOPOLOGIES)}")
        if n and n not in {str(v) for v in TARGET_USERS}:
            ap.error(f"--only: N must be one of {', '.join(map(str, TARGET_USERS))}, got {n!r} in {tok!r}")
        keys |= {f"{family}-{v}" for v in TARGET_USERS if not n or str(v) == n}
    if not keys:
        ap.error("--only: give family[:N] items, e.g. ring:128,line")
    return keys


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=None, help="comma-separated targets family[:N], e.g. ring:128,line")
    ap.add_argument("--minutes", type=float, default=10.0,
                    help="training per network (both kinds): one core's CPU minutes")
    ap.add_argument("--episodes", type=int, default=4000, help="evaluation episodes (common random numbers)")
    ap.add_argument("--eval-seed", type=int, default=0, help="seed of the evaluation episodes")
    ap.add_argument("--seed", type=int, default=world_draws.STUDY_SEED, help="seed of the world draws (the study's)")
    ap.add_argument("--study", default="logs/many_users",
                    help="the many-users study's output folder, whose draw<id>.train.json name the references")
    ap.add_argument("--out", default="logs/transfer", help="results and training runs (OUT/runs/)")
    add_doc_arguments(ap, "many_users_transfer", "Many users: one network for any N (issue 14, transfer)",
                      "docs/notes/results_history.md")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.add_argument("--workers", type=int, default=1, help="targets run side by side (one process and core each)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a per_user learner setting changed from DQNConfig() (repeatable), e.g. user_model=true; "
                         "the references keep the study's")
    ap.add_argument("--train-only", action="store_true",
                    help="only train the per_user networks (e.g. while the study still trains the references); "
                         "a later run without it reuses them")
    args = ap.parse_args()
    try:
        doc_path(args)
    except ValueError as exc:
        ap.error(str(exc))
    from tqdm import tqdm

    if args.workers < 1:
        ap.error(f"--workers must be >= 1, got {args.workers}")
    if not (args.minutes > 0 and np.isfinite(args.minutes)):
        ap.error(f"--minutes must be a number > 0, got {args.minutes}")
    if args.episodes < 2:
        ap.error(f"--episodes must be >= 2 (a CI needs two), got {args.episodes}")
    if args.eval_seed < 0 or args.seed < 0:
        ap.error(f"--eval-seed and --seed must be >= 0, got {args.eval_seed} and {args.seed}")
    from cw_marl.model.validation import ConfigError

    try:
        args.per_user_changes = per_user_changes(args.set)
    except ConfigError as exc:
        ap.error(str(exc))
    many_users._one_thread()
    out = ROOT / args.out
    if out.resolve().is_relative_to((ROOT / "models").resolve()):
        ap.error("--out must not be under models/ (the study never writes there)")
    args.study_dir = str(ROOT / args.study)  # an absolute --study stays as given
    out.mkdir(parents=True, exist_ok=True)
    ts = targets(args.seed)
    if args.only:
        keys = parse_only(args.only, ap)
        ts = [t for t in ts if key(t) in keys]
    t0 = time.perf_counter()
    done = {key(t): r for t in ts if (r := finished(t, args, out)) is not None}
    todo = sorted((t for t in ts if key(t) not in done), key=lambda t: (-t["n_users"], -t["gamma"]))
    job_fn = train_target_only if args.train_only else run_target
    with tqdm(total=len(ts), initial=len(done), desc="transfer", unit="target", disable=args.quiet or None) as bar:
        if args.workers == 1:
            for t in todo:
                bar.set_postfix(target=key(t))
                done[key(t)] = job_fn(t, args, out)
                bar.update(1)
        else:  # one process per target at a time, one torch thread each (like train/many_users.py)
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor, as_completed

            args.quiet = True  # no nested bars from the workers
            with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn"),
                                     initializer=many_users._one_thread) as pool:
                jobs = {pool.submit(job_fn, t, args, out): key(t) for t in todo}
                for job in as_completed(jobs):
                    done[jobs[job]] = job.result()
                    bar.set_postfix(finished=jobs[job])
                    bar.update(1)
    if args.train_only:
        print(f"trained {len(todo)} per_user network(s) in {time.perf_counter() - t0:.0f} s; files in {out}/")
        return
    results = [done[key(t)] for t in ts]
    (out / "results.json").write_text(json.dumps(results, indent=2))
    cmd = "python train/transfer.py " + shlex.join(sys.argv[1:])
    per_user = ", ".join(f"{k} = {json.dumps(v)}" for k, v in args.per_user_changes.items()) or "default settings"
    md = (f"Made by `{cmd}` (draw seed {args.seed}, evaluation seed {args.eval_seed}, {args.episodes:,} episodes "
          f"per network on common random numbers, {args.minutes:g} minutes of training per network; the "
          f"references: the default learner settings, trained on the target itself; per_user: {per_user}, "
          f"trained on N = {TRAIN_USERS} only).\n\n"
          + table(results))
    (out / "results.md").write_text(md)
    write_study_doc(args, md)
    print(md)
    print(f"{len(results)} target(s) in {time.perf_counter() - t0:.0f} s; files in {out}/")


if __name__ == "__main__":
    main()
