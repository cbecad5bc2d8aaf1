"""``cw_marl.client`` is usable alone: importing it pulls in none of the heavy dependencies (issue 16, item 7)."""

import subprocess
import sys

HEAVY = ("torch", "numba", "pettingzoo", "numpy", "fastapi")


def _loaded_after(code: str) -> list[str]:
    probe = f"{code}; import sys; print(' '.join(m for m in {HEAVY!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, check=True)
    return out.stdout.split()


def test_client_imports_without_numba_pettingzoo_or_torch():
    assert _loaded_after("import cw_marl.client") == []
    assert _loaded_after("from cw_marl.client import PolicyClient, RemotePolicy") == []


def test_top_level_names_still_resolve_on_demand():
    # the probe is not vacuous: the lazy names do pull the heavy modules in when asked for
    loaded = _loaded_after("import cw_marl; cw_marl.ChaseOrWaitEnv; from cw_marl import make_world")
    assert "numba" in loaded and "pettingzoo" in loaded
    assert subprocess.run([sys.executable, "-c", "import cw_marl; cw_marl.no_such_name"],
                          capture_output=True, timeout=120).returncode == 1
