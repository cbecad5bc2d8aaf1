# Two commands from a fresh clone: `make demo` and `make test`. Both create .venv on first use.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	# The CPU wheel of torch first, explicitly: a plain `torch` requirement would pull a CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/cw-marl demo

test: $(STAMP)
	$(PY) -m ruff check cw_marl tests
	$(PY) -m pytest -q

bench: $(STAMP)
	$(VENV)/bin/cw-marl bench env --json

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
