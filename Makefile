# The README's two commands: `make run` (set up + main job) and `make test` (set up + lint + types + tests).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin

.PHONY: setup bytecode run test test-slow lint bench clean

setup: $(VENV)/.installed bytecode

# The project's bytecode, written here because PYTHONDONTWRITEBYTECODE=1 (set on some machines) stops every process
# from caching it: each service start (and each supervisor restart) then compiles the sources again. Python still
# reads .pyc files under that setting; compileall only rewrites those older than their source.
bytecode: $(VENV)/.installed
	$(BIN)/python -m compileall -q dronestab services schemas bench tests >/dev/null

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade "pip>=24"
	$(BIN)/pip install --quiet -e '.[dev]' --config-settings editable_mode=compat
	touch $@

run: setup
	$(BIN)/dronestab up --sim college-room --mission hold-push \
		--record out/run/flight.rrd --mcap out/run/flight.mcap --run-dir out/run --duration 180

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

test: lint
	$(BIN)/pytest -q

test-slow: setup
	$(BIN)/pytest -q -m slow

bench: setup
	$(BIN)/dronestab bench link --json out/bench/link.json

clean:
	rm -rf $(VENV) out .pytest_cache .mypy_cache .ruff_cache
