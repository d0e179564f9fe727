# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
# Both create .venv if it is missing. torch==2.13.0 is installed first, on its own:
# a plain "torch" requirement with nothing installed would pull a multi-GB CUDA build.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.kix-installed
TORCH_VERSION ?= 2.13.0

.PHONY: setup test test-slow test-install lint format demo clean

setup: $(STAMP)

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet "torch==$(TORCH_VERSION)"

$(STAMP): $(PY) pyproject.toml registry/pyproject.toml skills/pyproject.toml
	$(PY) -m pip install --quiet -e ./registry -e ./skills -e ".[dev,tensorboard,ray]"
	touch $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

# pytest exits 5 when it collects no tests, so an empty suite fails here too.
test: lint
	$(VENV)/bin/pytest

# Long tests (marked slow) are deselected by default.
test-slow: $(STAMP)
	$(VENV)/bin/pytest -m slow

# pip install ./registry ./skills . in a fresh venv, without this Makefile.
test-install: $(STAMP)
	$(VENV)/bin/pytest -m slow tests/test_install.py

# The environments, the planner, the shipped skills, and the bundled checkpoints
# evaluated against BASE and the planner on 1Dlhb (with the return-profile plot).
demo: $(STAMP)
	$(VENV)/bin/kix envs
	$(VENV)/bin/kix plan --task all --episodes 5
	$(VENV)/bin/kix skills list
	$(VENV)/bin/kix eval --env 1dlhb --episodes 50 --plot demo-1dlhb.png
	$(VENV)/bin/kix eval --task all --episodes 20 --plot demo-tasks.png
	$(VENV)/bin/kix render --env 1dlhb --seed 1000003 --out demo-episode.gif

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
