# Everything a fresh machine with Python 3.11 and pip needs.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin

.PHONY: install test train clean

$(BIN)/activate: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	$(BIN)/pip install -e ".[test]"
	touch $(BIN)/activate

install: $(BIN)/activate

test: install
	$(BIN)/python -m pytest

clean:
	rm -rf $(VENV) .pytest_cache
