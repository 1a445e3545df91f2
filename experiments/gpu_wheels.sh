#!/usr/bin/env bash
# Wheels for the offline GPU machine, trimmed to leave room in the 64 MiB transfer (wheels
# plus the working tree, whose committed results grow). PennyLane lists pennylane_lightning as
# a requirement but imports and runs default.qubit without it (checked with 0.45.1 by blocking
# its import), so its 25 MiB wheel stays out; mujoco imports without mujoco-studio (checked with
# mujoco 4.0.1), so its two studio wheels (11 MiB) go; PyOpenGL/glfw (3 MiB) go too: that
# machine has no libEGL/OSMesa, so nothing renders there (rendering is done elsewhere from
# policy.msgpack), and every part of gpu_session.sh ran without them (2026-12-13).
# Run from the repository root.
set -euo pipefail
# imageio: GIFs of rollouts (render). termcolor: `import pennylane` fails without it there, which
# cost the PennyLane rows of bench_circuit and the GPU parity tests one session.
bash ../shared/device/wheels.sh imageio termcolor
rm -f .whl/mujoco_studio-*.whl .whl/mujoco_studio_wasm-*.whl .whl/scipy_openblas32-*.whl .whl/pyopengl-*.whl .whl/glfw-*.whl
du -sh .whl
