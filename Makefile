# Every target depends on `setup`, so a fresh clone needs nothing else.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: setup test test-slow lint bench-sim bench-data bench-train bench-peer render-fold data goals train eval-hard clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

# The default (fast) suite and ruff. pytest exit code 5 (no tests collected) fails the target.
test: setup
	$(BIN)/ruff check ffan_jax tests
	$(BIN)/pytest -q

test-slow: setup
	$(BIN)/pytest -q -m slow

lint: setup
	$(BIN)/ruff check ffan_jax tests
	$(BIN)/ruff format --check ffan_jax tests

bench-sim: setup
	$(BIN)/ffan bench sim --json

bench-data: setup
	$(BIN)/ffan bench data --json

# The default fold dataset (2,500 / 125 / 125 episodes, about 10k training samples). Resumable:
# rerun to continue; shards already written are skipped.
data: setup
	$(BIN)/ffan data generate --out datasets/folds
	$(BIN)/ffan data validate --out datasets/folds

# FlowNet then PickNet on the default dataset, generating it first when it is missing.
# Rerun to resume: the data step skips finished shards and training continues from its
# latest checkpoint.
train: setup
	@test -f datasets/folds/config.json && $(BIN)/ffan data validate --out datasets/folds >/dev/null || $(MAKE) data
	$(BIN)/ffan train --config default --resume
	$(BIN)/ffan plot-train runs/default

goals: setup
	$(BIN)/ffan goals build

# The PyTorch + PyG peer for `ffan bench train`, in its own virtual environment.
bench-peer: .venv-peer/.installed
.venv-peer/.installed:
	$(PY) -m venv .venv-peer
	.venv-peer/bin/pip install --quiet torch==2.13.0 torch-geometric
	touch $@

bench-train: setup bench-peer
	$(BIN)/ffan bench train --json

render-fold: setup
	$(BIN)/ffan render-fold --out fold.png

# The FFAN policy and the bundled checkpoint arrive with issues 4-5.
eval-hard: setup
	@echo "make eval-hard: not available yet: needs the FFAN policy and a bundled checkpoint (issues 4-5)" >&2
	@exit 2

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
