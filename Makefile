# The few verbs a newcomer needs. `make demo` and `make test` are the README's quick start.
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
RUN     ?= runs/demo
DEMO    ?= demo
# the demo and the tests run under reproducible numerics (pipeline/common/numerics.py): the same bits on any
# x86-64 machine; NUMERICS=native trades that for the machine's fastest kernels
NUMERICS ?= reproducible

.PHONY: setup demo test test-all lint format docs bench browser clean

$(BIN)/navgpt2: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# one pip call, torch pinned inside pyproject (an unpinned torch pulls a multi-GB CUDA build); bytecode only
	# for the modules navgpt2 imports (tools/bytecode.py: pip's compile-everything was 49 s of a 69 s install)
	$(BIN)/pip install --quiet --no-compile -e '.[dev]'
	$(BIN)/python -m tools.bytecode
	touch $@

setup: $(BIN)/navgpt2

# demo world -> extract (all splits) -> train the policy -> evaluate on val_unseen
demo: setup
	NAVGPT2_NUMERICS=$(NUMERICS) $(BIN)/navgpt2 demo --world $(DEMO) --run $(RUN)

test: setup
	NAVGPT2_NUMERICS=$(NUMERICS) $(BIN)/python -m pytest -q

lint: setup
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

format: setup
	$(BIN)/ruff format . && $(BIN)/ruff check --fix .

# docs/training.md from the config dataclasses (a test fails while it is stale)
docs: setup
	$(BIN)/python -m tools.config_docs

bench: setup
	$(BIN)/python benchmarks/bench_policy.py
	$(BIN)/python benchmarks/bench_extract.py

# optional: Debian's chromium, for the gallery's browser test (tests/pipeline/gallery/test_browser.py skips loudly
# without it; CI does not need it)
SUDO    ?= $(shell [ "$$(id -u)" = 0 ] || echo sudo)
browser:
	command -v chromium >/dev/null || ($(SUDO) apt-get update && $(SUDO) apt-get install -y chromium)

clean:
	rm -rf $(DEMO) runs
