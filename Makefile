# Two commands do all the set-up on a fresh machine with Python 3.11 and pip:
#   make demo   simulate the default vineyard: bag, ground truth and pictures in demo/
#   make test   the test suite
# Each makes (or reuses) the virtual environment in .venv.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: demo test lint bench clean

$(VENV)/.installed: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[dev]'
	touch $@

demo: $(VENV)/.installed
	$(BIN)/vitrude simulate --scene default --out demo --overwrite

test: $(VENV)/.installed
	$(BIN)/python -m pytest -q

lint: $(VENV)/.installed
	$(BIN)/ruff check vitrude slam tests benchmarks
	$(BIN)/mypy vitrude slam

bench: $(VENV)/.installed
	$(BIN)/python benchmarks/render_throughput.py

clean:
	rm -rf demo .pytest_cache
