# Two commands do all the set-up on a fresh clone:
#   make demo   short meta-train + meta-test on PointGoal, prints per-episode returns
#   make test   the test suite (what CI runs)
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# torch is pinned through constraints.txt: a CPU build of 2.13.0 lies on the lab machines' disk,
# any other version downloads a CUDA build of several GB.
PIP_INSTALL := $(BIN)/pip install --quiet --constraint constraints.txt

.PHONY: venv demo test lint benchmarks clean

$(BIN)/.installed: setup.cfg pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(PIP_INSTALL) torch==2.13.0
	$(PIP_INSTALL) -e ".[tests,zoo,plots,video,tensorboard]"
	touch $@

venv: $(BIN)/.installed

demo: venv
	$(BIN)/python -m sb3_elue.demo

test: venv
	$(BIN)/python -m pytest -q -n auto --dist loadfile tests

lint: venv
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy sb3_elue

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
