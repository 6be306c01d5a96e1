# vlp-jax. Every target creates the virtual environment on first use.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
LOCK   := requirements.lock
# The experiment (configs/<CONFIG>.py, or a path to a config file) of the data, train, bundle,
# train-report and plan targets.
CONFIG ?= tiny
WORKDIR ?= workdirs/$(CONFIG)
# The `cpu` goal policy ships in float32 (README, "Executors": in bfloat16 it follows the expert's
# frames 60 / 80 / 90% of the time instead of 85 / 95 / 90%).
BUNDLE_FLOAT32 ?= $(if $(filter cpu,$(CONFIG)),--float32 goal_policy,)
# The goal `make plan` plans for (empty: the experiment's scene's, envs.Scene.default_goal).
GOAL ?=

.PHONY: help demo demo-expert test test-fast data expert train train-video train-vlm train-policy \
        train-baselines bundle train-report plan judge eval eval-cost bench bench-env bench-planner \
        gpu-wheels gpu-small lint lock clean

help:
	@echo "make demo        the main job: VLP plans and acts with the shipped bundle (bundles/cpu)"
	@echo "make demo-expert captioned scripted-expert episodes (results/demo/expert_*.gif)"
	@echo "make test        the test suite (CPU, tiny configs)"
	@echo "make test-fast   the fast tier: every test not marked slow"
	@echo "make data        CONFIG=tiny|cpu|small|paper (configs/<CONFIG>.py)  RLDS dataset of expert episodes"
	@echo "make expert      expert success per task -> results/expert.json"
	@echo "make train       CONFIG=...  every model (train-video, train-vlm, train-policy, train-baselines)"
	@echo "make bundle      CONFIG=cpu  export workdirs/<config> as bundles/<config> (EMA, bf16)"
	@echo "make train-report CONFIG=cpu held-out metrics vs trivial baselines -> results/train_<config>.json"
	@echo "make plan        plan from a fresh reset with a trained workdir -> results/plan/<config> (GOAL=...)"
	@echo "make judge       train the video-plan judge -> results/judge.npz, results/judge.json"
	@echo "make eval        the tables from bundles/cpu -> results/ (EVAL_CONFIG=cpu|paper|aloha_cpu, resumable)"
	@echo "make eval-cost   what one replan costs here -> results/replan_cost.json"
	@echo "make bench       environment and planner throughput tables"
	@echo "make gpu-wheels  .whl1/: the wheels a bare GPU machine needs (scripts/gpu_wheels.sh)"
	@echo "make gpu-small   the small config end to end on one GPU (scripts/gpu_runbook.sh)"
	@echo "make lock        re-resolve the dependencies in a fresh venv into $(LOCK)"

# A fresh venv whenever the dependencies change: upgrading in place can leave files of the old
# versions behind (mujoco 4 splits into mujoco-core and mujoco-studio, which share its folder).
$(STAMP): pyproject.toml $(LOCK)
	$(PYTHON) -m venv --clear $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c $(LOCK) -e '.[dev]'
	touch $(STAMP)

# The newest versions pyproject.toml's ranges allow, resolved from scratch, become the lock.
lock:
	rm -rf .cache/lock-venv
	$(PYTHON) -m venv .cache/lock-venv
	.cache/lock-venv/bin/pip install -q --upgrade pip
	.cache/lock-venv/bin/pip install -q '.[dev]'
	{ sed -n '/^#/p' $(LOCK); .cache/lock-venv/bin/pip freeze --exclude vlp-jax; } > $(LOCK).new
	mv $(LOCK).new $(LOCK)
	rm -rf .cache/lock-venv

demo: $(STAMP)
	$(PY) -m eval.demo --config cpu --bundle bundles/cpu --out results/demo

demo-expert: $(STAMP)
	$(PY) -m envs.tabletop.demo --data data/tiny --out results/demo

# The suite runs in TEST_WORKERS processes (whole test files per process: their fixtures are built
# once); CI has 2 cores. TEST_WORKERS=0 runs it in this process.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=15 tests

test-fast: $(STAMP)
	$(PY) -m pytest -m "not slow" -q -n $(TEST_WORKERS) --dist loadfile tests

data: $(STAMP)
	$(PY) -m envs.generate --config $(CONFIG)

expert: $(STAMP)
	$(PY) -m envs.measure_expert --config cpu --episodes 200 --out results/expert.json

train: $(STAMP)
	$(PY) -m train --model all --config $(CONFIG) --workdir $(WORKDIR)

# The shipped bundle: `make train CONFIG=cpu && make bundle CONFIG=cpu` (EMA params, bfloat16).
bundle: $(STAMP)
	$(PY) -m train.export --workdir $(WORKDIR) --out bundles/$(CONFIG) --dtype bfloat16 $(BUNDLE_FLOAT32)

train-report: $(STAMP)
	$(PY) -m eval.train_report --workdir $(WORKDIR) --out results/train_$(CONFIG).json

train-video train-vlm train-policy train-baselines: train-%: $(STAMP)
	$(PY) -m train --model $* --config $(CONFIG) --workdir $(WORKDIR)

plan: $(STAMP)
	$(PY) -m plan --config $(CONFIG) --bundle $(WORKDIR) --reset-seed 0 \
	    $(if $(GOAL),--goal "$(GOAL)") --out results/plan/$(CONFIG)

judge: $(STAMP)
	$(PY) -m eval.judge --out results/judge.npz

# The tables of an experiment file (configs/<EVAL_CONFIG>.py): its `tables` section names the
# bundle (EVAL_BUNDLE overrides it) and the budget, and its scene the evaluator (python -m eval:
# the tabletop's five tables, the kitchen's execution table). EVAL_CONFIG=cpu (default) is the
# budget that fits 2 CPU cores in about 2 hours; paper runs the paper's settings unchanged (a
# GPU); aloha_cpu the kitchen's table (about 25 min). Resumable: a stopped run continues where it
# stopped.
EVAL_BUNDLE ?=
EVAL_CONFIG ?= cpu
EVAL_OUT    ?= results

eval: $(STAMP)
	$(PY) -m eval --config $(EVAL_CONFIG) $(if $(EVAL_BUNDLE),--workdir $(EVAL_BUNDLE)) \
	    --out $(EVAL_OUT)

eval-cost: $(STAMP)
	$(PY) -m eval.cost --config $(EVAL_CONFIG) --workdir $(or $(EVAL_BUNDLE),bundles/cpu) \
	    --out $(EVAL_OUT)/replan_cost.json

# The kitchen's execution table (results/aloha_execution.*): `make eval EVAL_CONFIG=aloha_cpu`.
.PHONY: eval-aloha
eval-aloha:
	$(MAKE) eval EVAL_CONFIG=aloha_cpu

bench: bench-env bench-planner

bench-env: $(STAMP)
	$(PY) -m envs.bench --out results/bench_env_cpu.json

bench-planner: $(STAMP)
	$(PY) -m plan.bench --quick

gpu-wheels: $(STAMP)
	PY=$(PY) bash scripts/gpu_wheels.sh

gpu-small:
	for stage in smoke train1 train2 bench tables; do bash scripts/gpu_runbook.sh $$stage; done

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) .cache
