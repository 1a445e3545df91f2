# Every target creates .venv and installs the pinned project on first use.
# GPU=1 installs jax's CUDA 12 build as well (pip install -e '.[cuda12]').
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
GPU    ?=
QUANTUM ?=
# A switch is 1 or 0 (or unset): GPU=0 must not install the CUDA build.
$(foreach switch,GPU QUANTUM,$(if $(filter-out 0 1,$($(switch))),$(error $(switch)=$($(switch)): give 1 or 0)))
comma  := ,
EXTRAS := test,plots$(if $(filter 1,$(GPU)),$(comma)cuda12)
STAMP  := $(VENV)/.installed$(if $(filter 1,$(GPU)),-gpu)
ENV    ?= walker2d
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
	$(VENV)/bin/qdrl-train --env $(ENV) $(if $(filter 1,$(QUANTUM)),--quantum) $(ARGS)

sweep: $(STAMP)
	$(VENV)/bin/qdrl-sweep --env $(ENV) $(if $(filter 1,$(QUANTUM)),--quantum) $(ARGS)

bench: $(STAMP)
	$(PY) benchmarks/bench_circuit.py $(ARGS)

render: $(STAMP)
	$(VENV)/bin/qdrl-render $(RUN) $(ARGS)

clean-venv:
	rm -rf $(VENV)
