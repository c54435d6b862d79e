# Two entry points on a fresh machine: `make demo` (the main job) and `make test` (all the
# tests, the one CI command); `make test-fast` is the developer's loop (docs/development.md,
# "Test tiers"). They create ./.venv and install the project into it first (once; again when
# pyproject.toml or constraints.txt changes), at the versions of constraints.txt.

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast simulate bench lint clean
.PHONY: js-deps

# The independent MCAP reader of tests/test_mcap_independent.py (Node.js packages, locked).
JS_DEPS := tests/mcap_js/node_modules/.package-lock.json

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# The test group and the ROS 2 node's (rclpy with Fast DDS, as wheels): CI tests both.
	$(BIN)/pip install --quiet -c constraints.txt -e '.[test,ros2]'
	# The learning core's compiled kernels, into their cache now rather than at first use.
	$(BIN)/python -c 'from taskpref.services.core import kernels; kernels.warm_up()'
	# matplotlib's font cache, built once now rather than in the first plot.
	$(BIN)/python -c 'import matplotlib.font_manager'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/taskpref demo

simulate: $(STAMP)
	$(BIN)/taskpref simulate

bench: $(STAMP)
	$(BIN)/taskpref bench

lint: $(STAMP)
	$(BIN)/ruff check .

$(JS_DEPS): tests/mcap_js/package-lock.json
	@command -v npm >/dev/null || { echo "make test: the tests marked node need Node.js 20+ and" \
	    "npm (Debian: apt-get install nodejs npm)" >&2; exit 1; }
	npm ci --no-audit --no-fund --prefix tests/mcap_js
	touch $(JS_DEPS)

js-deps: $(JS_DEPS)

test: $(STAMP) $(JS_DEPS)
	$(BIN)/ruff check .
	$(BIN)/pytest

# No test that starts processes, a browser, Node.js or network namespaces, and none marked slow.
test-fast: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/pytest -m "not (processes or slow)"

clean:
	rm -rf $(VENV) out .pytest_cache .ruff_cache
