#!/usr/bin/env bash
# The GPU measurements still owed (see BENCHMARKS.md) as named parts, run in the order given,
# each under its own time limit so that a device call of under 10 minutes keeps what finished:
#   bash experiments/gpu_session.sh brax quantum paper      (default: parity circuit_a circuit_ip profile brax quantum circuit_bc paper sweep)
# parts: parity parity_kernel circuit_a circuit_ip profile profile_kernel brax quantum circuit_bc paper sweep heis heis_bc
#        heis_pl heis_quick pl_ratio profile_heis qtune qconfirm graphs step_flags step_flags_humanoid brax_flags
#        trace fixed_solver solver_brax overlap overlap_brax overlap_step candidates all_brax pair_brax
#        inline_graphs inline_brax inline_pair defaults_cli
# Run on the GPU machine from the repository root after the install line of
# experiments/gpu_wheels.sh; results go to $OUT (default bench_out/). UNROLL sets update_unroll
# (gradient updates per loop iteration) for the SAC benchmarks, PAPER_UNROLL (default 1) for the
# paper's sweeps, whose vmapped programs take longer to compile; STEPS the paper's steps per seed,
# METHODS its methods (1M steps per seed needs one call per method).
set -u
out=${OUT:-bench_out}
unroll=${UNROLL:-1}  # 16 bought nothing on an H100 (BENCHMARKS.md) and compiles far slower
mkdir -p "$out" && out=$(cd "$out" && pwd)
# No global MUJOCO_GL=egl: on the GPU machine PyOpenGL finds no libEGL and `import mujoco` then
# fails; qdrl_jax.render picks a working backend itself.
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
quiet() { grep -vi -e warn -e "failed to import"; }

parity() {
  python3 -c "import pennylane; print('pennylane', pennylane.__version__)" 2>&1 | tail -1
  timeout 120 python3 -m pytest -q -p no:cacheprovider tests/test_statevector.py tests/test_lightcone.py \
    -k "pennylane or float32 or values or grads" 2>&1 | tail -2
  parity_kernel
}
parity_kernel() {  # the Pallas light cone through Triton (on the CPU, CI runs it in Pallas' interpreter)
  # (the whole log is kept: a lowering error is longer than a summary line). On an H100
  # (2026-12-14) the L=2 gradient test was still compiling when an 80 s limit cut it.
  timeout ${PARITY_KERNEL_S:-240} python3 -m pytest -q -p no:cacheprovider --durations=5 tests/test_lightcone_kernel.py \
    > "$out/parity_kernel.log" 2>&1; tail -12 "$out/parity_kernel.log"
}
circuit_a() {  # PennyLane's jax rows (jax.core.is_concrete shimmed on jax 0.11) compile for ~45 s (H200)
  timeout ${CIRCUIT_A_S:-160} python3 experiments/bench_circuit.py --sections a --no-gate-by-gate --pennylane-batches 256 \
    --out "$out/circuit_a.json" 2>&1 | quiet | tail -22
}
circuit_ip() {  # per evaluation with 8 unrolled in one program: no per-call dispatch, as in the SAC step
  # B=256 (the targets' size) first, with the kernel's lanes per program, then the larger sizes.
  timeout ${CIRCUIT_IP_S:-300} python3 experiments/bench_circuit.py --sections a,lanes --batches-a 256,1024 \
    --no-gate-by-gate --no-pennylane --in-program 8 --out "$out/circuit_ip.json" 2>&1 | quiet | tail -24
  timeout ${CIRCUIT_IP_BC_S:-200} python3 experiments/bench_circuit.py --sections b,c --no-gate-by-gate --no-pennylane \
    --in-program 8 --out "$out/circuit_ip_bc.json" 2>&1 | quiet | tail -30
}
circuit_bc() {
  timeout 80 python3 experiments/bench_circuit.py --sections b,c --out "$out/circuit_bc.json" 2>&1 | quiet | tail -12
}
profile() {
  # 150 s cut it before the first kind ended (two chunk compiles per kind, ~1 min each, then):
  # one unroll now, and each kind prints and saves when done.
  timeout ${PROFILE_S:-330} python3 experiments/bench_sac.py profile --unrolls $unroll \
    --overrides '{"buffer_size": 20000, "learning_starts": 1024}' --out "$out/profile.json" 2>&1 | quiet | tail -24
}
profile_kernel() {  # the quantum step with the Pallas light cone: does its actor pass reach the MLP's?
  timeout ${PROFILE_S:-330} python3 experiments/bench_sac.py profile --unrolls $unroll --kinds quantum \
    --overrides '{"buffer_size": 20000, "learning_starts": 1024, "circuit_method": "lightcone_kernel"}' \
    --out "$out/profile_kernel.json" 2>&1 | quiet | tail -12
}
brax() {  # the product's walker2d defaults against brax's trainer (since 2026-12-22 the env step
  # recorded whole: on an H100 the 1M-step call took 360 s, BENCHMARKS.md).
  # Needs a call of its own: at 420 s brax's half was cut at 603k of 1M steps (H100, 2026-12-13);
  # both halves of 1M steps took 305 s on an H200 the same night.
  timeout 570 python3 experiments/bench_sac.py brax --steps 1000000 --evals 10 \
    --overrides "{\"update_unroll\": $unroll}" --out "$out/brax.json" 2>&1 | quiet | tail -26
}
defaults_cli() {  # `python -m qdrl_jax.train --env walker2d [--quantum]` at the product's defaults, as a
  # user runs it (progress, evaluations, the final checkpoint); each run's config and metrics come back.
  local kind flag
  for kind in ${CLI_KINDS:-quantum classical}; do
    flag=""; [ "$kind" = quantum ] && flag=--quantum
    timeout ${CLI_S:-150} python3 -m qdrl_jax.train --env walker2d $flag --total-steps ${CLI_STEPS:-303104} \
      --eval-every ${CLI_EVAL_EVERY:-12} --checkpoint-every 1000 --out "/tmp/cli-$kind" 2>&1 | quiet | tr '\r' '\n' | tail -8
    mkdir -p "$out/cli-$kind" && cp "/tmp/cli-$kind/config.json" "/tmp/cli-$kind/metrics.jsonl" "$out/cli-$kind/" 2>/dev/null
  done
}
quantum() {
  timeout 110 python3 experiments/bench_sac.py quantum --seconds 25 --evals 4 --steps 2000000 \
    --overrides "{\"update_unroll\": $unroll}" --out "$out/quantum.json" 2>&1 | quiet | tail -7
}
paper() {  # classical vs quantum, 5 seeds each (and the best seed's GIFs, where the machine has GL)
  python3 -c "from qdrl_jax import render; print('GL backend', render.gl_backend())" 2>&1 | tail -1
  local name=${NAME:-walker2d-gpu}
  timeout ${PAPER_S:-220} python3 experiments/paper_walker2d.py --name $name --steps ${STEPS:-150000} --seeds 5 \
    --methods ${METHODS:-classical,quantum} \
    --eval-every ${EVAL_EVERY:-5} --eval-episodes ${EVAL_EPISODES:-16} -- --update-unroll ${PAPER_UNROLL:-1} \
    2>&1 | quiet | tail -30
  # What the report is built from, as one file ($OUT returns no deep folders): all but the
  # checkpoints. Each member's policy.msgpack comes along, so that `paper_walker2d.py
  # --report-only --gifs` renders the GIFs on a machine with OpenGL (this one has none).
  (cd experiments/results && tar czf "$out/results-$name.tgz" --exclude checkpoints $name)
}
heis() {  # the Heisenberg closed form: GPU parity (the Pallas kernels' first), then time and kernels at B=256
  # On an H100 (2026-12-14) a 70 s limit cut the whole file after 16 tests (x64 compiles are slow there).
  # The L=2 kernels first, then float32 (the dtype SAC runs); the whole log is kept.
  local t=tests/test_heisenberg.py
  timeout ${PARITY_HEIS_S:-150} python3 -m pytest -q -p no:cacheprovider --durations=6 \
    "$t::test_pallas_kernels_equal_xla_autodiff[pallas-9-2]" "$t::test_pallas_kernels_equal_xla_autodiff[pallas_fused-17-2]" \
    "$t::test_pallas_float32_matches_xla" "$t::test_float32_jit_and_vmap" \
    "$t::test_pallas_kernels_equal_xla_autodiff[pallas_fused-9-2]" "$t::test_pallas_kernels_equal_xla_autodiff[pallas_fused-6-1]" \
    > "$out/parity_heis.log" 2>&1; tail -12 "$out/parity_heis.log"
  heis_circuit a,fused_lanes 150
}
heis_circuit() {  # bench sections $1 at B=256 in program, default limit $2 s (CIRCUIT_HEIS_S overrides)
  timeout ${CIRCUIT_HEIS_S:-$2} python3 experiments/bench_circuit.py --sections $1 --batches-a 256 \
    --no-gate-by-gate --no-pennylane --kernel off --in-program 8 --out "$out/circuit_heis.json" 2>&1 | quiet | tail -30
}
heis_quick() {  # what the closed form owed after 2026-12-15, within 60 + 100 + 150 s (the float32
  # parity passed on an H200 on 2026-12-16, and pl_ratio ran there the same day):
  # float32 parity of both kernels at n=17, L=2 (no x64 compiles), section a at B=256 in program
  # (fused statevector and every closed form in one table), then PennyLane per call beside them.
  # The SAC profile needs a call of its own: profile_heis, ~330 s for both kinds on an H100.
  timeout ${PARITY_QUICK_S:-60} python3 -m pytest -q -p no:cacheprovider \
    "tests/test_heisenberg.py::test_pallas_float32_matches_xla" > "$out/parity_heis_f32.log" 2>&1
  tail -3 "$out/parity_heis_f32.log"
  pl_ratio
}
pl_ratio() {  # issue 8's PennyLane target on one card: section a in program, then PennyLane per call
  # (190 s on an H200, 2026-12-16)
  heis_circuit a 100
  heis_pl
}
heis_bc() {  # B=4096 and n in {64, 244}, in program (n=17 is section b's); then heis_pl
  timeout ${CIRCUIT_HEIS_BC_S:-300} python3 experiments/bench_circuit.py --sections b,c --cone-ns 64,244 --no-gate-by-gate --no-pennylane \
    --kernel off --in-program 8 --out "$out/circuit_heis_bc.json" 2>&1 | quiet | tail -46
  heis_pl
}
heis_pl() {  # PennyLane's jax rows against the closed forms, per call at B=256 (PennyLane's compile is ~45 s)
  timeout ${CIRCUIT_HEIS_PL_S:-150} python3 experiments/bench_circuit.py --sections a --batches-a 256 --no-gate-by-gate \
    --kernel off --pennylane-batches 256 --out "$out/circuit_heis_pl.json" 2>&1 | quiet | tail -24
}
profile_heis() {  # classical against quantum with the Heisenberg closed form, same command
  # (HEIS_METHOD=heisenberg for XLA's fusion of it, heisenberg_kernel for its two-map kernels;
  # the default is its one-kernel-each-way form). On an H100 (2026-12-15) the classical kind alone
  # took ~200 s (a 200 s limit cut the quantum one) and the quantum kind alone ~125 s, each
  # with a minute of it compiling the full step: PROFILE_UNROLLS= (empty) skips that row.
  timeout ${PROFILE_S:-330} python3 experiments/bench_sac.py profile --unrolls "${PROFILE_UNROLLS-$unroll}" \
    --overrides "{\"buffer_size\": 20000, \"learning_starts\": 1024, \"circuit_method\": \"${HEIS_METHOD:-heisenberg_fused}\"}" \
    --out "$out/profile_${HEIS_METHOD:-heisenberg_fused}.json" 2>&1 | quiet | tail -16
}
qtune() {  # does the quantum actor close the 1M-step gap to classical with its own learning rates
  # tuned? circuit lr x head lr, 3 seeds each, 18 members in one program. Report here afterwards:
  #   python experiments/report.py experiments/results/walker2d-qtune experiments/results/walker2d-1m/raw/classical
  local dir=experiments/results/walker2d-qtune/raw/quantum
  timeout ${QTUNE_S:-560} python3 -m qdrl_jax.sweep --env walker2d --quantum --seeds 3 --total-steps ${STEPS:-1000000} \
    --circuit-lr 1e-3,3e-3,1e-2 --head-lr 3e-4,1e-3 --eval-every 12 --eval-episodes 8 --no-checkpoints \
    --update-unroll 1 --out $dir 2>&1 | quiet | tail -30
  (cd experiments/results && tar czf "$out/results-walker2d-qtune.tgz" --exclude checkpoints walker2d-qtune)
}
qconfirm() {  # the best qtune pick (circuit 3e-3, head 1e-3) on 5 fresh seeds: was it luck?
  # Report here afterwards (classical: the 1M experiment's 5 seeds):
  #   python experiments/report.py experiments/results/walker2d-qconfirm experiments/results/walker2d-1m/raw/classical
  local dir=experiments/results/walker2d-qconfirm/raw/quantum
  timeout ${QCONFIRM_S:-400} python3 -m qdrl_jax.sweep --env walker2d --quantum --seeds 5 --seed 100 \
    --total-steps ${STEPS:-1000000} --circuit-lr 3e-3 --head-lr 1e-3 --eval-every 12 --eval-episodes 8 \
    --no-checkpoints --update-unroll 1 --out $dir 2>&1 | quiet | tail -12
  (cd experiments/results && tar czf "$out/results-walker2d-qconfirm.tgz" --exclude checkpoints walker2d-qconfirm)
}
graphs() {  # does running loops inside CUDA graphs cut the 128-env walker step? (MJX's solver is a
  # while loop of unknown trip count: one device-to-host sync per iteration, 4 frames per step)
  # Answered on an H100 (2026-12-13): no, 32,775 env steps/s with them against 35,853 without.
  for flags in "" "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"; do
    echo "XLA_FLAGS=$flags"
    XLA_FLAGS="$flags" timeout 90 python3 experiments/bench_envs.py --parts throughput --envs walker2d \
      --num-envs 128,1024 --out "$out/envs_graphs${flags:+_on}.json" 2>&1 | quiet | tail -4
  done
}
step_flags() {  # concurrent CUDA graphs (qdrl_jax/graphs.py) against XLA's defaults, both actors (humanoid:
  # step_flags_humanoid, a call of its own); each variant reports which of chunk, updates and env step reruns bit-identically
  timeout ${STEP_FLAGS_S:-420} python3 experiments/bench_step_flags.py --variants base,graphs,q-base,q-graphs \
    --timeout 130 --out "$out/step_flags.json" 2>&1 | quiet | tail -7
}
step_flags_humanoid() {  # at 118 s (H200, 2026-12-16) the graphs variant was cut; XLA's defaults took 105 s
  timeout ${STEP_FLAGS_HUMANOID_S:-500} python3 experiments/bench_step_flags.py --env humanoid --variants graphs,base \
    --timeout 240 --out "$out/step_flags_humanoid.json" 2>&1 | quiet | tail -4
}
brax_flags() {  # brax's trainer under the graph settings, as XLA flags (ours gets them either way):
  # does it gain as much? At 215 s (H100, 2026-12-16) the limit cut brax before its first epoch.
  XLA_FLAGS="--xla_gpu_command_buffer_scheduling_mode=CONCURRENT --xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL --xla_gpu_command_buffer_unroll_loops=true" \
    timeout ${BRAX_FLAGS_S:-570} python3 experiments/bench_sac.py brax --steps 300000 --evals 3 \
    --out "$out/brax_flags.json" > "$out/brax_flags.log" 2>&1; quiet < "$out/brax_flags.log" | tail -12
}
trace() {  # kernel time by kind under the graphs (H200, 2026-12-16: ~130 s with its compiles)
  timeout ${TRACE_S:-240} python3 experiments/trace_step.py --variant graphs --steps 8 --out "$out/trace" \
    > "$out/trace.log" 2>&1; quiet < "$out/trace.log" | tail -40
}
fixed_solver() {  # MJX's solver without its loops: does the env step lose its copies? (the saved H200
  # HLO puts 6 copies in each line-search trip, 384 of ~490 per env step; hlo_kernels.py). "unrolled"
  # inlines the Newton trips and line searches, "fixed" only makes the Newton loop's length known.
  # Its compile time is unmeasured (the solver inlined 16 times per substep): 180 s per variant.
  # (The inlined Cholesky fails under the graphs, H100 2026-12-17; BENCHMARKS.md.)
  timeout ${FIXED_SOLVER_S:-560} python3 experiments/bench_step_flags.py \
    --variants ${SOLVER_VARIANTS:-graphs,graphs-fixed-solver,graphs-unrolled-solver} \
    --timeout 180 --out "$out/step_flags_fixed_solver.json" 2>&1 | quiet | tail -6
}
solver_brax() {  # then, if a solver option won: ours with it against brax's trainer, same command, a call of
  # its own (as brax: 1M steps of both took 305 s on an H200). SOLVER_OPTIONS (JSON) picks it (default unrolled);
  # brax's env keeps MJX's loops.
  local options='{"solver_loop": "unrolled"}'; [ -n "${SOLVER_OPTIONS:-}" ] && options=$SOLVER_OPTIONS
  timeout ${SOLVER_BRAX_S:-560} python3 experiments/bench_sac.py brax --steps ${STEPS:-1000000} --evals 10 \
    --env-options "$options" --out "$out/brax_solver.json" 2>&1 | quiet | tail -26
}
overlap() { overlap_brax; overlap_step; }  # ~640 s in all: more than one call allows at 1M steps
overlap_brax() {  # overlap_env_step against brax's trainer in one command (the ratio and the returns).
  # Its JSON is saved at each brax eval, so a cut keeps a ratio. On an H200 (2026-12-17) ours took
  # ~177 s for 1M steps with init, compile and evals, and 365 s cut brax at 405k: allow ~440 s.
  timeout ${OVERLAP_BRAX_S:-450} python3 experiments/bench_sac.py brax --steps ${STEPS:-1000000} --evals 10 \
    --overrides "${OVERRIDES:-{\"overlap_env_step\": true\}}" --env-options "${ENV_OPTIONS:-{\}}" \
    --out "$out/${BRAX_JSON:-brax_overlap}.json" 2>&1 | quiet | tail -26
}
all_brax() {  # bench_step_flags.py's graphs-all settings against brax's trainer at 1M steps (H100,
  # 2026-12-17: 494 s in all; ours took 164 s of it in init, prefill, compile and training, evals aside).
  OVERRIDES=${OVERRIDES:-'{"overlap_env_step": true, "merged_twin_critics": true}'} \
  ENV_OPTIONS=${ENV_OPTIONS:-'{"substeps": "unrolled"}'} \
  OVERLAP_BRAX_S=${ALL_BRAX_S:-570} BRAX_JSON=${BRAX_JSON:-brax_all} overlap_brax
}
pair_brax() {  # the product's defaults, then all_brax's options, then brax's trainer, in one command:
  # the options' gain and both ratios on one card. At 1M steps that is more than a call (H100,
  # 2026-12-17: ours 164 s before evals, brax 252 s), hence 400k steps (4 evals) by default.
  timeout ${PAIR_BRAX_S:-570} python3 experiments/bench_sac.py brax --baseline --steps ${STEPS:-400000} --evals 4 \
    --overrides "${OVERRIDES:-{\"overlap_env_step\": true, \"merged_twin_critics\": true\}}" \
    --env-options "${ENV_OPTIONS:-{\"substeps\": \"unrolled\"\}}" --out "$out/brax_pair.json" 2>&1 | quiet | tail -30
}
candidates() {  # the step options beside the product's step on one machine, timing only (--no-bits;
  # H100, 2026-12-17: 59 to 98 s a variant), then together (the solver inlined in full is
  # fixed_solver's). A winner then goes to overlap_brax (OVERRIDES, ENV_OPTIONS).
  # Each variant's log and chunk HLO come back as one archive ($OUT returns at most 8 files).
  local logs; logs=$(mktemp -d)
  timeout ${CANDIDATES_S:-560} python3 experiments/bench_step_flags.py --no-bits --timeout 150 --out "$out/step_flags_candidates.json" \
    --variants ${CANDIDATE_VARIANTS:-graphs,graphs-overlap,graphs-merged-critics,graphs-unrolled-substeps,graphs-all} \
    --save-hlo --log-dir "$logs" 2>&1 | quiet | tail -7
  tar czf "$out/step_flags_candidates_logs.tgz" -C "$logs" .
}
inline_graphs() {  # the inline Cholesky with the Newton loop of fixed length or gone (the env step then
  # records whole, and --env-loops auto hides the lengths of the loops over env steps), beside the
  # three options without it and the fixed Newton loop alone; timing only; logs and HLO as candidates'.
  # Most wanted first: at 59 to 98 s a variant (H100, 2026-12-17) the last may be cut.
  local logs; logs=$(mktemp -d)
  timeout ${INLINE_GRAPHS_S:-575} python3 experiments/bench_step_flags.py --no-bits --timeout ${VARIANT_S:-150} \
    --out "$out/step_flags_inline.json" --save-hlo --log-dir "$logs" \
    --variants ${INLINE_VARIANTS:-graphs,graphs-fixed-inline,graphs-all-fixed-inline,graphs-all,graphs-fixed-solver,graphs-loopfree-inline} \
    2>&1 | quiet | tail -9
  tar czf "$out/step_flags_inline_logs.tgz" -C "$logs" .
}
# The env step recorded whole (inline_graphs' graphs-all-fixed-inline), for inline_brax and inline_pair.
inline_env_options=${INLINE_ENV_OPTIONS:-'{"solver_loop": "fixed", "cholesky": "inline", "substeps": "unrolled"}'}
inline_brax() {  # all_brax with the env step recorded whole (inline_graphs' graphs-all-fixed-inline) at
  # 1M steps. On an H200 (2026-12-17), before --env-loops, 600k steps of it printed nothing in 480 s.
  ENV_OPTIONS=$inline_env_options \
  BRAX_JSON=brax_inline all_brax
}
inline_pair() {  # pair_brax with the env step recorded whole: the product's defaults, the options with
  # inline_brax's env options, and brax's trainer at 400k steps in one command (estimated, not run:
  # about 450 s on an H100 from the 2026-12-17 timings), for a machine that comes late in a session.
  ENV_OPTIONS=$inline_env_options \
  pair_brax
}
overlap_step() {  # on a cold H200 (2026-12-17) a variant took 44 s to init and prefill and 25 s to compile,
  # so 92 s per variant cut it before its timed chunks.
  timeout ${OVERLAP_STEP_S:-275} python3 experiments/bench_step_flags.py --variants graphs-overlap,graphs \
    --timeout 130 --out "$out/step_flags_overlap.json" 2>&1 | quiet | tail -6
}
sweep() {  # aggregate throughput of an 8-seed quantum sweep against 8 sequential runs
  # 90 s and 170 s both cut it before the first side (init + compile + 3 segments) ended; each
  # side now prints when done.
  timeout ${SWEEP_S:-300} python3 experiments/bench_sweep.py --quantum --seeds 8 --chunks 2 --reps 2 \
    --out "$out/sweep_quantum.json" 2>&1 | quiet | tail -8
}

# The parity parts' test files import PennyLane and skip as whole modules without it ("found no
# collectors" for each test id), and the PennyLane bench rows go missing: on 2026-12-15 a call
# installed ../shared/device/wheels.sh's wheels alone (no termcolor) and lost both. Stop first.
needs_pennylane=" parity heis heis_quick heis_pl pl_ratio circuit_a "
parts="${*:-parity circuit_a circuit_ip profile brax quantum circuit_bc paper sweep}"
for p in $parts; do
  if [[ $needs_pennylane == *" $p "* ]] && ! python3 -c "import pennylane" 2>/dev/null; then
    echo "part $p needs pennylane, which does not import here: install the wheels of experiments/gpu_wheels.sh" >&2
    exit 2
  fi
done

nvidia-smi --query-gpu=name --format=csv,noheader
for p in $parts; do echo "== $p ($(date +%T))"; $p; done
