# tunnel-marl: `make demo` runs the main job, `make test` the tests.
# Each target installs what it needs into .venv by itself.

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-slow bench bench-train lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev,train,render,ray,es]'
	$(VENV)/bin/tunnel-marl compile
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/tunnel-marl reproduce --quick --out runs/demo
	$(VENV)/bin/tunnel-marl benchmark --quick --out runs/demo/benchmark

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadgroup

test-slow: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadgroup -m slow

bench: $(STAMP)
	$(VENV)/bin/tunnel-marl bench

bench-train: $(STAMP)
	$(VENV)/bin/tunnel-marl bench --training

lint: $(STAMP)
	$(VENV)/bin/ruff check tunnel_marl tests baselines experiments

clean:
	rm -rf $(VENV) runs .pytest_cache
