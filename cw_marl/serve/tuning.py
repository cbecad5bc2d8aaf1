"""Process settings of ``cw-marl serve`` once its models are loaded (kept out of the CLI, which only calls)."""

from __future__ import annotations

import gc


def tune_gc_for_serving() -> None:
    """Collect once, then freeze what is alive (the loaded models and libraries never become garbage: keep
    them out of every later collection) and collect the short-lived request objects less often (tail
    latency of the act path)."""
    gc.collect()
    gc.freeze()
    gc.set_threshold(100_000, 50, 1000)
