#!/usr/bin/env bash
# GPU call B of a session (after gpu_session.sh): quantum SAC throughput and return curve, the
# circuit's large-batch and many-qubit rows, then the paper's walker2d experiment (5 seeds per
# method, both actors) with the best seed's GIFs rendered through EGL.
#   UNROLL=16 STEPS=200000 OUT=... bash experiments/gpu_session2.sh
set -u
out=${OUT:-bench_out}
unroll=${UNROLL:-1}
mkdir -p "$out"
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1 MUJOCO_GL=egl
nvidia-smi --query-gpu=name --format=csv,noheader
timeout 100 python3 experiments/bench_sac.py quantum --seconds 35 --evals 4 --steps 2000000 \
  --overrides "{\"update_unroll\": $unroll}" --out "$out/quantum.json" 2>&1 | grep -vi warn | tail -7
timeout 80 python3 experiments/bench_circuit.py --sections b,c --out "$out/circuit_bc.json" 2>&1 | grep -vi warn | tail -12
name=walker2d-gpu
timeout ${PAPER_S:-330} python3 experiments/paper_walker2d.py --name $name --steps ${STEPS:-200000} --seeds 5 \
  --eval-every ${EVAL_EVERY:-6} -- --update-unroll $unroll 2>&1 | grep -vi warn | tail -30
# What the report is built from: everything but the checkpoints (git-ignored raw/ stays small).
mkdir -p "$out/results"
(cd experiments/results && tar cf - --exclude checkpoints $name | tar xf - -C "$out/results")
