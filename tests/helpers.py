"""Helpers shared by the test modules (tests/ is on sys.path under pytest's default import mode)."""

import shutil
import sys
from pathlib import Path

from cw_marl.cli import main


def run(capsys, *argv):
    """``cw-marl ARGV`` in-process: ``(exit code, stdout, stderr)``."""
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def rerun_binary() -> str:
    """The venv's ``rerun`` (rerun-sdk's viewer and tools), else the one on PATH."""
    exe = Path(sys.executable).parent / "rerun"
    return str(exe) if exe.exists() else shutil.which("rerun")
