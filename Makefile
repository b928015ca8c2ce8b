# Two entry points: `make demo` (main job on the bundled sample) and `make test` (lint + tests).
# Both create the virtual environment on first use; nothing but Python 3.10+ is needed beforehand.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
# torch 2.13.0 is the CPU build the CI machines carry on local disk (installs in seconds); the optional
# timm path needs torch 2.14.1 + torchvision 0.29.1 instead (see README, "Pinned versions").
TORCH  ?= torch==2.13.0
STAMP  := $(VENV)/.installed

.PHONY: demo test lint format bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "$(TORCH)"
	$(PY) -m pip install --quiet -e ".[test,sample]"
	touch $(STAMP)

demo: $(STAMP)
	$(PY) examples/elfnet.py demo

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(PY) -m pytest

lint: $(STAMP)
	$(VENV)/bin/ruff check .

format: $(STAMP)
	$(VENV)/bin/ruff format .

bench: $(STAMP)
	$(PY) benchmarks/run_all.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis
