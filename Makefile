# Two commands from a fresh clone: `make demo` and `make test`. Both create .venv on first use.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test test-fast lint bench clean browser

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	# torch==2.13.0 first, explicitly: this machine's registry serves it as the CPU wheel. On a machine that
	# installs from the default PyPI it is the CUDA build on Linux x86_64; see the README for the CPU index.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/cw-marl demo

test: $(STAMP) browser
	$(PY) -m ruff check cw_marl tests
	$(PY) -m pytest -q

# The developers' lane: every test not marked slow (pyproject.toml [tool.pytest.ini_options] markers), on both
# cores (pytest-xdist): 2:41 here against 5:30 in one process.
test-fast: $(STAMP)
	$(PY) -m ruff check cw_marl tests
	$(PY) -m pytest -q -m "not slow" -n 2

bench: $(STAMP)
	$(VENV)/bin/cw-marl bench env --json

# Headless Chromium for tests/test_browser.py (Rerun's web viewer in a real browser): Debian's `chromium`,
# installed only where absent (as root, or with password-less sudo). Playwright's own browser download is not
# used. A failed install does not stop `make test`: that one test then skips and says why.
browser:
	@if [ -x /usr/bin/chromium ] || command -v chromium >/dev/null 2>&1; then :; \
	else SUDO=$$([ "$$(id -u)" = 0 ] || echo "sudo -n"); \
	  { $$SUDO apt-get update -q && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -q chromium; } \
	  || echo "make browser: could not install chromium; tests/test_browser.py will skip"; fi

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
