"""Does XLA run an evaluation beside training chunks in one program? A measurement, not a product
script: `python benchmarks/bench_eval_beside.py '{}' 12` times 12 of the CLI's chunks, the CLI's
evaluation, and both in one program compiled as the chunks are (the evaluation reads the state the
chunks start from, so the two are independent and concurrent CUDA graphs may overlap them). Prints
each program's compile seconds, then one JSON line; `saved_s` is what running them together saves.
Arguments: a JSON dict of Config overrides on walker2d's defaults, and the number of chunks."""
import json, sys, time
import jax, jax.numpy as jnp, numpy as np
from qdrl_jax import cuda_graphs
from qdrl_jax.compile_cache import compile_all
from qdrl_jax.config import Config
from qdrl_jax.precision import use_training_precision
from qdrl_jax.runlog import Phases
from qdrl_jax.train import make_train, with_env_defaults

use_training_precision()
overrides = json.loads(sys.argv[1]) if len(sys.argv) > 1 else {}
n = int(sys.argv[2]) if len(sys.argv) > 2 else 12
config = with_env_defaults(Config(), {"env": "walker2d", **overrides})
t = make_train(config)
opts = cuda_graphs.compiler_options()
key = jax.random.PRNGKey(0)
state = jax.eval_shape(t.init, key)
def chunks(s):
    return t.env_loop(lambda s, _: (t.chunk(s)[0], None), s, n)[0]
def both(s, k):
    return chunks(s), t.evaluate(s, k)
progs = {"init": jax.jit(t.init, compiler_options=opts).lower(key), "chunks": jax.jit(chunks, compiler_options=opts).lower(state),
         "evaluation": jax.jit(t.evaluate_policy, compiler_options=t.evaluation_options).lower(state.sac, key),
         "both": jax.jit(both, compiler_options=opts).lower(state, key)}
ph = Phases()
c = compile_all(progs, ph)
print({k: round(v, 1) for k, v in ph.seconds.items()}, flush=True)
state = c["init"](key)
def timed(f, *a):
    jax.block_until_ready(f(*a)); t0 = time.perf_counter(); jax.block_until_ready(f(*a)); return time.perf_counter() - t0
r = {"chunks_s": timed(c["chunks"], state), "evaluation_s": timed(c["evaluation"], state.sac, key),
     "both_s": timed(c["both"], state, key), "n_chunks": n, "device": jax.devices()[0].device_kind}
r["saved_s"] = r["chunks_s"] + r["evaluation_s"] - r["both_s"]
print(json.dumps(r), flush=True)
