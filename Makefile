# Two commands a fresh machine with Python 3.11 needs: `make run` and `make test`.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test

.PHONY: run test test-full lint format clean

# Installing also compiles every kernel a first command calls (simulator, vision, worker) into the
# shared disk cache, one process per core (flock warm), so that no first command waits for the compiler.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e .
	$(BIN)/flock warm
	touch $(STAMP)

# the test and lint tools (pytest, ruff, hypothesis, playwright, pandas, dask) only where tests run
$(TEST_STAMP): $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(TEST_STAMP)

# The paper's system end to end on the emulated rig: 10 robots at the paper's milling point,
# two minutes of scene time, lockstep (deterministic); a new run folder each time.
RUN_OUT ?= runs/run-$(shell date +%Y%m%d-%H%M%S)
run: $(STAMP)
	$(BIN)/flock run --robots 10 --k-att 0.07 --k-par 0.16 --duration 120 --clock lockstep --seed 0 --out $(RUN_OUT)

# Two passes side by side (tests/passes.py): what runs against the wall clock (marked rig) one
# test at a time, since two rigs side by side starve each other's deadlines on a 2-core machine,
# and beside it what computes (the model, the simulator, vision, lockstep runs) on every core
# under SCHED_IDLE, on the CPU time the rigs leave. Both passes always run.
PYTEST_PASSES = $(BIN)/python tests/passes.py $(1)

test: $(TEST_STAMP)
	$(call PYTEST_PASSES,)

test-full: $(TEST_STAMP)
	$(call PYTEST_PASSES,--runslow)

# ruff's lint and format checks (configured in pyproject.toml); `make format` rewrites in place
lint: $(TEST_STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(TEST_STAMP)
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

clean:
	rm -rf $(VENV) runs
