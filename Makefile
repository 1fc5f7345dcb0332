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

test: setup
	$(PY) -m ruff check capture img_core tests
	OMP_NUM_THREADS=$${OMP_NUM_THREADS:-1} $(PY) -m pytest

bench: setup
	$(PY) -m img_core.bench
