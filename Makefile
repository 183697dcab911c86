# Two commands do all set-up: `make smoke` and `make test` (each creates .venv first if needed).
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# Warp compiles kernels on first use; keep them in one stable place so runs after the first reuse them.
export WARP_CACHE_PATH ?= $(HOME)/.cache/meshpriordit/warp
# Tests and smoke are CPU runs: never touch a GPU even if one exists.
CPU_ENV := CUDA_VISIBLE_DEVICES=""

# The suite runs in a random order (pytest-randomly: modules, then the tests inside them, shuffled), so no test can
# lean on another having run first. The seed is printed; `make test TEST_SEED=<it>` replays that order.
ifeq ($(origin TEST_SEED), undefined)
TEST_SEED := $(shell od -An -N4 -tu4 /dev/urandom | tr -d ' ')
endif

.PHONY: install test smoke bench lint clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first, pinned, so pip takes the CPU wheel on disk and never a multi-GB CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

# No bytecode: the suite (and every process it starts, which inherits the variable) leaves no __pycache__/ in the
# tree; only .venv/, the kernel cache and .pytest_cache/ remain.
test: $(STAMP)
	@echo "test order seed $(TEST_SEED) (replay: make test TEST_SEED=$(TEST_SEED))"
	$(CPU_ENV) PYTHONDONTWRITEBYTECODE=1 $(PY) -m pytest -q -p randomly --randomly-seed=$(TEST_SEED)

smoke: $(STAMP)
	$(CPU_ENV) $(VENV)/bin/mpd run --config configs/smoke.toml

bench: $(STAMP)
	$(CPU_ENV) $(PY) -m bench.sim --device cpu
	$(CPU_ENV) $(PY) -m bench.data --device cpu
	$(CPU_ENV) $(PY) -m bench.train --device cpu
	$(CPU_ENV) $(PY) -m bench.sample --device cpu

lint: $(STAMP)
	$(PY) -m ruff check .

clean:
	rm -rf runs/smoke .pytest_cache
