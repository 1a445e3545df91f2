# Every target creates .venv and installs the pinned project on first use.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
ENV    ?= walker2d
QUANTUM ?=
ARGS   ?=

.PHONY: test train bench render clean-venv

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[test,plots]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder --durations=15 $(ARGS)

train: $(STAMP)
	$(PY) -m qdrl_jax.train --env $(ENV) $(if $(QUANTUM),--quantum) $(ARGS)

bench: $(STAMP)
	$(PY) experiments/bench_circuit.py $(ARGS)

render: $(STAMP)
	$(PY) -m qdrl_jax.render $(RUN) $(ARGS)

clean-venv:
	rm -rf $(VENV)
