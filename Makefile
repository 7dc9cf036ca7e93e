# Everything a fresh machine with Python 3.11 and pip needs.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin

.PHONY: install test test-slow test-all train paper clean

$(BIN)/activate: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	$(BIN)/pip install -e ".[test]"
	touch $(BIN)/activate

install: $(BIN)/activate

# The fast tier: lint, unit tests, every public surface as a tiny jitted smoke test,
# the CLI end to end (a few minutes), on every core (pytest-xdist: one process per core,
# each test single-core). test-slow is the slow tier (pytest -m slow, also on every
# core): fidelity, learning, distributed and narrow-phase tests. CI runs both tiers.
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
	rm -rf $(VENV) .pytest_cache
