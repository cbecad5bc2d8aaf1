"""The manifest of the shipped checkpoints, ``models/manifest.json``, and the ``models/README.md`` made from it.

Each entry names a file of ``models/``, what it is for and the command that made it (written by hand), and
what was measured of it (written by ``--measure``): its mean discounted return from the standard start on
``episodes`` episodes of seed 0 with the 95% CI, and the reference it is measured against, the exact
optimum (one UAV, N <= 5: value iteration, ``cw-marl solve``) or the smallest valid upper bound
(``cw-marl bound``), with the command that gives it. ``check`` holds a short evaluation (200 episodes,
seed 0) made before the learners were merged into one loop; tests/test_models_manifest.py evaluates every
checkpoint again and requires the same return to the last digit.

    python -m cw_marl.models_manifest            # write models/README.md from the manifest
    python -m cw_marl.models_manifest --measure  # measure every entry again, then write the README
    python -m cw_marl.models_manifest --check    # exit 1 where the README is stale or a file has no entry
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cw_marl.models import FOLDER as MODELS  # the repository's models/ (package data cw_marl.models)

MANIFEST = MODELS / "manifest.json"
README = MODELS / "README.md"
MEASURE_EPISODES = 4000


def read(path: Path = MANIFEST) -> list[dict]:
    return json.loads(path.read_text())["checkpoints"]


def write(entries: list[dict], path: Path = MANIFEST) -> None:
    path.write_text(json.dumps({"checkpoints": entries}, indent=1) + "\n")


def describe(blob: dict) -> str:
    """A checkpoint's world in words, from its own ``world`` and ``learner`` entries."""
    w, gamma = blob["world"], blob["learner"]["gamma"]
    p, q = w["p"], w["q"]
    users = f"p = {_pattern(p)}, q = {_pattern(q)}"
    m = int(w.get("n_uavs", 1))
    fleet = f", {m} UAVs{' (shared team memory)' if w.get('share_observations') else ''}" if m > 1 else ""
    obs = "" if w.get("obs_mode", "local") == "local" else f", {w['obs_mode']} observations"
    return (f"{w['topology']} of {w['n_users']} users, {w['travel_slots']} travel slots per edge, {users}{fleet}{obs}, "
            f"gamma = {gamma}")


def _pattern(values: list) -> str:
    """A per-user list in words: one value, a repeated pattern, or the list."""
    for k in range(1, len(values)):
        if len(values) % k == 0 and values == values[:k] * (len(values) // k):
            return str(values[0]) if k == 1 else f"{values[:k]} repeated"
    return str(values)


def measure(entry: dict) -> dict:
    """The ``measured`` block of one entry (see the module docstring)."""
    from cw_marl import checkpoints
    from cw_marl.evaluate import evaluate
    from cw_marl.learners.offpolicy import reference_line

    path = MODELS / entry["file"]
    pol = checkpoints.load(path)
    ev = evaluate(pol.world, pol.batched, pol.gamma, episodes=MEASURE_EPISODES, seed=0)
    ref = reference_line(pol.world, pol.gamma) if pol.world.n_uavs == 1 else None
    out = {"episodes": MEASURE_EPISODES, "seed": 0, "mean_return": round(ev.mean_return, 4),
           "ci95": round(ev.ci95, 4),
           "command": f"cw-marl evaluate --model models/{entry['file']} --episodes {MEASURE_EPISODES} --seed 0"}
    if ref is not None:
        out["reference"] = {"kind": ref["kind"], "value": round(ref["value"], 4), "command": ref["command"]}
        out["fraction"] = round(ev.mean_return / ref["value"], 4)
    return out


def render(entries: list[dict]) -> str:
    lines = ["# Shipped checkpoints", "",
             "Generated from `models/manifest.json` by `python -m cw_marl.models_manifest` (measured by "
             "`python -m cw_marl.models_manifest --measure`); do not edit by hand.", "",
             "Load any of them with `cw_marl.load_policy(\"models/FILE\")` or `cw-marl evaluate --model models/FILE`. "
             "Return: the mean discounted return from the standard start, 95% CI, on the episodes given; against: "
             "the exact optimum (value iteration) or the smallest valid upper bound of the same world.", "",
             "| file | world | for | made by | return | against | fraction |",
             "|---|---|---|---|---|---|---|"]
    for e in entries:
        m = e.get("measured", {})
        ret = f"{m['mean_return']:.4f} +- {m['ci95']:.4f} ({m['episodes']:,} episodes)" if m else "not measured"
        ref = m.get("reference")
        against = f"{ref['kind']} {ref['value']:.4f} (`{ref['command']}`)" if ref else e.get("against", "")
        frac = (f"{100 * m['fraction']:.2f}% +- {100 * m['ci95'] / ref['value']:.2f}" if "fraction" in m else "")
        lines.append(f"| `{e['file']}` | {e['world']} | {e['purpose']} | `{e['made_by']}` | {ret} | {against} | "
                     f"{frac} |")
    lines += ["", "Measured with: `cw-marl evaluate --model models/FILE --episodes 4000 --seed 0` for the return, "
              "the command in the table for the reference.", ""]
    return "\n".join(lines)


def problems(entries: list[dict]) -> list[str]:
    """Files of models/ without an entry, entries without a file, and a README that is not the rendering."""
    files = {p.name for p in MODELS.glob("*.pt")}
    listed = [e["file"] for e in entries]
    out = [f"models/{f}: not in models/manifest.json" for f in sorted(files - set(listed))]
    out += [f"models/manifest.json lists {f}, which is not in models/" for f in listed if f not in files]
    out += [f"models/manifest.json lists {f} twice" for f in sorted(set(listed)) if listed.count(f) > 1]
    if not README.is_file() or README.read_text() != render(entries):
        out.append("models/README.md is not the rendering of models/manifest.json (python -m cw_marl.models_manifest)")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cw_marl.models_manifest", description=__doc__.splitlines()[0])
    ap.add_argument("--measure", action="store_true", help="measure every entry again")
    ap.add_argument("--check", action="store_true", help="exit 1 where the README is stale or a file has no entry")
    args = ap.parse_args(argv)
    entries = read()
    if args.check:
        found = problems(entries)
        for line in found:
            print(line, file=sys.stderr)
        return 1 if found else 0
    if args.measure:
        from tqdm import tqdm

        for e in tqdm(entries, desc="measuring", unit="model"):
            e["measured"] = measure(e)
        write(entries)
    README.write_text(render(entries))
    print(f"wrote {README}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
