# The commands the README names; CI calls `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
OUT ?= runs/demo
# torch threads of the demo's training: the machine's cores, at most 2 (on 2 idle cores, 2
# threads trained p2_mhsa's first 1000 episodes 23 % faster than 1, with bitwise the same
# result; a job beside the demo makes the second thread a loss: `make demo THREADS=1` then)
THREADS ?= $(shell n=$$(nproc 2>/dev/null || echo 1); [ $$n -gt 2 ] && n=2; echo $$n)

.PHONY: setup demo test lint format bench mutate fuzz clean

setup: $(VENV)/.installed

# torch first, pinned to the CPU build on local disk, so pip never resolves a multi-GB wheel.
$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --upgrade pip
	$(VENV)/bin/pip install --quiet torch==2.13.0
	$(VENV)/bin/pip install --quiet -e ".[dev,deploy,vision,benchmarl]"
	touch $@

# The main job: train the default MARL-MHSA team (all 7000 episodes, about 12 min on 2 quiet cores), evaluate, render.
demo: setup
	rm -rf $(OUT)  # the demo's own folder: each demo is a fresh run
	OMP_NUM_THREADS=$(THREADS) $(VENV)/bin/shoal train p2_mhsa train.threads=$(THREADS) --out $(OUT)
	OMP_NUM_THREADS=1 $(VENV)/bin/shoal eval $(OUT) --evader sampling --json $(OUT)/eval_sampling.json
	OMP_NUM_THREADS=1 $(VENV)/bin/shoal render $(OUT)
	@echo "report: $(OUT)/eval.json $(OUT)/eval_sampling.json  curves: $(OUT)/learning_curve.png $(OUT)/success_vs_wallclock.png"
	@echo "pictures: $(OUT)/trajectory.png $(OUT)/episode.gif"

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/lint-imports

test: lint
	OMP_NUM_THREADS=1 $(PY) -m pytest

# The long profile of the generated bad-input suite (tests/test_fuzz_cli.py): 3000 examples.
fuzz: setup
	SHOAL_FUZZ=long OMP_NUM_THREADS=1 $(PY) -m pytest -q tests/test_fuzz_cli.py

format: setup
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

# The data-path mutation check (tests/mutate.py): every listed bug must fail the fast suite.
mutate: setup
	OMP_NUM_THREADS=1 $(PY) tests/mutate.py

# the comparison envs (MPE2, VMAS) are the bench extra; pip keeps torch as it is
bench: setup
	$(VENV)/bin/pip install --quiet -e ".[bench]"
	$(PY) benchmarks/env_throughput.py

clean:
	rm -rf $(VENV) runs .pytest_cache
