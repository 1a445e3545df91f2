# Every target creates .venv and installs the pinned project on first use.
# GPU=1 installs jax's CUDA 12 build as well (pip install -e '.[cuda12]').
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
GPU    ?=
comma  := ,
EXTRAS := test,plots$(if $(GPU),$(comma)cuda12)
STAMP  := $(VENV)/.installed$(if $(GPU),-gpu)
ENV    ?= walker2d
QUANTUM ?=
ARGS   ?=

.PHONY: test train sweep bench render clean-venv

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[$(EXTRAS)]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder --durations=15 $(ARGS)

train: $(STAMP)
	$(VENV)/bin/qdrl-train --env $(ENV) $(if $(QUANTUM),--quantum) $(ARGS)

sweep: $(STAMP)
	$(VENV)/bin/qdrl-sweep --env $(ENV) $(if $(QUANTUM),--quantum) $(ARGS)

bench: $(STAMP)
	$(PY) benchmarks/bench_circuit.py $(ARGS)

render: $(STAMP)
	$(VENV)/bin/qdrl-render $(RUN) $(ARGS)

clean-venv:
	rm -rf $(VENV)
