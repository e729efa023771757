# Two entry points: `make demo` (synthesise → ingest → verify → render) and `make test`.
PYTHON ?= python3.11
VENV   ?= .venv
PY     := $(VENV)/bin/python
DEMO   ?= demo_out

.PHONY: venv demo test clean

# torch==2.13.0 goes first: it is the CPU build on this disk; any later unpinned
# torch requirement is then already satisfied and no CUDA build is pulled.
$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test]'
	touch $@

venv: $(VENV)/.installed

demo: venv
	$(PY) -m pipelines.demo --out $(DEMO)

test: venv
	$(PY) -m pytest -n 2 tests

clean:
	rm -rf $(VENV) $(DEMO)
