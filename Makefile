# Two commands set everything up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-all install bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip >/dev/null
	$(BIN)/pip install -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/dmf demo --out demo_out

# The fast tier: every oracle, architecture rule and command smoke run; the slow tier (`-m slow`) adds the
# long trainings, the multi-process runs and the benchmarks' smoke tests.
test: $(STAMP)
	DMF_FUZZ_EXAMPLES=25 $(BIN)/python -m pytest -n 2 --dist worksteal --durations=15 -m "not slow" tests

test-all: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist worksteal --durations=25 tests

bench: $(STAMP)
	$(BIN)/python -m benchmarks.exact_fields

clean:
	rm -rf $(VENV) demo_out .pytest_cache
