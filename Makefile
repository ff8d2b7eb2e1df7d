# The two front-door commands (README): `make demo` runs the main job, `make test` the tests.
# Both create .venv on first use (scripts/setup.sh); re-running the set-up is fast and harmless.
.PHONY: setup demo test lint bench

setup:
	@bash scripts/setup.sh

demo: setup
	.venv/bin/mushroom-harvest demo --out runs/demo

test: setup
	.venv/bin/ruff check src tests benchmarks scripts
	.venv/bin/python -m pytest -q

lint: setup
	.venv/bin/ruff check src tests benchmarks scripts

bench: setup
	.venv/bin/python benchmarks/sim_step.py
