"""What a run writes between chunks: metrics.jsonl, episodes.csv, TensorBoard, and a progress line."""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import shutil
import sys
import time

import numpy as np

EPISODE_FIELDS = ("episode", "env_steps", "return", "length", "forward_velocity")


def _clean(value):
    value = float(value) if isinstance(value, (np.floating, np.integer)) else value
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no NaN/inf; "no episode finished in this chunk" reads as null
    return value


def json_safe(obj):
    """obj for json.dump: numpy scalars as Python numbers, NaN and inf as null, through dicts and lists."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def read_jsonl(path: str) -> list[dict]:
    """A JSONL log's rows; a last line that a kill cut off (no newline after it) is left out."""
    if not os.path.exists(path):
        return []
    with open(path) as f:
        lines = f.read().split("\n")
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break
            raise ValueError(f"{path}: line {i + 1} is not JSON") from None
    return rows


class RunLog:
    def __init__(self, run_dir: str, keep_chunks: int | None = None, keep_episodes: int | None = None):
        """Open the run's logs; on resume keep only rows up to the restored checkpoint (TensorBoard's
        event files, which only append, are written anew from the rows kept)."""
        self.metrics_path = os.path.join(run_dir, "metrics.jsonl")
        self.episodes_path = os.path.join(run_dir, "episodes.csv")
        rows = []
        if keep_chunks is not None:
            rows = [r for r in read_jsonl(self.metrics_path) if r["chunk"] <= keep_chunks]
            rewrite(self.metrics_path, "".join(json.dumps(r) + "\n" for r in rows))
            episodes = _read_episodes(self.episodes_path)[:keep_episodes]
            rewrite(self.episodes_path, _episodes_text(episodes))
        new_episode_file = not os.path.exists(self.episodes_path)
        self._metrics = open(self.metrics_path, "a")
        self._episodes = open(self.episodes_path, "a", newline="")
        self._episode_writer = csv.writer(self._episodes, lineterminator="\n")  # as _episodes_text writes
        if new_episode_file:
            self._episode_writer.writerow(EPISODE_FIELDS)
        try:
            from tensorboardX import SummaryWriter
        except ImportError:  # TensorBoard logging is optional; the JSONL log is the record
            self._tb = None
            return
        tb_dir = os.path.join(run_dir, "tb")
        if keep_chunks is not None:
            shutil.rmtree(tb_dir, ignore_errors=True)
        self._tb = SummaryWriter(tb_dir)
        for row in rows:
            self._tb_row(row)

    def _tb_row(self, row: dict) -> None:
        for key, value in row.items():
            if isinstance(value, (int, float)) and key != "env_steps":
                self._tb.add_scalar(key, value, row["env_steps"])

    def write(self, row: dict, episodes: list[tuple]) -> None:
        row = {k: _clean(v) for k, v in row.items()}
        self._metrics.write(json.dumps(row) + "\n")
        self._metrics.flush()
        self._episode_writer.writerows(episodes)
        self._episodes.flush()
        if self._tb is not None:
            self._tb_row(row)
            self._tb.flush()

    def close(self) -> None:
        self._metrics.close()
        self._episodes.close()
        if self._tb is not None:
            self._tb.close()


def read_episode_lines(path: str) -> list[str]:
    """episodes.csv's lines, its header first (none where there is no file). Every row is written
    with its newline, so a last line without one is a row a kill cut short: it is left out, as
    read_jsonl leaves out a cut-off last line."""
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        text = f.read()
    lines = text.splitlines()
    return lines[:-1] if text and not text.endswith("\n") else lines


def _read_episodes(path: str) -> list[list[str]]:
    return list(csv.reader(read_episode_lines(path)))[1:]


def _episodes_text(rows) -> str:
    lines = [",".join(EPISODE_FIELDS)] + [",".join(r) for r in rows]
    return "\n".join(lines) + "\n"


def rewrite(path: str, text: str) -> None:
    """Replace the file at `path` with `text` whole: a kill or a full disk leaves the old file."""
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def completed_episodes(episodes: dict, env_steps_before: int, first_index: int) -> list[tuple]:
    """Rows of episodes.csv for one chunk's [steps, envs] arrays of completed-episode values."""
    done = np.asarray(episodes["done"]) > 0
    num_envs = done.shape[1]
    steps, envs = np.nonzero(done)
    rows = []
    for i, (k, e) in enumerate(zip(steps, envs)):
        rows.append((
            first_index + i, env_steps_before + (int(k) + 1) * num_envs,
            float(episodes["return"][k, e]), int(episodes["length"][k, e]),
            float(episodes["forward_velocity"][k, e]),
        ))
    return rows


class Phases:
    """`with phases("compiling chunk"):` prints the phase's line when it starts and its seconds
    when it ends (to `stream`; None: silent), and keeps them for timings.json."""

    def __init__(self, stream=None):
        self.stream = stream
        self.seconds: dict[str, float] = {}

    @contextlib.contextmanager
    def time(self, name: str):
        """A phase timed for timings.json alone (a part of a printed one, say); a name timed again
        adds up (the checkpoints of a run)."""
        t0 = time.perf_counter()
        yield
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0

    @contextlib.contextmanager
    def __call__(self, name: str):
        if self.stream is not None:
            self.stream.write(f"{name} ...")
            self.stream.flush()
        t0 = time.perf_counter()
        try:
            yield
        except BaseException:
            if self.stream is not None:
                self.stream.write(" stopped\n")
            raise
        self.seconds[name] = time.perf_counter() - t0
        if self.stream is not None:
            self.stream.write(f" {self.seconds[name]:.1f} s\n")
            self.stream.flush()

    def write_json(self, path: str, **extra) -> None:
        """The phases' seconds (their names' first word and a detail dropped: compiling_chunk_s)."""
        times = {"_".join(name.split(" (")[0].split()) + "_s": s for name, s in self.seconds.items()}
        with open(path, "w") as f:
            json.dump({**times, **extra}, f, indent=2)


class Progress:
    """One progress line on stderr: steps, SPS, average return, ETA (a new line per update if not a tty)."""

    def __init__(self, total_steps: int, stream=sys.stderr):
        self.total = total_steps
        self.stream = stream
        self.tty = stream.isatty()
        self.last_line = -float("inf")

    def update(self, env_steps: int, sps: float, avg_return, extra: str = "", pending_s: float = 0.0) -> None:
        """`pending_s`: the time still to come beside the steps (the evaluations left)."""
        frac = min(env_steps / max(self.total, 1), 1.0)
        width = 24
        bar = "#" * int(frac * width) + "." * (width - int(frac * width))
        eta = (self.total - env_steps) / sps + pending_s if sps > 0 else float("inf")
        ret = "   n/a" if avg_return is None or not math.isfinite(avg_return) else f"{avg_return:8.1f}"
        line = (f"[{bar}] {100 * frac:5.1f}% {env_steps:>10,d}/{self.total:,d} steps | "
                f"{sps:9,.0f} sps | avg return {ret} | ETA {_duration(eta)}{extra}")
        now = time.perf_counter()
        if self.tty:
            self.stream.write("\r" + line)
        elif now - self.last_line >= 10.0 or env_steps >= self.total:  # logs get a line per 10 s
            self.stream.write(line + "\n")
        else:
            return
        self.last_line = now
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    seconds = int(seconds)
    hours, rem = divmod(seconds, 3600)
    return f"{hours}:{rem // 60:02d}:{rem % 60:02d}" if hours else f"{rem // 60:02d}:{rem % 60:02d}"
