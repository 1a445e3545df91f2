#!/usr/bin/env bash
# Wheels for the offline GPU machine, trimmed to fit the 64 MiB transfer with PennyLane's
# required pennylane_lightning: mujoco imports without mujoco-studio (checked with mujoco 4.0.1),
# so its two studio wheels (11 MiB) make room. Run from the repository root.
set -euo pipefail
# imageio: GIFs of rollouts (render). termcolor: `import pennylane` fails without it there, which
# cost the PennyLane rows of bench_circuit and the GPU parity tests one session.
bash ../shared/device/wheels.sh pennylane_lightning==0.45.0 imageio termcolor
rm -f .whl/mujoco_studio-*.whl .whl/mujoco_studio_wasm-*.whl .whl/scipy_openblas32-*.whl
du -sh .whl
