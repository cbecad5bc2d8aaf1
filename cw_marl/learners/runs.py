"""Run folders: where a training run writes, how a run is found again, and its loggers.

Every run writes to a folder of its own, ``<logs>/runs/<name>-<UTC yyyymmdd-hhmmss>[-k]/`` (created
exclusively: two runs started in the same second get ``-2``, ``-3`` ...), and nowhere else. What goes in
it is :mod:`cw_marl.learners.offpolicy`'s. A checkpoint reaches ``models/`` only on request
(:func:`cw_marl.checkpoints.publish`, ``cw-marl promote RUN``), never over an existing file without
``force``.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import re
import shutil
import tempfile
import time
from pathlib import Path

from cw_marl.model.validation import ConfigError

#: run folders live under ``<logs>/runs/``; a folder's name is ``<name>-<UTC yyyymmdd-hhmmss>[-k]``
RUNS = "runs"
_STAMP = r"\d{8}-\d{6}(?:-\d+)?"
NAME = r"[A-Za-z0-9_.-]+"


class TrainingError(RuntimeError):
    """Training could not go on (e.g. a NaN loss); the run folder keeps the last good checkpoints."""



# ------------------------------------------------------------------------------------------ run folders
def new_run_dir(logs_dir: str | Path, name: str) -> Path:
    """Create ``<logs>/runs/<name>-<UTC time>/`` exclusively (``-2``, ``-3`` ... where it exists)."""
    if not re.fullmatch(NAME, name):
        raise ConfigError(f"run name must be letters, digits, '_', '-' or '.', got {name!r}")
    root = Path(logs_dir) / RUNS
    root.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    for k in range(1, 10_000):
        path = root / (f"{name}-{stamp}" if k == 1 else f"{name}-{stamp}-{k}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    raise RuntimeError(f"could not create a run folder for {name!r} under {root}")


def find_run(spec: str | Path, logs_dir: str | Path = "logs") -> Path:
    """A run folder from a path, a folder name under ``<logs>/runs/``, or a run name (its latest run)."""
    path = Path(spec)
    root = Path(logs_dir) / RUNS
    for cand in (path, root / str(spec)):
        if cand.is_dir() and (cand / "run.json").is_file():
            return cand
    name = str(spec)
    if root.is_dir() and re.fullmatch(NAME, name):
        runs = [d for d in root.iterdir() if d.is_dir() and re.fullmatch(re.escape(name) + "-" + _STAMP, d.name)
                and (d / "run.json").is_file()]
        if runs:
            return max(runs, key=lambda d: _stamp_key(d.name[len(name) + 1:]))
    raise ConfigError(f"{spec}: no such run (a run folder, or a run name with folders {root}/{name}-<time>/)")


def _stamp_key(stamp: str) -> tuple[str, int]:
    date, clock, *k = stamp.split("-")
    return f"{date}-{clock}", int(k[0]) if k else 1


def read_run(run_dir: str | Path) -> dict:
    """``run.json`` of a run folder."""
    path = Path(run_dir) / "run.json"
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{run_dir}: not a training run folder (run.json: {exc})") from None


def training_seconds(info: dict) -> float:
    """The seconds a run folder has trained, every invocation (``run.json``'s ``training_seconds``; a run
    written before that field, its ``seconds``)."""
    return float(info.get("training_seconds", info.get("seconds")) or 0.0)


def write_json(path: Path, obj: dict) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=1, default=str)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def check_publish_target(out: str | Path, force: bool) -> Path:
    """Refuse (``ConfigError``) to publish over an existing file without ``force``."""
    out = Path(out)
    if out.is_dir():
        raise ConfigError(f"--out {out}: is a folder; give the checkpoint's file path (e.g. models/NAME.pt)")
    if out.exists() and not force:
        raise ConfigError(f"--out {out}: exists; pass --force to replace it")
    return out


def publish_file(src: str | Path, out: str | Path, force: bool = False) -> Path:
    """:func:`cw_marl.checkpoints.publish` without the checkpoint check (a Q-table of ``cw-marl tabular``):
    the same atomic copy, never over an existing file without ``force``."""
    out = check_publish_target(out, force)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    os.close(fd)
    try:
        shutil.copyfile(src, tmp)
        os.chmod(tmp, 0o644)
        if force:
            os.replace(tmp, out)
        else:
            try:
                os.link(tmp, out)
            except FileExistsError:
                raise ConfigError(f"--out {out}: exists; pass --force to replace it") from None
    finally:
        Path(tmp).unlink(missing_ok=True)
    return out



# --------------------------------------------------------------------------------------------- logging
class RunLogger:
    """The run's numbers through torchrl's loggers: ``CSVLogger`` always (``<run>/csv/scalars/NAME.csv``,
    lines ``step,value``), ``TensorboardLogger`` when ``tensorboard`` is installed (``<run>/tensorboard/``).
    The step is the number of frames (decisions of one UAV, or slots of a fleet's env copies)."""

    def __init__(self, run_dir: Path):
        from torchrl.record.loggers import CSVLogger

        self.loggers = [CSVLogger(exp_name="csv", log_dir=str(run_dir))]
        if importlib.util.find_spec("tensorboard") is not None:
            from torchrl.record.loggers import TensorboardLogger

            self.loggers.append(TensorboardLogger(exp_name="tensorboard", log_dir=str(run_dir)))

    @property
    def kinds(self) -> list[str]:
        return [type(lg).__name__ for lg in self.loggers]

    def log(self, metrics: dict, step: int) -> None:
        finite = {k: float(v) for k, v in metrics.items() if v is not None and math.isfinite(float(v))}
        for lg in self.loggers:
            lg.log_metrics(finite, step=step)

    def close(self) -> None:
        for lg in self.loggers:
            lg.shutdown()
