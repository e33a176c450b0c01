# bevpf — the two commands of the quick start are `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: setup demo test bench fuzz clean

setup: $(STAMP)

# torch==2.14.1 / torchvision==0.29.1 come from the wheels on this machine's disk (see README).
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade --quiet pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

# The web console on the built-in demo (the world is generated on the first start); Ctrl+C stops it.
demo: setup
	$(BIN)/bevpf console

# pytest exits 5 when it collects no test (a broken conftest, a filter that matches nothing): a failure.
test: setup
	@$(BIN)/pytest -q; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: FAILED: pytest collected no tests (exit 5)" >&2; fi; exit $$rc

bench: setup
	$(BIN)/bevpf world bench

# The long contract fuzzing of the console (≥ 20 000 REST examples, ≥ 20 000 websocket messages; ~10 min on
# two cores); not part of `make test`, which runs the same tests with small budgets.
fuzz: setup
	$(BIN)/python tools/fuzz_console.py

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
