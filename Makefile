# The same commands locally and in CI (each script sets up .venv itself).
.PHONY: demo test lint format bench

demo:
	bash scripts/demo

test:
	bash scripts/test

lint:
	bash scripts/setup
	.venv/bin/ruff check app tests bench
	.venv/bin/ruff format --check app tests bench
	.venv/bin/mypy

format:
	.venv/bin/ruff format app tests bench

bench:
	bash scripts/bench
