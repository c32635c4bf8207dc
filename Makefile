# Two set-up commands (README): `make run` (main job) and `make test` (tests).
# Each creates or reuses the virtual environment .venv by itself.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run demo test docs venv benchmark clean

venv: $(STAMP)

$(STAMP): setup.cfg pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# A plain torch requirement pulls a multi-GB CUDA build: install the CPU build first,
	# unless some torch is already importable.
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[test,docs,experiments,zoo,plots,trajopt]"
	touch $(STAMP)

# The main job: train the package's default config through rl-zoo3 (zoo_configs/dualppo.yml: residual
# DACMP, 50 updates of C = 80 000 transitions = 4e6 steps; TensorBoard logs in logs/tensorboard, the
# model in logs/dualppo/SpaceManipulator-v0_<n>/), then evaluate it over DACMP_EVAL_EPISODES PyBullet
# episodes and render one episode to dacmp.gif. About 45 min of training on 2 CPU cores (fp32 without
# native bf16; docs/speed.md). Shorter: `DACMP_TIMESTEPS=800000 make run` (10 updates). The paper's own
# configuration is zoo_configs/dualppo_paper.yml (150 updates, TESG).
DACMP_TIMESTEPS ?=
DACMP_EVAL_EPISODES ?= 1000
run: $(STAMP)
	$(PY) -m sb3_dacmp.zoo --algo dualppo --env SpaceManipulator-v0 -conf zoo_configs/dualppo.yml \
		-f logs -tb logs/tensorboard --eval-freq -1 --progress $(if $(DACMP_TIMESTEPS),-n $(DACMP_TIMESTEPS))
	$(PY) -m sb3_dacmp.evaluate --folder logs --episodes $(DACMP_EVAL_EPISODES) --n-envs 2 --json logs/dacmp_eval.json
	$(PY) -m sb3_dacmp.enjoy --folder logs --gif dacmp.gif

demo: $(STAMP)
	$(PY) -m sb3_dacmp.demo --gif demo.gif

test: $(STAMP)
	$(PY) -m pytest -q

# The documentation site (Sphinx + myst-parser), warnings as errors, into docs/_build/html
docs: $(STAMP)
	$(PY) -m sphinx -b html -E -n -W --keep-going docs docs/_build/html

benchmark: $(STAMP)
	$(PY) -m benchmarks.env_speed

clean:
	rm -rf $(VENV) build *.egg-info
