# Two commands on a fresh machine (see README):
#   make train   set up .venv and run recipes/dagger_dnc.py on its small default
#   make test    set up .venv and run the whole test suite (the Ray backend's tests included:
#                setup installs the optional ray extra)
# Also: make mutate  mutation testing of the modules behind the reported numbers (not part
#                    of make test; minutes per module)
# TORCH_SPEC picks the torch build; the default takes the CPU wheel where one lies on disk
# and an ordinary PyPI build elsewhere. An existing torch in the venv is kept.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
TEST_WORKERS ?= 2
PY := $(VENV)/bin/python
STAMP := $(VENV)/.memnav_installed

.PHONY: setup train test lint bench mutate

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install --quiet "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet -e ".[recipes,dev,bench,ray]"
	touch $(STAMP)

setup: $(STAMP)

train: setup
	$(PY) recipes/dagger_dnc.py

# The suite runs in TEST_WORKERS processes (pytest-xdist; the long end-to-end tests are
# spread by work stealing). TEST_WORKERS=0 runs it in this process.
test: setup
	HYPOTHESIS_PROFILE=ci $(PY) -m pytest -n $(TEST_WORKERS) --dist worksteal

lint: setup
	$(VENV)/bin/ruff check memnav_rl recipes tests benchmarks tools

bench: setup
	for f in benchmarks/*.py; do $(PY) $$f || exit 1; done

# Mutation testing of the modules that compute reported numbers, each against its own
# tests (tools/mutate.py; not part of `make test`). MUTATE=confidence picks modules.
mutate: setup
	$(PY) tools/mutate.py $(MUTATE)
