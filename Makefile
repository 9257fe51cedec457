# Entry points used by the README and CI. `make setup` is idempotent and runs first.
PY := .venv/bin/python

.PHONY: setup train test test-all lint bench

setup:
	@bash .ci/setup.sh

train: setup
	$(PY) train.py

test: setup
	$(PY) -m pytest -q -x --timeout=900

test-all: setup
	$(PY) -m pytest -q -m "" --timeout=1800

lint: setup
	.venv/bin/ruff check insconv tests bench data export train.py eval.py

bench: setup
	$(PY) bench/sparse_conv.py
