# marl_sp — every target sets up .venv itself on first use.
PY := .venv/bin/python
STAMP := .venv/.installed-stamp

.PHONY: install run test bench lint format clean

install: $(STAMP)

# torch first, pinned: a bare torch requirement in a fresh venv would pull a multi-GB CUDA build.
$(STAMP): pyproject.toml
	python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[dev]"
	touch $(STAMP)

run: install  ## the main job on a small default
	$(PY) -m marl_sp.rollout

test: install
	$(PY) -m pytest

bench: install
	$(PY) benchmarks/bench_env.py

lint: install
	$(PY) -m ruff check marl_sp tests benchmarks
	$(PY) -m ruff format --check marl_sp tests benchmarks

format: install
	$(PY) -m ruff check --fix marl_sp tests benchmarks
	$(PY) -m ruff format marl_sp tests benchmarks

clean:
	rm -rf .venv outputs multirun wandb .pytest_cache .ruff_cache
