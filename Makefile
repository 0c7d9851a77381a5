# marl_sp — every target sets up .venv itself on first use.
PY := .venv/bin/python
STAMP := .venv/.installed-stamp

.PHONY: install run test bench lint format reproduce clean
REPRO_DIR ?= outputs/cpu_repro

install: $(STAMP)

# torch first, pinned: a bare torch requirement in a fresh venv would pull a multi-GB CUDA build.
$(STAMP): pyproject.toml
	python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[dev]"
	touch $(STAMP)

run: install  ## the main job: the paper's best scheme (max-reward self-play), map 45, about 5 minutes
	$(PY) -m marl_sp.train selfplay=max_reward

test: install
	$(PY) -m pytest

bench: install
	$(PY) benchmarks/bench_env.py
	$(PY) benchmarks/bench_train.py

# The paper's comparison scaled to ~40 minutes on 2 cores, its report and cross-play, into docs/results.
reproduce: install
	$(PY) -m marl_sp.train -m experiment=cpu_repro hydra.sweep.dir=$(REPRO_DIR)
	$(PY) -m marl_sp.report $(REPRO_DIR) --out docs/results
	$(PY) -m marl_sp.evaluate $(REPRO_DIR) --episodes 2 --out docs/results/evaluation \
		--gif "$(REPRO_DIR)/seed=0,selfplay=max_reward"
	@echo "results: docs/results (fig2.png, fig3.png, summary.md) and docs/results/evaluation (cross-play)"

lint: install
	$(PY) -m ruff check marl_sp tests benchmarks
	$(PY) -m ruff format --check marl_sp tests benchmarks

format: install
	$(PY) -m ruff check --fix marl_sp tests benchmarks
	$(PY) -m ruff format marl_sp tests benchmarks

clean:
	rm -rf .venv outputs multirun wandb .pytest_cache .ruff_cache
