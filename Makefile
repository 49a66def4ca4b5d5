# One-command setup, run and test. Each target creates .venv when missing,
# installs the CPU build of torch==2.13.0 first, then the package.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup run test lint bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

setup: $(STAMP)

run: $(STAMP)
	$(VENV)/bin/lsdtorch train lasa:Angle --out outputs/Angle.pt --plot outputs/Angle.png

test: $(STAMP)
	$(VENV)/bin/ruff check lsdtorch tests examples benchmarks
	$(PY) -m pytest -q

bench: $(STAMP)
	$(VENV)/bin/lsdtorch bench lasa --method lsd-iqp --jobs 1 --json outputs/bench/lsd-iqp.json --save-dir outputs/policies

clean:
	rm -rf $(VENV) outputs .pytest_cache
