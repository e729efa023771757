# Two entry points: `make demo` (the whole study on the tiny preset, ending with the report's path) and `make test`.
PYTHON ?= python3.11
VENV   ?= .venv
PY     := $(VENV)/bin/python
DEMO   ?= demo_out

.PHONY: venv demo test chromium slurm clean

# torch==2.13.0 goes first: it is the CPU build on this disk; any later unpinned
# torch requirement is then already satisfied and no CUDA build is pulled.
$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test,scale]'
	touch $@

venv: $(VENV)/.installed

demo: venv
	$(PY) -m pipelines.cli study --out $(DEMO) --preset tiny

# The report's browser test (tests/pipelines/report/test_browser.py) needs Debian's chromium: installed here
# when missing and this is root with apt-get; otherwise the rest runs and that test is skipped, saying why.
chromium:
	@command -v chromium >/dev/null 2>&1 || test -x /usr/bin/chromium || \
	{ test "$$(id -u)" = 0 && command -v apt-get >/dev/null 2>&1 && \
	  { DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null 2>&1 || \
	    { apt-get update -q >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null 2>&1; }; }; } || \
	echo "chromium could not be installed: the report's browser test will be skipped"

# The SLURM recipe's test (tests/datakit/ingest/test_slurm.py) needs Debian's slurm-wlm (munged, slurmctld,
# slurmd, sbatch): installed here the same way; otherwise that test is skipped, saying why.
slurm:
	@command -v slurmctld >/dev/null 2>&1 || \
	{ test "$$(id -u)" = 0 && command -v apt-get >/dev/null 2>&1 && \
	  { DEBIAN_FRONTEND=noninteractive apt-get install -y -q slurm-wlm >/dev/null 2>&1 || \
	    { apt-get update -q >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q slurm-wlm >/dev/null 2>&1; }; }; } || \
	echo "slurm-wlm could not be installed: the SLURM recipe's test will be skipped"

test: venv chromium slurm
	$(PY) -m pytest -n 2 tests

clean:
	rm -rf $(VENV) $(DEMO)
