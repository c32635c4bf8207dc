# Two set-up commands (README): `make run` (main job) and `make test` (tests).
# Each creates or reuses the virtual environment .venv by itself.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test venv benchmark clean

venv: $(STAMP)

$(STAMP): setup.cfg pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# A plain torch requirement pulls a multi-GB CUDA build: install the CPU build first,
	# unless some torch is already importable.
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

run: $(STAMP)
	$(PY) -m sb3_dacmp.demo --gif demo.gif

test: $(STAMP)
	$(PY) -m pytest -q

benchmark: $(STAMP)
	$(PY) -m benchmarks.env_speed

clean:
	rm -rf $(VENV) build *.egg-info
