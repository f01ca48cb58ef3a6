VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench soak lint setup

setup: $(STAMP)

$(STAMP): pyproject.toml Makefile  # (a changed setup runs again)
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'  # (a plain path in a .pth: pyproject's package-dir)
	$(PY) -m controller.precompile  # numba's kernels compiled ahead, side by side: a warm first run
	# our modules' bytecode too: where PYTHONDONTWRITEBYTECODE is set (these machines), every
	# start compiled ~60 of them from source again (0.13 s of the daemon's 1.24 s to ready)
	$(PY) -m compileall -q controller estimator firmware_sim hal bench > /dev/null
	touch $(STAMP)

DEMO_SECONDS ?= 30

demo: $(STAMP)
	$(VENV)/bin/hammer run --clock real --strategy auto --duration $(DEMO_SECONDS) --status --summary-json -

test: $(STAMP)
	$(PY) -m pytest -n 2 --dist loadgroup -q --max-suite-reruns 8

bench: $(STAMP)
	$(PY) -m bench

soak: $(STAMP)
	$(PY) -m bench soak_faults

lint: $(STAMP)
	$(VENV)/bin/ruff check estimator firmware_sim hal controller bench tests
	$(VENV)/bin/ruff format --check estimator firmware_sim hal controller bench tests
	$(VENV)/bin/mypy estimator firmware_sim hal controller
