"""A trained run read back from its directory: its Config, and its policy restored into the SAC it
trained.

The commands that use a trained policy (render, export, experiments/eval_gymnasium.py and
hardware_eval.py) read it here, so that they build the env and networks as training did and
restore through one path. Each reads the config first (load_config, which every command that
takes a run directory uses, so that all refuse a missing or corrupt one alike; circuit_diagram
and qpu_cost.py read only that) and checks it before anything is built or restored, then passes
it to load_run, changed where it evaluates the policy otherwise than training did (render's
episode length).
"""

from __future__ import annotations

import json
import os
from typing import Any, NamedTuple

from qdrl_jax.config import Config
from qdrl_jax.flags import UsageError


class TrainedRun(NamedTuple):
    config: Config  # as given to load_run
    env: Any  # train.make_env's
    sac: Any  # sac.SAC of the config's networks
    state: Any  # sac.SACState holding the restored policy
    info: dict  # checkpoint.restore_sac's: policy, chunk, env_steps, eval_return


def holds_sweep(path: str) -> bool:
    """Whether `path` is a sweep's directory (qdrl-sweep's sweep.json or members/)."""
    return any(os.path.exists(os.path.join(path, p)) for p in ("sweep.json", "members"))


def load_config(run_dir: str) -> Config:
    """The Config of the run in `run_dir` (its config.json); UsageError, for the command to refuse
    in one line, where there is none or it is not a qdrl-jax config."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.isfile(path):
        if holds_sweep(run_dir):  # each member is a run
            raise UsageError(f"{run_dir} holds a sweep, not a run; pass one of its members, "
                             f"{os.path.join(run_dir, 'members')}/<name>")
        raise UsageError(f"{run_dir} holds no run (no config.json)")
    try:
        with open(path) as f:
            data = json.load(f)
        if not isinstance(data, dict) or "env" not in data:
            raise ValueError("it holds no env")
        return Config.from_dict(data)
    except (OSError, ValueError, TypeError) as err:
        raise UsageError(f"{path} is not a qdrl-jax config ({err})") from None


def load_run(run_dir: str, config: Config, which: str = "best", log=None) -> TrainedRun:
    """The run's `which` policy (checkpoint.restore_sac's: best or latest, saying through `log`
    where it falls back), in the env and SAC that `config` builds. `config` is the run's
    (load_config), changed only in fields that leave its networks' shapes as they were."""
    # Imported here: load_config's callers need neither the envs nor orbax.
    import jax

    from qdrl_jax.checkpoint import restore_sac
    from qdrl_jax.sac import make_sac
    from qdrl_jax.train import make_env

    env = make_env(config)
    sac = make_sac(config, env.observation_size, env.action_size)
    state, info = restore_sac(run_dir, jax.eval_shape(sac.init, jax.random.PRNGKey(config.seed)), which, log)
    return TrainedRun(config, env, sac, state, info)
