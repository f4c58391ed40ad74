# Newcomer commands: `make demo` and `make test`. Both run the idempotent `make setup` first, which
# also builds (or checks, in a few seconds) the native CPU rasteriser; it needs a C++ compiler.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.physmani-installed

.PHONY: setup demo test bench clean

setup: $(STAMP)
	@bash scripts/setup_vulkan.sh
	@$(VENV)/bin/physmani-ms build-native

# torch==2.13.0 (the CPU wheel) goes in first, and stays pinned through constraints.txt, so that
# pip never pulls a multi-GB CUDA build onto a machine without a GPU.
$(STAMP): pyproject.toml constraints.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e ".[test]"
	@touch $(STAMP)

demo: setup
	$(VENV)/bin/physmani-ms demo
	$(VENV)/bin/physmani-ms eval --all-tasks --policy expert --seeds 0 --workers 2 --video --json outputs/demo/eval/expert.json

# Two pytest workers (pytest-xdist), one per core of the 2-core reference machine, each test file
# whole in one worker (its module fixtures made once), each worker on one thread: torch's OpenMP
# and lavapipe's threads in two workers on two cores spin against each other (2.3x slower, not faster).
TEST_WORKERS ?= 2

test: setup
	OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 LP_NUM_THREADS=1 $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile

bench: setup
	$(PY) benchmarks/step_time.py

clean:
	rm -rf $(VENV) outputs
