# Every target depends on `setup`, so a fresh clone needs nothing else.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: constraints bench-procedural bench-ffn paper train-ffn train-ffn-procedural ablation-aligned-flow sim-sweep sim-sweep-legacy setup test test-slow lint bench-sim bench-data bench-train bench-peer bench-ransac bench-o3d bench-policy render-fold data goals train bundle train-sim-only eval eval-hard train-camera eval-camera clean

setup: $(STAMP)

# pyproject.toml gives lower bounds; constraints.txt pins the tested versions of everything.
$(STAMP): pyproject.toml constraints.txt
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]' -c constraints.txt
	touch $(STAMP)

# Re-pin constraints.txt to the environment in .venv (after a deliberate upgrade there).
constraints: setup
	(echo "# The tested environment: every package \`make setup\` installs, at the version the tests"; \
	 echo "# passed with (pip install -c constraints.txt). Regenerate with \`make constraints\`."; \
	 $(BIN)/pip list --format=freeze --exclude-editable | grep -v '^pip==\|^setuptools==\|^wheel==') > constraints.txt

# The default (fast) suite and ruff. pytest exit code 5 (no tests collected) fails the target.
# TEST_WORKERS pytest-xdist processes (a test file's tests share one), which share one XLA
# compilation cache (tests/conftest.py).
TEST_WORKERS ?= 2
test: setup
	$(BIN)/ruff check ffan_jax tests
	$(BIN)/lint-imports --no-cache >/dev/null || $(BIN)/lint-imports --no-cache
	$(BIN)/pytest -q -n $(TEST_WORKERS) --dist loadfile

test-slow: setup
	$(BIN)/pytest -q -m slow -n $(TEST_WORKERS) --dist loadfile

# ruff, and the package's import layers (pyproject's [tool.importlinter], docs/architecture.md).
lint: setup
	$(BIN)/ruff check ffan_jax tests
	$(BIN)/ruff format --check ffan_jax tests
	$(BIN)/lint-imports --no-cache

bench-sim: setup
	$(BIN)/ffan bench sim --json

bench-data: setup
	$(BIN)/ffan bench data --json

bench-procedural: setup
	$(BIN)/ffan bench procedural --json

# The default fold dataset (2,500 / 125 / 125 episodes, about 10k training samples). Resumable:
# rerun to continue; shards already written are skipped.
data: setup
	$(BIN)/ffan data generate --out datasets/folds
	$(BIN)/ffan data validate --out datasets/folds

# The default experiment (experiments/default.py), within 2 h on 2 cores (91 min 46 s from a
# fresh clone and an empty cache on a 2-core AMD EPYC, docs/models.md "The run of 2026-12-21"): its small simulator
# dataset, FlowNet pretrained on procedural folds, the alignment's FlowNet fine-tuned from it on
# near-aligned goals, then PickNet on FlowNet's flow. Data and run
# live in FFAN_HOME (default ~/.cache/ffan_jax), keyed by a hash of their config; runs/default
# links to the run. Rerun to resume: finished shards are skipped and each stage continues from its
# latest checkpoint. --host-devices 2: steps data-parallel over one CPU device per core.
train: setup
	$(BIN)/ffan data generate --config default
	$(BIN)/ffan data validate --config default >/dev/null
	$(BIN)/ffan train --config default --resume --host-devices 2
	$(BIN)/ffan plot-train runs/default

# The trained default run into the committed checkpoint. policy.json gets K chosen on the
# validation flow error among 1-4 (the paper's method of choosing K = 3) together with the flow
# average over the mesh's symmetries (none, half-turn, mesh), the alignment (first pass, shape
# rounds) that recovers the most validation goals' rotations with that average, and the
# identity check (a goal kept as given when that explains it as well; docs/alignment.md).
# `ffan bundle checkpoints/ffan --out checkpoints/ffan ...` re-chooses a bundle's policy.json.
bundle: setup
	$(BIN)/ffan bundle runs/default --out checkpoints/ffan --choose-k 1,2,3,4 --choose-flow-average --choose-alignment --keep-identity --identity-tolerance 0.003 --alignment-on procedural --pick-average mesh --pick-combine best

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

# The simulator-only regime (experiments/sim_only.py: the checkpoint bundled until 2026-12-16),
# into runs/sim_only_bundle, for the diagnosis in docs/models.md. Resumable like `make train`.
train-sim-only: setup
	@test -f datasets/folds/config.json || $(MAKE) data
	$(BIN)/ffan train --config sim_only --resume --host-devices 2
	$(BIN)/ffan plot-train runs/sim_only
	$(BIN)/ffan bundle runs/sim_only --out runs/sim_only_bundle --choose-k 1,2,3,4

# The main job: FFAN (estimated and ground-truth correspondence) on the hard goal set with the
# bundled checkpoint. Writes results/eval/hard-*/ (per-goal CSV, summary JSON, picture grid).
eval-hard: setup
	$(BIN)/ffan eval --set hard --method ffan,ffan-gt --ckpt checkpoints/ffan --out results/eval

# FFAN on camera clouds (issue 17, docs/camera.md; experiments/camera_long.py): the camera
# FlowNet, fine-tuned from the bundle's FlowNet for 9,000 steps on procedural folds seen by the
# top camera (no dataset; about 80 min on 2 cores), then its alignment copy, fine-tuned on goals
# turned by up to 10 deg (about 8 min), and the second pass's FlowNet, the camera FlowNet with
# a local refinement trained 2,000 steps more (experiments/camera_final.py, about 26 min), added
# to checkpoints/ffan as camera_flownet/, camera_align_flownet/ and camera_final_flownet/.
# Resumable (checkpoints every 500 steps). (experiments/camera.py is the same with 3,000 steps;
# its camera_picknet stage is the experiment of docs/camera.md.)
train-camera: setup
	$(BIN)/ffan train --config camera_long --stage camera_flownet --reuse flownet=checkpoints/ffan/flownet --resume --host-devices 2
	$(BIN)/ffan train --config camera_long --stage camera_align_flownet --resume --host-devices 2
	$(BIN)/ffan plot-train runs/camera_long
	$(BIN)/ffan bundle runs/camera_long --out checkpoints/ffan --stages camera_flownet,camera_align_flownet
	$(BIN)/ffan train --config camera_final --stage camera_final_flownet --reuse camera_flownet=checkpoints/ffan/camera_flownet --resume --host-devices 2
	$(BIN)/ffan bundle runs/camera_final --out checkpoints/ffan --stages camera_final_flownet

# The closed loop on camera clouds (the bundle's camera networks and camera_policy.json): the
# aligned and hard sets, results/eval-camera/.
eval-camera: setup
	$(BIN)/ffan eval --set aligned,hard --method ffan --input camera --ckpt checkpoints/ffan --out results/eval-camera

# Every goal set and every method.
eval: setup
	$(BIN)/ffan eval --set all --method all --ckpt checkpoints/ffan --out results/eval

# The FabricFlowNet baseline (experiments/ffn.py: 632 training episodes, the first 79 shards of
# `make data`'s dataset, in the cache), copied to checkpoints/ffn. Resumable.
train-ffn: setup
	$(BIN)/ffan data generate --config ffn
	$(BIN)/ffan train --config ffn --resume --host-devices 2
	$(BIN)/ffan plot-train runs/ffn
	$(BIN)/ffan bundle runs/ffn --out checkpoints/ffn

# The FFN variant offered FFAN's data (checkpoints/ffn_procedural, paper method ffn-procedural):
# FFN's FlowNet on make train's procedural folds, its PickNet on make train's cached dataset
# (generated here when missing). About 36 min on 2 cores once the dataset is cached.
train-ffn-procedural: setup
	$(BIN)/ffan data generate --config default
	$(BIN)/ffan train --config ffn_procedural --resume --host-devices 2
	$(BIN)/ffan plot-train runs/ffn_procedural
	$(BIN)/ffan bundle runs/ffn_procedural --out checkpoints/ffn_procedural

# The paper's experiments (experiments/paper.py) with the bundled checkpoints: results/paper/
# gets each table (.md) and plot (.png). Fig. 6 needs the validation split of the dataset the
# bundled FlowNet was validated on (make train's cached one), generated here when missing
# (deterministic, resumable; a few minutes).
paper: setup
	$(BIN)/ffan data generate --config default --splits val
	$(BIN)/ffan paper all --out results/paper

# Ablation behind the README's Results: FFAN's FlowNet trained on aligned goals only.
ablation-aligned-flow: setup
	@test -f datasets/folds/config.json || $(MAKE) data
	$(BIN)/ffan train --config aligned_flow --resume --host-devices 2
	$(BIN)/ffan bundle runs/aligned_flow --out runs/aligned_flow_bundle
	$(BIN)/ffan eval --set aligned --method ffan-noalign --ckpt runs/aligned_flow_bundle --iterations 1 --out results/ablation

# Simulator stability (issue 15, item 1): 2,000 random actions from random folded states, seed 1
# (results/stability.json; docs/simulator.md, "Stability settings"). Resumable: finished tasks
# are kept in FFAN_HOME/sweeps.
sim-sweep: setup
	$(BIN)/ffan sim-sweep --actions 2000 --seed 1
# The same with the simulator before the stability settings became the defaults: the 1,000-action
# sweep of seed 0 that found the divergences (docs/simulator.md, "Known limits").
sim-sweep-legacy: setup
	$(BIN)/ffan sim-sweep --actions 1000 --legacy --out results/stability_legacy.json
bench-ransac: setup
	$(BIN)/ffan bench ransac --json

# Open3D, the RANSAC benchmark's optional reference, in its own environment.
bench-o3d: .venv-o3d/.installed
.venv-o3d/.installed:
	$(PY) -m venv .venv-o3d
	.venv-o3d/bin/pip install --quiet open3d
	touch $@

bench-ffn: setup
	$(BIN)/ffan bench ffn --json

bench-policy: setup
	$(BIN)/ffan bench policy --json

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
