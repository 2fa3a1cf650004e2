# Two entry points for a newcomer: `make demo` and `make test`.
# Both create the virtual environment in .venv (inside the checkout) on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO := demo_out

.PHONY: demo test test-all lint clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# `sceneopt demo`: a fresh scene rendered, detected, estimated, optimized and scored (demo_out/run/).
demo: $(STAMP)
	bash examples/demo.sh $(DEMO)

# The default suite (minutes): everything but the tests marked slow.
test: $(STAMP)
	$(BIN)/python -m pytest -m "not slow"

# Everything, the slow tests included (whole commands, scripts and documents as written; CI runs this).
test-all: $(STAMP)
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(DEMO) .pytest_cache
