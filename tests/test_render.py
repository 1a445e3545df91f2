"""Policy videos: an untrained walker renders headless to decodable MP4/GIF of the right shape."""

from __future__ import annotations

import json
import os
import shlex
from pathlib import Path

import jax
import numpy as np
import pytest

from qdrl_jax import render
from qdrl_jax.checkpoint import POLICY_FILE, Checkpointer, save_policy
from qdrl_jax.config import Config
from qdrl_jax.sac import make_sac
from qdrl_jax.train import make_env, with_env_defaults

TINY = {"env": "walker2d", "num_envs": 2, "batch_size": 8, "updates_per_step": 1, "learning_starts": 8,
        "buffer_size": 64, "steps_per_chunk": 2, "total_steps": 8, "hidden": (8, 8), "eval_episodes": 1,
        "episode_length": 10, "mjx_step": True}  # MJX's own step: compiles faster


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    reason = render.gl_unavailable_reason()
    if reason:
        pytest.fail(f"no headless OpenGL: {reason}")  # .ci/run installs it
    out = tmp_path_factory.mktemp("run")
    config = with_env_defaults(Config(), {**TINY, "out": str(out)})
    (out / "config.json").write_text(config.to_json())
    # render reads only the TrainState fields `sac` and `env_steps`, so a checkpoint of just those
    # stands in for a training run's (building a TrainState means tracing the trainer's init: ~10 s).
    env = make_env(config)
    sac = make_sac(config, env.observation_size, env.action_size)
    sac_state = jax.jit(sac.init)(jax.random.PRNGKey(0))
    ckpt = Checkpointer(str(out / "checkpoints"))
    ckpt.save(1, {"sac": sac_state, "env_steps": np.int32(8)})
    ckpt.close()
    save_policy(str(out), sac_state, 8, 1)
    save_policy(str(out), sac_state, 8, 1, which="best", eval_return=1.5)
    return str(out)


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # ffmpeg's subprocess, exec'd at once
def test_render_writes_decodable_videos(run_dir):
    import imageio.v2 as imageio
    import imageio.v3 as iio

    paths = render.render_run(run_dir, episodes=2, max_steps=5, width=64, height=48, stride=1,
                              gif_downsample=2, log=lambda *_: None)
    summary = json.loads(Path(paths[-1]).read_text())
    lengths = [e["length"] for e in summary["episodes"]]
    assert len(lengths) == 2 and all(1 <= n <= 5 for n in lengths)
    frames = sum(n + 1 for n in lengths)  # stride 1: every state from the reset to the episode's end
    assert summary["frames"] == frames
    gif = iio.imread(next(p for p in paths if p.endswith(".gif")), index=None)
    assert gif.shape[:3] == (frames, 24, 32)
    command = shlex.split(summary["command"])  # what a report cites to redo this rendering
    assert command[:2] == ["qdrl-render", run_dir]
    assert dict(zip(command[2::2], command[3::2])) == {
        "--episodes": "2", "--out": os.path.join(run_dir, "videos", "best-1"), "--max-steps": "5",
        "--width": "64", "--height": "48", "--stride": "1", "--gif-downsample": "2", "--seed": "0",
        "--policy": "best"}
    assert (summary["policy"], summary["chunk"], summary["eval_return"]) == ("best", 1, 1.5)
    import imageio_ffmpeg  # noqa: F401  (a test dependency: without it the MP4 half would go unchecked)
    with imageio.get_reader(next(p for p in paths if p.endswith(".mp4"))) as reader:
        mp4 = np.stack([frame for frame in reader])  # not list(): its len() is inf
    assert mp4.shape == (frames, 48, 64, 3)
    assert mp4.std() > 10  # a scene, not a blank frame
    assert all(os.path.getsize(p) > 0 for p in paths)


def test_cli_rejects_a_directory_without_a_run(tmp_path, capsys):
    assert render.main([str(tmp_path)]) == 2
    assert "no config.json" in capsys.readouterr().err


@pytest.mark.parametrize("flag", ["--width", "--height", "--episodes", "--max-steps", "--stride", "--gif-downsample"])
def test_cli_refuses_sizes_below_one_before_rendering(flag, tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        render.main([str(tmp_path), flag, "0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and len(err) == 1 and f"argument {flag}: must be a positive integer" in err[0], err


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")
def test_render_from_the_policy_file_alone_matches_the_checkpoint(run_dir, tmp_path):
    """A run copied without its checkpoints (as from the GPU machine) renders the same episodes."""
    import shutil

    import imageio.v3 as iio

    bare = tmp_path / "bare"
    bare.mkdir()
    for name in ("config.json", POLICY_FILE):
        shutil.copy(os.path.join(run_dir, name), bare / name)
    kwargs = dict(episodes=1, max_steps=4, width=32, height=24, stride=1, gif_downsample=1)
    full = render.render_run(run_dir, out=str(tmp_path / "full.gif"), policy="latest", log=lambda *_: None, **kwargs)
    said = []  # the default, best, falls back to the latest policy where a run has no best file
    alone = render.render_run(str(bare), out=str(tmp_path / "alone.gif"), log=said.append, **kwargs)
    assert any("no policy_best.msgpack" in line for line in said), said
    record = lambda paths: json.loads(Path(paths[-1]).read_text())  # noqa: E731
    assert record(full)["episodes"] == record(alone)["episodes"] and record(alone)["policy"] == "latest"
    np.testing.assert_array_equal(iio.imread(full[0], index=None), iio.imread(alone[0], index=None))
    (bare / POLICY_FILE).unlink()
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        render.render_run(str(bare), log=lambda *_: None, **kwargs)


def test_a_frame_or_out_it_cannot_write_is_refused_before_the_rollout(run_dir, tmp_path, refusal, monkeypatch):
    """Refused before minutes of simulating, making no directory: a frame larger than the OpenGL
    allows (not blamed on a missing library), an --out over a file this tool did not write."""
    monkeypatch.setattr(render, "rollout", lambda *a, **k: pytest.fail("simulated before refusing"))
    out = str(tmp_path / "new" / "x")
    assert "larger than this OpenGL allows" in refusal(lambda: render.main([run_dir, "--width", "100000", "--out", out]))
    assert not (tmp_path / "new").exists()
    (tmp_path / "mine.json").write_text("{}")
    assert "mine.json exists and this tool did not write it" in refusal(
        lambda: render.main([run_dir, "--out", str(tmp_path / "mine.gif")]))
    assert "must lie in [0, 2^32)" in refusal(lambda: render.main([run_dir, "--seed", str(2**32)]))


def test_out_may_replace_an_earlier_renderings_files(run_dir, tmp_path, monkeypatch):
    """A rendering's own .json (as the committed studies' GIFs have, written by `python -m
    qdrl_jax.render` or qdrl-render) lets the same --out be rendered again."""
    class RolledOut(Exception):
        pass

    def rollout(*a, **k):
        raise RolledOut

    monkeypatch.setattr(render, "rollout", rollout)
    committed = Path(__file__).parent.parent / "experiments" / "results" / "walker2d-1m" / "classical.json"
    (tmp_path / "classical.json").write_text(committed.read_text())
    (tmp_path / "classical.gif").write_bytes(b"GIF89a")
    with pytest.raises(RolledOut):  # past the --out check
        render.main([run_dir, "--out", str(tmp_path / "classical.gif")])
