"""Orbax checkpoints of the full training state (params, optimisers, replay, RNG, counters)."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from qdrl_jax.networks import upgrade_circuit_params
from qdrl_jax.sac import evaluated_actor_params


def _placeholders(tree):
    """Zero-size leaves (e.g. MJX's `act` for models without activation states), which orbax
    refuses to save, become one-element placeholders; restore() gives back the real shapes."""
    return jax.tree_util.tree_map(lambda x: np.zeros((1,), x.dtype) if np.prod(x.shape) == 0 else x, tree)


class CheckpointError(OSError):
    """A checkpoint could not be written (a full disk, say); the one before it stays valid."""


def error_reason(err: BaseException, width: int = 200) -> str:
    """An exception as one short line: its type and the start of its message's first line."""
    text = str(err).strip().splitlines()[0][:width] if str(err).strip() else ""
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def fields_manager(directory: str):
    """A manager that reads checkpoints field by field: the PyTree handler (what StandardSave
    writes through) is named, so that their metadata loads."""
    return ocp.CheckpointManager(directory, item_handlers=ocp.PyTreeCheckpointHandler())


def read_fields(manager, step: int, item):
    """The fields of checkpoint `step` that `item` names (ShapeDtypeStructs with shardings);
    the rest is not read."""
    return manager.restore(step, args=ocp.args.PyTreeRestore(
        item=item, restore_args=ocp.checkpoint_utils.construct_restore_args(item), partial_restore=True))


class Checkpointer:
    """The newest `max_to_keep` checkpoints of a run, each written to a temporary directory that
    orbax renames only once complete, so a failed or killed write leaves the previous ones valid."""

    def __init__(self, directory: str, max_to_keep: int = 3):
        self.directory = os.path.abspath(directory)
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
        self._manager = ocp.CheckpointManager(self.directory, options=options)
        self._pending: int | None = None

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._manager.all_steps())

    def save(self, step: int, state) -> None:
        # Orbax copies device arrays to host before returning, then writes in the background;
        # a failed write surfaces at the next save or wait.
        self.wait()  # the write before this one failed: report that one
        try:
            self._manager.save(step, args=ocp.args.StandardSave(_placeholders(state)))
        except Exception as err:  # noqa: BLE001 - orbax wraps the OSError in its own types
            raise self._failed(step, err) from None
        self._pending = step
        if os.environ.get("QDRL_FAULT_KILL_IN_SAVE") == str(step):
            # Fault injection for the crash-safety tests: die while the write is in flight.
            os.kill(os.getpid(), signal.SIGKILL)

    def _failed(self, step, err) -> CheckpointError:
        """Called with no write in flight: save() and wait() both wait for orbax first."""
        done = [s for s in self.all_steps() if s != step]
        kept = f"checkpoint {max(done)} is the last complete one" if done else "no checkpoint is complete"
        return CheckpointError(f"could not write checkpoint {step} in {self.directory} ({error_reason(err)}); "
                               f"training stopped; {kept}")

    def move_aside(self, step: int) -> str:
        """Rename checkpoint `step` to <step>.damaged (never deleted), out of orbax's sight."""
        path = os.path.join(self.directory, str(step))
        target = path + ".damaged"
        suffix = 1
        while os.path.exists(target):
            target, suffix = f"{path}.damaged.{suffix}", suffix + 1
        os.rename(path, target)
        self._manager.reload()
        return target

    def restore(self, step: int, like):
        """Restore into the structure of `like` (arrays or ShapeDtypeStructs)."""
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, _placeholders(like))
        _quiet_abandoned_reads(self.directory)
        try:
            stored = self._manager.restore(step, args=ocp.args.StandardRestore(abstract))
        except Exception:  # noqa: BLE001 - orbax's types
            # A checkpoint written before a field that is None here existed (the state of an option
            # that is off, as SACState.ema_actor_params) lacks that field: read the fields it has.
            if not any(x is None for x in jax.tree_util.tree_leaves(like, is_leaf=lambda x: x is None)):
                raise
            stored = self._read_present(step, abstract)
        return jax.tree_util.tree_map(
            lambda x, target: jnp.zeros(target.shape, target.dtype) if np.prod(target.shape) == 0 else x, stored, like)

    def _read_present(self, step: int, abstract):
        device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        abstract = jax.tree_util.tree_map(
            lambda x: x if x.sharding is not None else jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device),
            abstract)
        manager = fields_manager(self.directory)
        try:
            return read_fields(manager, step, abstract)
        finally:
            manager.close()

    def wait(self) -> None:
        try:
            self._manager.wait_until_finished()
        except Exception as err:  # noqa: BLE001
            pending, self._pending = self._pending, None
            raise self._failed(pending, err) from None

    def close(self, raise_errors: bool = True) -> None:
        """Finish the writes in flight and stop orbax's threads; with raise_errors=False (on a
        path that is already failing) a write error is dropped rather than raised."""
        try:
            self.wait()
        except CheckpointError:
            if raise_errors:
                raise
        finally:
            self._manager.close()


_RESTORED: set[str] = set()  # checkpoint directories read from, in this process


def _quiet_abandoned_reads(directory: str) -> None:
    """A failed restore leaves orbax's other reads of that checkpoint running on tensorstore's
    threads. When they end, their callbacks find orbax's event loop closed (an unraisable
    RuntimeError each) and their tasks' errors go unretrieved (logged by asyncio when collected).
    Both only repeat, on stderr, that the checkpoint is damaged, which the caller reports. They
    can fire before the failure reaches restore()'s caller, so the hook and the filter go in before
    the first read, for the rest of the process: the hook drops every "Event loop is closed"
    RuntimeError (in this program only orbax's event loop closes under running reads), the filter
    only unretrieved task errors that name a directory read from; everything else passes on."""
    if not _RESTORED:
        previous = sys.unraisablehook

        def hook(unraisable):
            closed = isinstance(unraisable.exc_value, RuntimeError) and str(unraisable.exc_value) == "Event loop is closed"
            if not closed:
                previous(unraisable)

        def keep(record: logging.LogRecord) -> bool:
            message = record.getMessage()
            return not (message.startswith("Task exception was never retrieved") and any(p in message for p in _RESTORED))

        sys.unraisablehook = hook
        logging.getLogger("asyncio").addFilter(keep)
    _RESTORED.add(directory)


POLICY_FILE = "policy.msgpack"  # the latest policy, written with each checkpoint
BEST_POLICY_FILE = "policy_best.msgpack"  # the best-evaluated one so far, with its eval return
POLICY_FILES = {"latest": POLICY_FILE, "best": BEST_POLICY_FILE}


def policy_of(sac_state) -> dict:
    """The policy alone, on the host: the evaluated actor's params and observation statistics."""
    return jax.device_get({"actor_params": evaluated_actor_params(sac_state), "obs_stats": sac_state.obs_stats})


def save_policy(run_dir: str, policy, env_steps: int, chunk: int, which: str = "latest",
                eval_return: float = float("nan")) -> str:
    """`policy` (a SACState, or policy_of's dict) alone -- kB where a checkpoint with its replay
    buffer is GB -- beside the run's logs, so that a run trained on one machine can be rendered
    or evaluated on another; `which` names the file (POLICY_FILES). Written to a temporary name
    and renamed, so a reader never sees half a file."""
    import flax.serialization

    policy = policy if isinstance(policy, dict) else policy_of(policy)
    blob = flax.serialization.to_bytes({"policy": policy, "env_steps": np.int32(env_steps), "chunk": np.int32(chunk),
                                        "eval_return": np.float32(eval_return)})
    name = POLICY_FILES[which]
    path = os.path.join(run_dir, name)
    try:
        _write_bytes(path + ".tmp", blob)
        os.replace(path + ".tmp", path)
    except OSError as err:
        with contextlib.suppress(OSError):
            os.remove(path + ".tmp")
        raise CheckpointError(f"could not write {path} ({err.strerror or err}); training stopped; the previous "
                              f"{name} is unchanged") from None
    return path


def _write_bytes(path: str, blob: bytes) -> None:
    with open(path, "wb") as f:
        f.write(blob)


def _actor_fits(manager, step: int, sac_like) -> bool:
    """Whether checkpoint `step` holds an actor of sac_like's layout (paths and shapes), read from
    its metadata: a restore that fails leaves orbax's reads behind, which complain at exit."""
    meta = manager.item_metadata(step)
    meta = getattr(meta, "tree", meta)
    try:
        stored = meta["sac"]["actor_params"]
    except (KeyError, TypeError):
        return False
    layout = lambda tree: sorted((jax.tree_util.keystr(p), tuple(x.shape))  # noqa: E731
                                 for p, x in jax.tree_util.tree_leaves_with_path(tree))
    return layout(stored) == layout(sac_like.actor_params)


def policy_info(run_dir: str, which: str = "latest") -> dict | None:
    """{"env_steps", "chunk", "eval_return"} of a policy file, None where there is none. Files
    written before eval_return was stored give NaN."""
    path = os.path.join(run_dir, POLICY_FILES[which])
    return _file_info(read_policy_file(path)) if os.path.exists(path) else None


def _file_info(stored: dict) -> dict:
    return {"env_steps": int(stored["env_steps"]), "chunk": int(stored["chunk"]),
            "eval_return": float(stored.get("eval_return", np.nan))}


def read_policy_file(path: str) -> dict:
    """A policy file's contents as stored: {"policy": {"actor_params", "obs_stats"}, "env_steps",
    "chunk", "eval_return"}, numpy leaves, the actor's layout as it was saved."""
    import flax.serialization

    with open(path, "rb") as f:
        data = f.read()
    try:
        return flax.serialization.msgpack_restore(data)
    except Exception as err:  # noqa: BLE001 - msgpack's errors for a cut-off or foreign file
        raise ValueError(f"{path} is no policy file ({type(err).__name__}: {err})") from None


def load_policy(run_dir: str, sac_like, which: str = "latest") -> tuple:
    """(SACState, policy_info's dict): `sac_like` (e.g. a fresh init) with save_policy's actor
    params (also as its averaged actor, where it keeps one) and observation statistics put in;
    its critics, optimisers and alpha are not in the file."""
    import flax.serialization

    stored = read_policy_file(os.path.join(run_dir, POLICY_FILES[which]))
    like = {"actor_params": sac_like.actor_params, "obs_stats": sac_like.obs_stats}
    stored["policy"]["actor_params"] = upgrade_circuit_params(stored["policy"]["actor_params"])
    policy = flax.serialization.from_state_dict(like, stored["policy"])
    info = _file_info(stored)
    if sac_like.ema_actor_params is not None:  # the file's actor is the one evaluation runs
        policy["ema_actor_params"] = policy["actor_params"]
    return sac_like.replace(**policy), info


def missing_policy(run_dir: str, which: str = "best") -> str | None:
    """Why restore_sac(run_dir, ..., which) would find no policy to restore, or None where it finds
    one: by its files and its checkpoints' steps, nothing restored (a sweep's members checked all
    before the first is evaluated, say)."""
    files = (POLICY_FILE, BEST_POLICY_FILE) if which == "best" else (POLICY_FILE,)
    if any(os.path.exists(os.path.join(run_dir, f)) for f in files):
        return None
    directory = os.path.abspath(os.path.join(run_dir, "checkpoints"))
    if os.path.isdir(directory):
        manager = fields_manager(directory)
        try:
            if manager.latest_step() is not None:
                return None
        finally:
            manager.close()
    return _no_policy(run_dir)


def _no_policy(run_dir: str) -> str:
    return f"{run_dir}: no checkpoint under checkpoints/ and no {POLICY_FILE}"


def restore_sac(run_dir: str, sac_like, which: str = "best", log=None) -> tuple:
    """(SACState, {"policy", "chunk", "env_steps", "eval_return"}) for evaluating or rendering a
    run. "best": its policy_best.msgpack, the best-evaluated policy. "latest": its latest
    checkpoint (a partial restore of the TrainState's `sac` and `env_steps` fields, skipping the
    replay buffer and the env states), else its policy.msgpack (e.g. a run copied without its
    checkpoints from the machine that trained it). A run with no best file yet (no evaluation
    written) gives its latest, saying so through `log`. `sac_like` may be abstract (jax.eval_shape).
    The state's actor_params are the evaluated actor (the average, under --actor-ema): a state to
    evaluate, not to train on."""
    if which not in POLICY_FILES:
        raise ValueError(f"policy {which!r}: choose best or latest")
    if which == "latest":
        return _restore_latest(run_dir, sac_like, log)
    if os.path.exists(os.path.join(run_dir, BEST_POLICY_FILE)):
        sac_state, info = load_policy(run_dir, _zeros(sac_like), "best")
        return sac_state, {"policy": "best", **info}
    restored = _restore_latest(run_dir, sac_like, log)  # a run with neither refused by its error alone
    if log is not None:
        log(f"{run_dir} has no {BEST_POLICY_FILE}: using its latest policy")
    return restored


def _zeros(sac_like):
    return jax.tree_util.tree_map(lambda x: np.zeros(x.shape, x.dtype), sac_like)


def _restore_latest(run_dir: str, sac_like, log) -> tuple:
    """restore_sac's "latest": the newest checkpoint's policy, else policy.msgpack."""
    directory = os.path.abspath(os.path.join(run_dir, "checkpoints"))
    manager = fields_manager(directory) if os.path.isdir(directory) else None
    step = manager.latest_step() if manager else None
    stale = step is not None and not _actor_fits(manager, step, sac_like)
    if step is None or stale:
        if manager:
            manager.close()
        if os.path.exists(os.path.join(run_dir, POLICY_FILE)):
            if stale and log is not None:  # e.g. a quantum actor saved before the final RZ angles went
                log(f"{run_dir}: checkpoint {step} holds an actor of another layout; using its {POLICY_FILE}")
            sac_state, info = load_policy(run_dir, _zeros(sac_like), "latest")
            return sac_state, {"policy": "latest", **info}
        if stale:
            raise ValueError(f"{run_dir}: checkpoint {step} holds an actor of another layout than this version's, "
                             f"and there is no {POLICY_FILE}")
        raise FileNotFoundError(_no_policy(run_dir))
    # An explicit device: the saved sharding names the training machine's (e.g. a GPU's).
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    abstract = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device),
                                      {"sac": sac_like, "env_steps": jax.ShapeDtypeStruct((), jnp.int32)})
    _quiet_abandoned_reads(directory)
    try:
        restored = read_fields(manager, step, abstract)
    finally:
        manager.close()
    info = policy_info(run_dir, "latest")
    evaluated = info is not None and info["chunk"] == step
    sac_state = restored["sac"]  # its actor, as in the policy files: the one evaluation runs
    sac_state = sac_state.replace(actor_params=evaluated_actor_params(sac_state))
    return sac_state, {"policy": "latest", "chunk": step, "env_steps": int(restored["env_steps"]),
                             "eval_return": info["eval_return"] if evaluated else float("nan")}
