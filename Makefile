PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test lint clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(BIN)/pip install --quiet -e .
	touch $@

$(VENV)/.installed-dev: $(BIN)/python pyproject.toml Makefile
	$(BIN)/pip install --quiet -e ".[dev,distributed]"
	touch $@

demo: $(VENV)/.installed
	$(BIN)/wsl-gym demo

test: $(VENV)/.installed-dev
	$(BIN)/ruff check wsl_gym baselines tests benchmarks
	$(BIN)/python -m pytest

lint: $(VENV)/.installed-dev
	$(BIN)/ruff check wsl_gym baselines tests benchmarks

clean:
	rm -rf $(VENV) build *.egg-info
