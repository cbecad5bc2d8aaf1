"""Learning curves of training runs (one UAV or a fleet): evaluation return against frames, with the reference line.

Reads only what a run wrote (``run.json`` and ``evaluations.csv`` in ``logs/runs/<name>-<time>/``, see
:mod:`cw_marl.learners.offpolicy`): no training, solving or evaluation happens here. The reference line is
the one the run stored: the exact optimum from the standard start where the world is solvable, or an upper
bound, or none.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cw_marl.model.validation import ConfigError
from cw_marl.viz.plotting import finish, new_figure


@dataclass
class RunCurve:
    """One run's evaluations: decisions trained ``frames``, mean return and its 95% CI half-width."""

    name: str
    folder: Path
    frames: np.ndarray
    eval_return: np.ndarray
    eval_ci95: np.ndarray
    reference: dict | None
    world: dict


def read_curve(run_dir: str | Path) -> RunCurve:
    """The evaluations of one run folder (``ConfigError`` naming the folder where it is not one)."""
    run_dir = Path(run_dir)
    try:
        info = json.loads((run_dir / "run.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{run_dir}: not a training run folder (run.json: {exc})") from None
    rows = []
    path = run_dir / "evaluations.csv"
    if path.is_file():
        with path.open(newline="") as f:
            rows = [r for r in csv.DictReader(f) if r.get("eval_return") not in (None, "", "nan")]
    return RunCurve(str(info.get("name", run_dir.name)), run_dir,
                    np.array([int(r["frames"]) for r in rows], dtype=np.int64),
                    np.array([float(r["eval_return"]) for r in rows]),
                    np.array([float(r["eval_ci95"]) for r in rows]), info.get("reference"), info.get("world", {}))


def plot_curves(curves: Sequence[RunCurve], out: str | Path, title: str | None = None) -> Path:
    """Overlay the runs' curves (mean and 95% CI band) with each distinct reference line once."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = new_figure()
    colors = [f"C{i % 10}" for i in range(len(curves))]
    seen: dict[tuple, str] = {}
    for c, color in zip(curves, colors, strict=True):
        label = c.name if len(curves) == 1 else c.folder.name
        if len(c.frames):
            ax.plot(c.frames, c.eval_return, marker="o", ms=3, lw=1.4, color=color, label=label)
            ax.fill_between(c.frames, c.eval_return - c.eval_ci95, c.eval_return + c.eval_ci95, color=color,
                            alpha=0.15, lw=0)
        else:
            ax.plot([], [], color=color, label=f"{label} (no evaluation yet)")
        ref = c.reference
        if ref and ref.get("value") is not None and math.isfinite(float(ref["value"])):
            key = (ref.get("kind"), round(float(ref["value"]), 9))
            if key not in seen:
                seen[key] = color
                what = "exact optimum" if ref.get("kind") == "optimum" else "upper bound"
                ax.axhline(float(ref["value"]), color="k" if len(curves) == 1 else color, ls="--", lw=1.0,
                           label=f"{what} {float(ref['value']):.4f}")
    if title is None:
        title = (f"{curves[0].name}: evaluation return" if len(curves) == 1
                 else f"{len(curves)} runs: evaluation return")
    finish(fig, ax, out, "decisions trained (frames)", "mean discounted return (95% CI)", title)
    return out


def write_learning_curve(run_dir: str | Path) -> Path:
    """``<run>/learning_curve.png`` from the run's own files."""
    return plot_curves([read_curve(run_dir)], Path(run_dir) / "learning_curve.png")
