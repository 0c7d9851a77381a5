# marl_sp — every target sets up .venv itself on first use, from the lock file (requirements.lock).
SHELL := bash
PY := .venv/bin/python
PIP := $(PY) -m pip
STAMP := .venv/.installed-stamp
LOCK := requirements.lock
EXTRAS := dev,ray
REPRO_DIR ?= outputs/cpu_repro
SIZE_DIR ?= outputs/size_study
PILOT_DIR ?= outputs/role_pilot
RLLIB_DIR ?= outputs/rllib_cpu
DEVICE ?= cpu
SELFPLAY ?= none
# TORCH=cpu installs torch from PyTorch's CPU wheel index (no CUDA libraries); the default is the plain
# package index's build, which carries CUDA on Linux.
TORCH ?= default
TORCH_CPU_INDEX := https://download.pytorch.org/whl/cpu
# pip prefers 2.13.0+cpu there over the plain 2.13.0: a local label sorts above the bare version.
TORCH_FLAGS := $(if $(filter cpu,$(TORCH)),--extra-index-url $(TORCH_CPU_INDEX),)

.PHONY: help install lock check-lock run test test-slow test-all bench lint format pilot rllib reproduce publish report
.PHONY: size-study publish-size clean

help:  ## this list
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F ':.*## ' '{printf "  make %-12s %s\n", $$1, $$2}'

install: $(STAMP)  ## set up .venv from the lock (TORCH=cpu: torch from PyTorch's CPU index)

# Exactly the lock's packages at the lock's versions (-r installs the whole list; -c keeps anything else
# pip is asked for to those versions). torch goes first: a bare torch requirement in a fresh venv would
# pull a multi-GB CUDA build. The project itself adds no package (--no-deps) and is built without build
# isolation, so that setuptools, too, is the locked one.
$(STAMP): pyproject.toml $(LOCK)
	python3 -m venv .venv
	$(PIP) install -q -c $(LOCK) pip setuptools
	$(PIP) install -q -c $(LOCK) $(TORCH_FLAGS) torch
	$(PIP) install -q -r requirements.lock -c requirements.lock $(TORCH_FLAGS)  # the whole lock, pinned
	$(PIP) install -q --no-deps --no-build-isolation -e ".[$(EXTRAS)]"
	$(PIP) check
	touch $(STAMP)

# A fresh resolution of pyproject's ranges in a throw-away venv, frozen into the lock.
lock:  ## re-resolve pyproject's ranges in a throw-away venv and rewrite the lock
	@tmp=$$(mktemp -d) && trap 'rm -rf "$$tmp"' EXIT && \
	python3 -m venv "$$tmp/venv" && \
	"$$tmp/venv/bin/python" -m pip install -q --upgrade pip setuptools && \
	"$$tmp/venv/bin/python" -m pip install -q $(TORCH_FLAGS) "torch==$$(grep -Po '^torch==\K.*' $(LOCK) || echo 2.13.0)" && \
	"$$tmp/venv/bin/python" -m pip install -q -e ".[$(EXTRAS)]" && \
	{ echo "# The tested environment, every package at one version: 'make lock' regenerates it."; \
	  "$$tmp/venv/bin/python" -m pip freeze --all --exclude-editable | sed -E 's/\+[A-Za-z0-9.]+$$//'; } > $(LOCK).new && \
	mv $(LOCK).new $(LOCK) && echo "wrote $(LOCK): run 'make test-all' on a fresh venv, then commit both"

# The venv holds exactly the lock's packages and versions (local labels such as +cpu aside).
check-lock: install  ## confirm .venv holds exactly the lock's packages
	diff <(grep -v '^#' $(LOCK)) <($(PIP) freeze --all --exclude-editable | sed -E 's/\+[A-Za-z0-9.]+$$//') \
		&& echo "$(LOCK): the venv matches the lock"

run: install  ## the main job: max-reward self-play on map 45 (how long: docs/speed.md)
	$(PY) -m marl_sp.train selfplay=max_reward

# The tests run in two worker processes (pytest-xdist), one per core of the 2-core machines they are sized
# for. The slow ones are split between the workers and an idle worker takes over the other's unstarted ones
# (worksteal), so the longest learning run overlaps the rest; they pin torch to one thread, so their
# arithmetic is the same at any -n.
test: install  ## the fast tests, on two cores (slow ones: make test-slow; all: make test-all)
	$(PY) -m pytest -m "not slow" -n 2

test-slow: install  ## the slow tests: learning runs, sweeps, kill and resume, on two cores
	$(PY) -m pytest -m slow -n 2 --dist worksteal --durations=10

test-all: install  ## every test, on two cores
	$(PY) -m pytest -n 2 --dist worksteal

# marl_sp as a library user gets it: the wheel, built offline (the lock's setuptools, no build isolation)
# from a copy of the sources (no build/ left in the checkout), installed without dependencies into a
# throw-away venv that sees .venv's packages through a .pth line (so its editable marl_sp is not loaded),
# then run from a folder outside the checkout: --help, a launcher config, and the smoke preset.
WHEEL_SOURCES := pyproject.toml README.md LICENSE marl_sp conf
.PHONY: wheel-test
PURELIB := import sysconfig; print(sysconfig.get_paths()["purelib"])
wheel-test: install  ## build the wheel, install it in a throw-away venv, train from outside the checkout
	@tmp=$$(mktemp -d) && trap 'rm -rf "$$tmp"' EXIT && unset PYTHONPATH && \
	mkdir "$$tmp/src" && cp -r $(WHEEL_SOURCES) "$$tmp/src" && \
	$(PIP) wheel -q --no-deps --no-build-isolation -w "$$tmp/dist" "$$tmp/src" && \
	$(PY) -m venv --without-pip "$$tmp/venv" && \
	$(PY) -c '$(PURELIB)' > "$$("$$tmp/venv/bin/python" -c '$(PURELIB)')/project-venv.pth" && \
	$(PIP) --python "$$tmp/venv/bin/python" install -q --no-deps "$$tmp"/dist/marl_sp-*.whl && \
	cd "$$tmp" && \
	venv/bin/python -c 'import marl_sp, sys; assert marl_sp.__file__.startswith(sys.prefix)' && \
	venv/bin/python -m marl_sp.train --help | grep "experiment: .*smoke" > /dev/null && \
	venv/bin/marl-sp-train hydra/launcher=slurm --cfg hydra | grep SlurmLauncher > /dev/null && \
	venv/bin/marl-sp-train experiment=smoke hydra.run.dir="$$tmp/run" && test -s run/metrics.csv && \
	echo "wheel-test: the wheel installs and trains outside the checkout, with the configs it carries"

bench: install  ## speed of the env layer, the learner and the trainer, as ratios to baselines in the same run (DEVICE=cuda)
	$(PY) benchmarks/bench_env.py
	$(PY) benchmarks/bench_learner.py --device $(DEVICE)
	$(PY) benchmarks/bench_train.py --device $(DEVICE)
	$(PY) benchmarks/bench_hunt.py --device $(DEVICE)
	$(PY) benchmarks/bench_pettingzoo.py

# Which role reads Algorithm 1 best: one seed each, two runs at a time (run again after a kill: it resumes).
pilot: install  ## the role pilot: baseline and max-reward per role, one seed, into outputs/role_pilot
	printf '%s\n' 'baseline selfplay=none' 'teammates selfplay=max_reward selfplay/role=teammates' \
		'restart selfplay=max_reward selfplay/role=restart' 'opponents selfplay=max_reward selfplay/role=opponents' \
		| xargs -P 2 -L 1 sh -c 'mkdir -p $(PILOT_DIR) && $(PY) -m marl_sp.train experiment=role_pilot \
			hydra.run.dir=$(PILOT_DIR)/$$0 "$$@" > $(PILOT_DIR)/$$0.log 2>&1'
	$(PY) -m marl_sp.report $(PILOT_DIR) --out $(PILOT_DIR)/report

# The paper's own PPO settings at CPU scale (how long: docs/speed.md, "How long things take"); run again after a kill: it resumes.
rllib: install  ## ppo_rllib on map 45 for 40k env steps, baseline (SELFPLAY=max_reward for self-play)
	$(PY) -m marl_sp.train experiment=rllib_cpu selfplay=$(SELFPLAY) hydra.run.dir=$(RLLIB_DIR)/$(SELFPLAY)
	$(PY) -m marl_sp.report $(RLLIB_DIR) --out $(RLLIB_DIR)/report

# The paper's comparison at CPU scale, the max-reward runs' candidates evaluated again (candidates.csv), its
# report and the cross-play of seeds 0-4 (15 runs: 30 would take 4x as long), into $(REPRO_DIR) (outputs/: a rerun never overwrites what docs/results ships); run
# again after a kill: it finishes the stopped jobs and skips the complete ones (and the runs whose
# candidates.csv is complete). `make publish` then ships its runs' logs into docs/results/runs and rebuilds
# docs/results.
# $(call candidates,SWEEP): the kept candidates of SWEEP's max-reward runs evaluated again (candidates.csv) in 8
# episodes each (half the gate's 16: the 5-hour budget), two runs at a time, one thread each; a run whose
# candidates.csv is complete is skipped.
candidates = printf '%s\n' $(1)/*selfplay=max_reward* | \
	xargs -d '\n' -P 2 -n 1 env OMP_NUM_THREADS=1 $(PY) -m marl_sp.evaluate candidates --episodes 8 --worlds 8

reproduce: install  ## the paper's comparison at CPU scale, into outputs/cpu_repro (make publish: into docs/results)
	$(PY) -m marl_sp.train -m experiment=cpu_repro hydra.sweep.dir=$(REPRO_DIR)
	$(call candidates,$(REPRO_DIR))
	$(PY) -m marl_sp.report $(REPRO_DIR) --out $(REPRO_DIR)/report
	$(PY) -m marl_sp.evaluate $(REPRO_DIR)/*,seed=[0-4],* --episodes 2 --out $(REPRO_DIR)/evaluation \
		--gif "$(REPRO_DIR)/experiment=cpu_repro,seed=0,selfplay=max_reward"
	@echo "results: $(REPRO_DIR)/report and $(REPRO_DIR)/evaluation; make publish ships them into docs/results"

# $(call ship,SWEEP,DOCS): copy a sweep's run logs (what the report reads) into DOCS/runs;
# $(call rebuild,DOCS): rebuild DOCS's tables, CSVs and figures from DOCS/runs alone.
ship = $(PY) -c "from marl_sp.runs import ship_runs; ship_runs('$(1)', '$(2)/runs')"
rebuild = $(PY) -m marl_sp.report $(1)/runs --out $(1)

publish: install  ## ship $(REPRO_DIR)'s run logs into docs/results/runs, its cross-play into docs/results/evaluation; make report
	$(call ship,$(REPRO_DIR),docs/results)
	rm -rf docs/results/evaluation && cp -r $(REPRO_DIR)/evaluation docs/results/evaluation
	$(MAKE) report

report: install  ## rebuild every table, CSV and figure of docs/results from its shipped runs (docs/results/runs)
	$(call rebuild,docs/results)

# The menagerie-size study (conf/experiment/size_study.yaml; how long: docs/speed.md, "How long things take"), its candidates
# evaluated again and its report, into $(SIZE_DIR); run again after a kill: it finishes the stopped jobs and
# skips the complete ones.
# Its size-10 runs are the main study's max-reward runs of seeds 0-4 (the same configuration: a test checks
# it), copied in where complete, so that the sweep finds them done and skips them.
size-study: install  ## max-reward at menagerie sizes 1, 3, 10, 30 x 5 seeds, into outputs/size_study (make publish-size: into docs/results/size)
	@for seed in 0 1 2 3 4; do \
		main="$(REPRO_DIR)/experiment=cpu_repro,seed=$$seed,selfplay=max_reward"; \
		size="$(SIZE_DIR)/experiment=size_study,seed=$$seed,selfplay.size=10,selfplay=max_reward"; \
		if [ ! -e "$$size" ] && grep -qs '"state": "complete"' "$$main/run.json"; then \
			mkdir -p "$(SIZE_DIR)" && cp -r "$$main" "$$size.partial" && mv "$$size.partial" "$$size" && \
			echo "size 10, seed $$seed: the main study's run ($$main)"; \
		fi; \
	done
	$(PY) -m marl_sp.train -m experiment=size_study hydra.sweep.dir=$(SIZE_DIR)
	$(call candidates,$(SIZE_DIR))
	$(PY) -m marl_sp.report $(SIZE_DIR) --out $(SIZE_DIR)/report
	@echo "results: $(SIZE_DIR)/report; make publish-size ships them into docs/results/size"

publish-size: install  ## ship $(SIZE_DIR)'s run logs into docs/results/size/runs and rebuild docs/results/size from them
	$(call ship,$(SIZE_DIR),docs/results/size)
	$(call rebuild,docs/results/size)

lint: install  ## ruff check and format check
	$(PY) -m ruff check marl_sp tests benchmarks
	$(PY) -m ruff format --check marl_sp tests benchmarks

format: install  ## ruff fixes and formatting
	$(PY) -m ruff check --fix marl_sp tests benchmarks
	$(PY) -m ruff format marl_sp tests benchmarks

clean:  ## remove .venv and every run output
	rm -rf .venv outputs multirun wandb .pytest_cache .ruff_cache
