# The README's two commands: `make demo` and `make test`. Each sets up .venv itself.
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
	$(PY) -m pytest

bench: setup
	$(PY) -m img_core.bench
