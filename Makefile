# tailq: `make demo` runs the pipeline on the embedded known-truth data, `make test` the tests.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo reproduce test lint bench clean

install: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -c constraints.txt -e '.[dev,parallel,slurm,export]'
	touch $(STAMP)

demo: install
	bash scripts/demo.sh

# The paper's Tables I and II, figures and rollouts in one report: make reproduce size=smoke|full
# (DATA_ROOT=<highD data dir> for real data).
reproduce: install
	SIZE=$(or $(size),smoke) DATA_ROOT=$(DATA_ROOT) \
	  TAILQ_REPRODUCE_ROOT=$(or $(TAILQ_REPRODUCE_ROOT),reproduce_outputs) bash scripts/reproduce.sh

# one worker per core (pytest-xdist): the suite is ~1300 independent tests, most of them
# single-threaded subprocess or training runs
test: install
	$(BIN)/pytest -n auto

lint: install
	$(BIN)/ruff check tailq tests benchmarks
	$(BIN)/ruff format --check tailq tests benchmarks

bench: install
	$(BIN)/pip install --quiet -e '.[bench]'
	$(BIN)/python -m benchmarks.run

clean:
	rm -rf outputs demo_outputs reproduce_outputs
