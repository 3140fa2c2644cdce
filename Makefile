# The two commands a new user runs: `make test` and `make reproduce`.
# Each does its own set-up: a local .venv with the pinned versions of constraints.txt.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test test-fast reproduce lint lock bench clean

install: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt -e '.[test]'
	touch $(STAMP)

# Tests run on 2 workers (CI has 2 cores); each test has a timeout (pyproject.toml).
test: install
	$(BIN)/python -m pytest -n 2 --dist loadfile --durations=15 tests

# The suite without its slow end-to-end tests (those marked `slow`).
test-fast: install
	$(BIN)/python -m pytest -n 2 --dist loadfile -m "not slow" tests

# The main job at a CPU-friendly scale: every figure and table of the paper.
reproduce: install
	$(BIN)/artjax reproduce --scale cpu --out results

lint: install
	$(BIN)/ruff check artjax envs tests benchmarks

# Regenerate the pins from the current environment (after changing dependencies).
lock: install
	$(BIN)/pip freeze --exclude-editable > constraints.txt.new
	{ echo '# Pinned versions the test suite passed with (pip freeze of a fresh `make install`).'; \
	  echo '# `make install` applies them with `pip -c constraints.txt`; regenerate with `make lock`.'; \
	  cat constraints.txt.new; } > constraints.txt && rm constraints.txt.new

# Benchmarks (need the `bench` extra: the CPU build of torch 2.13.0 for the PPO peer, Jumanji
# for the Pacman peer): every benchmark side by side (benchmarks/suite.json), then the
# generated section of benchmarks/RESULTS.md (20-40 min on the 2-core CPU machines so far).
bench: install
	$(BIN)/pip install --quiet -c constraints.txt -e '.[test,bench]'
	$(BIN)/python benchmarks/suite.py
	$(BIN)/python benchmarks/results_section.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
