# Everything a fresh machine with Python 3.11 and pip needs.
PYTHON ?= python3
# INSTALL=editable (the default): the checkout, `pip install -e ".[test]"`, into .venv.
# INSTALL=wheel (what CI runs): the sdist, the wheel built from it (`python -m build`,
# checked by twine), that wheel installed into .venv-wheel; the tests then import the
# installed copy (the src layout keeps the checkout's package off sys.path).
INSTALL ?= editable
ifeq ($(INSTALL),wheel)
VENV   := .venv-wheel
else ifeq ($(INSTALL),editable)
VENV   := .venv
else
$(error INSTALL is "$(INSTALL)", but it must be editable or wheel)
endif
BIN    := $(VENV)/bin
export VBDSQN_JAX_TEST_INSTALL := $(INSTALL)

.PHONY: install test test-slow test-all train paper dist clean

$(BIN)/activate: pyproject.toml setup.py
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
ifeq ($(INSTALL),wheel)
	$(MAKE) dist
	$(BIN)/pip install "$$(ls dist/vbdsqn_jax-*.whl)[test]"
else
	$(BIN)/pip install -e ".[test]"
endif
	touch $(BIN)/activate

# The sdist and the wheel built from it, in dist/, checked by twine.
dist:
	$(PYTHON) -m venv .venv-build
	.venv-build/bin/pip install --upgrade pip build twine
	rm -rf dist
	.venv-build/bin/python -m build
	.venv-build/bin/twine check --strict dist/*

install: $(BIN)/activate

# The fast tier: lint, unit tests, every public surface as a tiny jitted smoke test,
# the CLI end to end (a few minutes), on every core (pytest-xdist: one process per core,
# each test single-core). test-slow is the slow tier (pytest -m slow, also on every
# core): fidelity, learning, distributed and narrow-phase tests, and the ones that run a
# compiler. CI runs both tiers.
test: install
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -m "not slow" -n auto --dist loadgroup --durations=10

test-slow: install
	$(BIN)/python -m pytest -m slow -n auto --dist loadgroup --durations=10

test-all: install
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -n auto --dist loadgroup

# A real training job: DQN, DSN, VBDSQN × 4 seeds on CartPole-v1, with a report.
train: install
	$(BIN)/python -m vbdsqn_jax.sweep configs/quickstart.yaml --out runs/quickstart --force

# The paper's experiments (hours on a 2-core CPU; see the configs for the budgets).
paper: install
	$(BIN)/python -m vbdsqn_jax.sweep configs/cartpole.yaml
	$(BIN)/python -m vbdsqn_jax.sweep configs/mountaincar.yaml
	$(BIN)/python -m vbdsqn_jax.sweep configs/lunar.yaml

clean:
	rm -rf .venv .venv-wheel .venv-build .pytest_cache build dist
