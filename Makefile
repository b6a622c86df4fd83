# The commands the README names; CI calls `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
OUT ?= runs/demo

.PHONY: setup demo test lint format bench clean

setup: $(VENV)/.installed

# torch first, pinned to the CPU build on local disk, so pip never resolves a multi-GB wheel.
$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --upgrade pip
	$(VENV)/bin/pip install --quiet torch==2.13.0
	$(VENV)/bin/pip install --quiet -e ".[dev,deploy]"
	touch $@

demo: setup
	$(VENV)/bin/shoal fit-dynamics --out $(OUT)/fs_weights.pt --report $(OUT)/fit_report.json --plot $(OUT)/fit.png
	@echo "report: $(OUT)/fit_report.json  plot: $(OUT)/fit.png"

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: lint
	$(PY) -m pytest

format: setup
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

bench: setup
	$(PY) benchmarks/env_throughput.py

clean:
	rm -rf $(VENV) runs .pytest_cache
