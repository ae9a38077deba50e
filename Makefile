# The README's commands. Every target runs the idempotent set-up first.
.PHONY: setup test lint demo bench clean

VENV := .venv/bin

setup:
	@bash scripts/setup.sh

lint: setup
	$(VENV)/ruff check .
	$(VENV)/ruff format --check .

test: setup lint
	$(VENV)/python -m pytest tests

demo: setup
	@bash scripts/demo.sh

bench: setup
	@for b in benchmarks/*.py; do echo "== $$b"; $(VENV)/python $$b || exit 1; done

clean:
	rm -rf .venv .pytest_cache .ruff_cache
