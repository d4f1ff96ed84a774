# Two commands do all the set-up: `make demo` and `make test`. Each creates .venv/ if it is missing.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
DEMO_OUT ?= demo-out

.PHONY: env demo test test-fast lint clean

$(BIN)/snapseg: pyproject.toml
	@bash scripts/setup_env.sh "$(PYTHON)" "$(VENV)"
	@touch $@

env: $(BIN)/snapseg

demo: env
	$(BIN)/snapseg demo --out $(DEMO_OUT)

test: env
	$(BIN)/python -m pytest -q -p no:cacheprovider

lint: env
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test-fast: env
	$(BIN)/python -m pytest -q -m "not slow"

clean:
	rm -rf $(VENV) $(DEMO_OUT)
