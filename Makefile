# Entry points used by the README and CI. `make setup` is idempotent and runs first.
PY := .venv/bin/python

.PHONY: setup train test test-all lint bench results gpu-prepare gpu-check

setup:
	@bash .ci/setup.sh

train: setup
	$(PY) train.py

test: setup
	$(PY) -m pytest -q -x --timeout=900

test-all: setup
	$(PY) -m pytest -q -m "" --timeout=1800

# ruff (line length enforced), then the functions of the highest McCabe complexity (a report)
lint: setup
	.venv/bin/ruff check insconv tests bench data export train.py eval.py
	@echo "complexity > 10 (McCabe; report only):"
	@.venv/bin/ruff check --select C901 --config 'lint.mccabe.max-complexity=10' --exit-zero \
		--output-format concise --no-cache insconv | grep C901 | sort -t'(' -k2 -n -r

bench: setup
	$(PY) bench/sparse_conv.py

# docs/RESULTS.md: the paper's ablations over three training seeds (trains and exports what is missing)
results: setup
	bash bench/results.sh

# The GPU check (docs/BENCHMARKS.md, "GPU"): `gpu-prepare` here (pytest's wheels for a GPU
# machine without it, and a 2 cm online run's change sets: the TSDF needs open3d, which the GPU
# machine lacks; into .gpu/, which travels with the tree), `gpu-check` on the GPU machine.
gpu-prepare: setup
	$(PY) -m pip download --quiet --no-deps --only-binary=:all: -c constraints.txt -d .gpu/wheels \
		pytest pluggy iniconfig pygments packaging
	$(PY) bench/online_replay.py record --out .gpu/online_2cm.npz --voxel 0.02 --frames 300

gpu-check:
	bash .ci/gpu_check.sh
