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

# One torch thread per worker: two workers with torch's default threads each oversubscribe 2 cores (a training
# step measured 6-8x slower). Files go to workers whole, so a module's fixtures are built once.
TEST_FLAGS := -q -p no:cacheprovider -n auto --dist loadfile

test: env
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest $(TEST_FLAGS)

lint: env
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test-fast: env
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest $(TEST_FLAGS) -m "not slow"

clean:
	rm -rf $(VENV) $(DEMO_OUT)
