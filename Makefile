# The README's two commands: `make demo` and `make test`. Each sets up .venv itself.
# Tests run torch single-threaded: on 2 shared cores, OpenMP threads mostly wait on each other.
VENV ?= .venv
PY := $(VENV)/bin/python
OUT ?= out/demo

.PHONY: setup demo test lint bench
setup:
	@bash scripts/setup.sh

demo: setup
	$(VENV)/bin/img-capture --replay recordings/sample_turntable.bag -o $(OUT)

test: lint
	OMP_NUM_THREADS=$${OMP_NUM_THREADS:-1} $(PY) -m pytest

# The lint step: style, the import layers of img_core (pyproject.toml [tool.importlinter]) and
# the types of img_core and capture (mypy, [tool.mypy]).
lint: setup
	$(PY) -m ruff check capture img_core tests
	$(VENV)/bin/lint-imports
	$(PY) -m mypy

bench: setup
	$(PY) -m img_core.bench
