"""The shipped checkpoints, installed with the package as ``cw_marl.models`` (see setup.py).

This folder is the repository's ``models/``; ``models/README.md`` (made from ``manifest.json``) says what
each file is, how it was made and what it measures. Load one by name: ``cw_marl.load_policy("ring4_hetero")``.
"""

from pathlib import Path

#: the folder of the shipped checkpoints (this package's folder)
FOLDER = Path(__file__).resolve().parent
