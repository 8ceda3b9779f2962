PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test lint docs clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

# pip would byte-compile every installed file (78 s of a 123 s install here); instead the
# runs below compile what they import, once, even where PYTHONDONTWRITEBYTECODE is set
COMPILING := env -u PYTHONDONTWRITEBYTECODE

# the documentation site, into build/site; --strict: a broken link or reference fails
MKDOCS := NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --quiet

$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(BIN)/pip install --quiet --no-compile -e .
	touch $@

$(VENV)/.installed-dev: $(BIN)/python pyproject.toml Makefile
	$(BIN)/pip install --quiet --no-compile -e ".[dev,distributed,tensorboard]"
	touch $@

demo: $(VENV)/.installed
	$(COMPILING) $(BIN)/wsl-gym demo

test: $(VENV)/.installed-dev
	$(BIN)/ruff check wsl_gym baselines tests benchmarks
	$(MKDOCS)
	$(COMPILING) $(BIN)/python -m pytest

docs: $(VENV)/.installed-dev
	$(MKDOCS)

lint: $(VENV)/.installed-dev
	$(BIN)/ruff check wsl_gym baselines tests benchmarks

clean:
	rm -rf $(VENV) build *.egg-info
