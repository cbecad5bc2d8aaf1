import os

import pytest

os.environ.setdefault("NUMBA_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".venv", "numba_cache"))


_CPU: dict = {}


def _cpu_seconds() -> float:
    import resource

    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def pytest_runtest_setup(item):
    if os.environ.get("CW_MARL_DURATIONS"):
        _CPU[item.nodeid] = _cpu_seconds()


def pytest_runtest_logreport(report):
    """With CW_MARL_DURATIONS=FILE, append each test phase's wall and CPU seconds (this process and its
    waited-for children; setup included in the call line) as it finishes: a partial run still tells which
    tests are slow (`pytest --durations` reports only at the end), and CPU seconds do not depend on how
    busy a shared machine is."""
    path = os.environ.get("CW_MARL_DURATIONS")
    if path and report.when in ("setup", "call"):
        cpu = _cpu_seconds() - _CPU.get(report.nodeid, _cpu_seconds())
        with open(path, "a") as f:
            f.write(f"{report.duration:.2f}\t{cpu:.2f}\t{report.when}\t{report.outcome}\t{report.nodeid}\n")


@pytest.fixture
def one_numba_thread():
    """Value iteration on one thread: on a shared, loaded machine its parallel sweeps ran ~100x slower."""
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(1)
    yield
    numba.set_num_threads(before)
