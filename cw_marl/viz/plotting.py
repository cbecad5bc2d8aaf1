"""Small matplotlib helpers shared by the figure modules (PNG output, no display).

The figures are written to files, so the commands need no display: Agg, unless the user has chosen a
backend already (``MPLBACKEND``, as a Jupyter kernel sets it, or pyplot imported first, as
``%matplotlib inline`` does); a library must not take a notebook's inline plots away.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import matplotlib

if "matplotlib.pyplot" not in sys.modules and not os.environ.get("MPLBACKEND"):
    matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def new_figure():
    return plt.subplots(figsize=(6.4, 4.2))


def finish(fig, ax, path: Path, xlabel: str, ylabel: str, title: str, legend_size: int = 8, **legend) -> None:
    """Label, add the legend, save as PNG (120 dpi) and close."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=legend_size, **legend)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
