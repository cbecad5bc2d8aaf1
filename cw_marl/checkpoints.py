"""Checkpoints: what a ``.pt`` file is, how it becomes a policy, and how one is found for a world.

This module is the one place that decides what kind of checkpoint a file is. :data:`FORMATS` maps each
format (the file's ``"format"`` entry, with the version its writer declares) to the loader that turns it
into a :class:`~cw_marl.learners.loaded.LoadedPolicy`; every command, the registry, the policy service
and ``cw_marl.load_policy`` go through :func:`load`. (Each loader still checks that a file is its own
format, so it refuses a wrong file when called directly.) A file of an unknown format, or of a format version this
cw-marl does not read, is refused with one :class:`~cw_marl.model.validation.ConfigError` line; it is
never half-loaded.

:func:`find` is the one matching rule for "a checkpoint of this world": the same decision problem (users,
graph, travel, fleet size and shared memory; :func:`cw_marl.model.worlds.world_key`, floats to 1e-12),
the same ``gamma`` (``math.isclose``), and of the files that match, a ``local``-observation one first,
then the first by name.

:func:`resolve` turns what a user typed into a file: a path that exists, else the name of a shipped
checkpoint (``"ring4_hetero"`` or ``"ring4_hetero.pt"``, package data ``cw_marl.models``: the repository's
``models/`` in a clone, installed with the wheel elsewhere; :func:`shipped_models`). :func:`read` and
:func:`load` take either.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass
from pathlib import Path

from cw_marl.learners.loaded import LoadedPolicy
from cw_marl.model.config import WorldConfig, make_world
from cw_marl.model.validation import ConfigError


@dataclass(frozen=True)
class Format:
    name: str        # the checkpoint's "format" entry
    version: int     # the "format_version" this cw-marl reads
    kind: str        # the registry name of the policy it holds
    loader: str      # "module:Class": (path, world=None) -> LoadedPolicy
    keys: tuple[str, ...] = ("world", "learner", "model")
    reads_gamma: bool = False  # the loader takes the discount to act for (a universal network reads it)

    def load(self, path: str | Path, world: WorldConfig | None = None, gamma: float | None = None) -> LoadedPolicy:
        module, _, name = self.loader.partition(":")
        loader = getattr(importlib.import_module(module), name)
        return loader(path, world, gamma) if self.reads_gamma else loader(path, world)


def _formats() -> dict[str, Format]:
    from cw_marl.learners import dqn_policy, fleet_train

    return {f.name: f for f in (
        Format(dqn_policy.FORMAT, dqn_policy.FORMAT_VERSION, "dqn", "cw_marl.learners.dqn_policy:LoadedDQNPolicy",
               reads_gamma=True),
        Format(fleet_train.FORMAT, fleet_train.FORMAT_VERSION, "fleet_dqn",
               "cw_marl.learners.fleet_train:LoadedFleetPolicy", ("world", "learner", "model", "n_uavs")),
    )}


#: every checkpoint format, by its ``"format"`` entry (names and versions are their writers' constants)
FORMATS: dict[str, Format] = _formats()


def shipped_models() -> Path:
    """The folder of the checkpoints shipped with cw-marl (package data ``cw_marl.models``)."""
    from cw_marl.models import FOLDER

    return FOLDER


def resolve(path_or_name: str | Path) -> Path:
    """A checkpoint file from a path, or from the name of a shipped checkpoint (with or without ``.pt``).

    A path that exists wins; a bare name (no folder) that names no file is looked up among
    :func:`shipped_models`; anything else is refused in one line that lists the shipped names."""
    path = Path(path_or_name)
    if path.exists() or len(path.parts) != 1:
        return path
    shipped = shipped_models() / (path.name if path.suffix == ".pt" else f"{path.name}.pt")
    if shipped.is_file():
        return shipped
    names = ", ".join(sorted(p.stem for p in shipped_models().glob("*.pt")))
    raise ConfigError(f"{path_or_name}: no such checkpoint file, nor a shipped checkpoint (shipped: {names})")


def read(path: str | Path) -> dict:
    """The checkpoint's contents (``torch.load(weights_only=True)``), checked against :data:`FORMATS`;
    ``path`` may name a shipped checkpoint (:func:`resolve`)."""
    from cw_marl.learners.dqn_policy import load_blob

    path = resolve(path)
    blob = load_blob(path)
    fmt = FORMATS.get(blob.get("format")) if isinstance(blob, dict) else None
    if fmt is None:
        raise ConfigError(f"{path}: not a cw-marl checkpoint (formats: {', '.join(FORMATS)})")
    if blob.get("format_version") != fmt.version:
        raise ConfigError(f"{path}: {fmt.name} format version {blob.get('format_version')!r}, this cw-marl reads "
                          f"version {fmt.version}")
    for key in fmt.keys:
        if key not in blob:
            raise ConfigError(f"{path}: checkpoint lacks {key!r}")
    return blob


def format_of(path: str | Path) -> Format:
    """The :class:`Format` of a readable checkpoint (ConfigError otherwise)."""
    return FORMATS[read(path)["format"]]


def load(path: str | Path, world: WorldConfig | None = None, gamma: float | None = None) -> LoadedPolicy:
    """Any checkpoint as a :class:`~cw_marl.learners.loaded.LoadedPolicy`; ``world`` flies it on another
    world than its own where its network can (a per_user DQN on any N and graph; otherwise refused in one
    line naming the field). ``gamma``: the discount to act for, read by a universal network
    (``models/universal.pt``: the discount is one of its inputs); every other checkpoint acts as trained.
    ``path`` may name a shipped checkpoint (:func:`resolve`)."""
    path = resolve(path)
    return format_of(path).load(path, world, gamma)


def world_of(blob: dict) -> WorldConfig:
    """The world a checkpoint was trained on."""
    return make_world(**blob["world"])


def find(world: WorldConfig, gamma: float, folder: str | Path, kind: str | None = None) -> Path | None:
    """The checkpoint in ``folder`` for ``world`` and ``gamma`` by the module's one matching rule (of the
    :class:`Format` ``kind`` only, if given), or None."""
    from cw_marl.model.worlds import same_key, world_key

    want = world_key(world)
    found = []
    root = Path(folder)
    for path in sorted(root.glob("*.pt")) if root.is_dir() else []:
        try:
            blob = read(path)
            trained = world_of(blob)
        except (ConfigError, TypeError):  # not a checkpoint of ours, or a world that no longer builds
            continue
        if kind is not None and FORMATS[blob["format"]].kind != kind:
            continue
        if not math.isclose(float(blob["learner"].get("gamma", -1)), gamma):
            continue
        if same_key(world_key(trained), want):
            found.append((trained.obs_mode != "local", path.name, path))
    return min(found)[2] if found else None


# ------------------------------------------------------------------------------------------- publishing
def publish(src: str | Path, out: str | Path, force: bool = False) -> Path:
    """Copy the checkpoint ``src`` to ``out`` atomically; without ``force`` never over an existing file.
    ``src`` must be a readable checkpoint (:func:`read`), not any file.

    The copy goes to a unique temporary file in ``out``'s folder first, then ``os.link`` (fails where ``out``
    exists, even if it appeared a moment ago) or, with ``force``, ``os.replace``."""
    from cw_marl.learners.runs import publish_file

    read(src)
    return publish_file(src, out, force)


def promote(run: str | Path, out: str | Path | None = None, force: bool = False, logs_dir: str | Path = "logs",
            models_dir: str | Path = "models") -> Path:
    """Publish a run's ``best.pt`` (default ``models/<run name>.pt``); never over a file without ``force``."""
    from cw_marl.learners.runs import find_run, read_run

    run_dir = find_run(run, logs_dir)
    best = run_dir / "best.pt"
    if not best.is_file():
        raise ConfigError(f"{run_dir}: has no best.pt yet (no evaluation finished)")
    target = Path(out) if out is not None else Path(models_dir) / f"{read_run(run_dir)['name']}.pt"
    return publish(best, target, force)
