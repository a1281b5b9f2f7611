# The README's commands. Each target does its own set-up and can be run again safely.
PY      ?= python3
VENV    := .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.actaim2-installed
PYTEST_ARGS ?=

.PHONY: setup test demo lint doctor clean

setup: $(STAMP)
	@bash scripts/ensure_system.sh
	@$(VPY) -m actaim2.cli doctor --quiet || (echo "actaim2 doctor failed: see 'make doctor'"; exit 1)

$(STAMP): pyproject.toml scripts/install_python.sh
	@bash scripts/install_python.sh "$(PY)" "$(VENV)"
	@touch $(STAMP)

test: setup
	@$(VPY) -m pytest $(PYTEST_ARGS)

demo: setup
	@$(VENV)/bin/actaim2 demo --out outputs

lint: setup
	@$(VENV)/bin/ruff check .

doctor: $(STAMP)
	@$(VENV)/bin/actaim2 doctor

clean:
	rm -rf outputs .pytest_cache .ruff_cache
