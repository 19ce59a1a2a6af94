# Two commands do all the set-up on a fresh machine (Python 3.12 via pyenv or uv):
#   make train      evolve with the default config (extra options: make train ARGS="--seed 3")
#   make test       run the test suite
# Both install uv if needed and create .venv from uv.lock (exact pinned versions).

UV ?= $(shell command -v uv 2>/dev/null || echo "python3 -m uv")
ARGS ?=

.PHONY: setup train test lint bench

setup:
	@command -v uv >/dev/null 2>&1 || python3 -m uv --version >/dev/null 2>&1 || python3 -m pip install -q uv
	@$(UV) sync --frozen --extra dev --quiet

train: setup
	$(UV) run --frozen python -m quadstep.train $(ARGS)

# the suite on two pytest-xdist workers (pyproject's addopts); -n 0 runs one process
test: setup
	$(UV) run --frozen pytest -q $(ARGS)

lint: setup
	$(UV) run --frozen ruff check . && $(UV) run --frozen ruff format --check .

bench: setup
	$(UV) run --frozen python -m quadstep.bench $(ARGS)
