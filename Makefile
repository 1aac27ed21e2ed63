.PHONY: setup demo test lint bench clean
PY := .venv/bin/python

setup:
	bash scripts/setup.sh

demo: setup
	.venv/bin/liphys demo --out runs/demo

test: setup
	$(PY) -m ruff check src tests benchmarks experiments
	$(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder

lint:
	$(PY) -m ruff check src tests benchmarks experiments
	$(PY) -m ruff format --check src tests benchmarks experiments

bench:
	$(PY) benchmarks/bench_generate.py
	$(PY) benchmarks/bench_ops.py
	$(PY) benchmarks/bench_simulator.py
	OMP_NUM_THREADS=1 $(PY) benchmarks/bench_viscosity.py
	$(PY) benchmarks/bench_render.py
	OMP_NUM_THREADS=1 $(PY) benchmarks/bench_learn.py --sizes small

clean:
	rm -rf runs .pytest_cache .ruff_cache
