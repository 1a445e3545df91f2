"""The paper's table and figures, regenerated from run logs, with confidence intervals across seeds.

  python experiments/report.py experiments/results/walker2d            # a paper_walker2d.py results dir
  python experiments/report.py runs/walker2d-*-* --out reports/mine     # plain train run directories
  python experiments/report.py experiments/results/walker2d-design --baseline quantum   # a design study
  python experiments/report.py experiments/results/walker2d-1m --target-return 3000      # + time to eval >= 3,000

Every directory under the given paths that holds config.json and metrics.jsonl is a run (so sweep
members and `python -m qdrl_jax.train` runs both count). Runs are grouped by their config minus
seed and out. A group that is one sweep of its own (a study's raw/<method>/) is labelled by the
sweep's name; otherwise by actor kind plus whatever else differs between configs of that kind.
Each quantum group gets its own quantum-minus-classical table; with --baseline, each quantum
variant is read against that group and classical in one table instead, or, where no group is
classical, each group minus the baseline. Humanoid reports say which runs walk; --target-return R
adds how soon each seed's evaluation first reached R (wall_s and env steps). A hand-written
notes.md in the output directory is embedded as the report's reading. Writes into the output
directory (default: the first path): the figures as PNG, report.json and REPORT.md.

The paper's metrics are those of training episodes (stochastic policy, one run per method):
total episodes, average return, max return, steps per second, cumulative steps, running speed.
We report them per seed and as mean / IQM with 95% percentile-bootstrap intervals across seeds,
next to the deterministic evaluation on separate envs that training itself never sees.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import shlex
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from qdrl_jax import stats  # noqa: E402
from qdrl_jax.flags import Parser, UsageError, finite_float, positive_int, refuse  # noqa: E402
from qdrl_jax.runlog import json_safe, read_episode_lines, read_jsonl  # noqa: E402

FIGURES = {
    "return_per_episode.png": "Return per training episode",
    "average_return.png": "Average return over episodes (moving average)",
    "sps_vs_average_return.png": "Steps per second over average return",
    "cumulative_steps.png": "Cumulative env steps over episodes",
    "eval_return.png": "Deterministic evaluation return over env steps (separate envs)",
}
IGNORED_KEYS = ("seed", "out")
COLUMNS = (  # (key in run summary, header, format)
    ("episodes", "total episodes", "{:.0f}"),
    ("avg_return", "average return", "{:.1f}"),
    ("max_return", "max return", "{:.1f}"),
    ("final_eval_return", "final eval return", "{:.1f}"),
    ("best_eval_return", "best eval return", "{:.1f}"),
    ("last3_eval_return", "mean of the last 3 evals", "{:.1f}"),
    ("largest_eval_fall", "largest fall between consecutive evals", "{:.1f}"),
    ("sps", "steps/s", "{:,.0f}"),
    ("forward_velocity", "running speed (m/s)", "{:.2f}"),
    ("final_eval_forward_velocity", "final eval forward velocity (m/s)", "{:.2f}"),
)
DEFAULT = "quantum"  # the sweep name of the default circuit (listed first among quantum groups)
WALKING = 1.0  # m/s of eval forward velocity: "walks" in the Humanoid study (issue 46)


# ------------------------------------------------------------------ loading


def find_runs(paths) -> list[str]:
    found = []
    for path in paths:
        for root, dirs, files in os.walk(path):
            dirs[:] = sorted(d for d in dirs if d not in ("checkpoints", "tb"))
            if "config.json" in files and "metrics.jsonl" in files:
                found.append(root)
    return sorted(dict.fromkeys(os.path.abspath(p) for p in found))


def load_run(run_dir: str) -> dict:
    """A run's logs, or UsageError naming the file that is damaged."""
    path = os.path.join(run_dir, "config.json")
    config = _read_json(path)
    if not isinstance(config, dict):
        raise UsageError(f"{path} is not a qdrl-jax config (not a JSON object)")
    try:
        params = counted_params(config) if config else None
    except (KeyError, TypeError, ValueError) as err:
        raise UsageError(f"{path} is not a qdrl-jax config ({err})") from None
    rows = read_jsonl(os.path.join(run_dir, "metrics.jsonl"))
    episodes = read_episodes(os.path.join(run_dir, "episodes.csv"))
    gym_eval = _read_json(os.path.join(run_dir, "gymnasium_eval.json"))
    return {"dir": run_dir, "config": config, "rows": rows, "episodes": episodes, "params": params,
            "gymnasium": gym_eval, "summary": summarize_run(rows, episodes)}


def read_episodes(path: str) -> dict[str, np.ndarray]:
    """episodes.csv's columns (empty where there is none), a killed run's cut-off last row left
    out (runlog.read_episode_lines); any other damage refused, naming the file."""
    columns = {"return": [], "env_steps": [], "length": [], "forward_velocity": []}
    try:
        lines = read_episode_lines(path)
    except (OSError, ValueError) as err:  # ValueError: not text
        raise UsageError(f"{path}: cannot be read ({err})") from None
    reader = csv.DictReader(lines)
    if lines and (missing := [k for k in columns if k not in reader.fieldnames]):
        raise UsageError(f"{path}: no {missing[0]} column in its header")
    for rec in reader:
        try:
            values = {k: float(rec[k]) for k in columns}
        except (TypeError, ValueError):  # TypeError: a field missing (None)
            raise UsageError(f"{path}: line {reader.line_num} is not an episode row") from None
        for k, v in values.items():
            columns[k].append(v)
    return {k: np.asarray(v, dtype=np.float64) for k, v in columns.items()}


def _read_json(path):
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as err:
        raise UsageError(f"{path} is not JSON ({err})") from None


def _num(value) -> float:
    return float("nan") if value is None else float(value)


def largest_fall(returns) -> float:
    """How far the return fell at worst from one evaluation to the next (0 if it never fell)."""
    r = np.asarray(returns, dtype=np.float64)
    return float(max(0.0, np.nanmax(r[:-1] - r[1:]))) if r.size > 1 else math.nan


def summarize_run(rows: list[dict], episodes: dict) -> dict:
    returns = episodes["return"]
    evals = [r for r in rows if r.get("eval_return") is not None]
    sps = [_num(r.get("sps")) for r in rows]
    velocities = np.array([_num(r.get("eval_forward_velocity")) for r in evals] or [math.nan])
    return {
        "episodes": float(returns.size),
        "avg_return": float(returns.mean()) if returns.size else math.nan,
        "max_return": float(returns.max()) if returns.size else math.nan,
        **stats.eval_figures([r["eval_return"] for r in evals]),
        "largest_eval_fall": largest_fall([r["eval_return"] for r in evals]),
        "sps": float(np.nanmean(sps)) if sps and np.isfinite(sps).any() else math.nan,
        "forward_velocity": float(episodes["forward_velocity"].mean()) if returns.size else math.nan,
        "final_eval_forward_velocity": _num(evals[-1].get("eval_forward_velocity")) if evals else math.nan,
        "max_eval_forward_velocity": float(np.nanmax(velocities)) if np.isfinite(velocities).any() else math.nan,
        "env_steps": int(rows[-1]["env_steps"]) if rows else 0,
        "wall_s": _num(rows[-1].get("wall_s")) if rows else math.nan,
    }


def sweep_name(run: dict) -> str | None:
    """The sweep directory a run is a member of (<sweep>/members/<member>), or None."""
    parent = os.path.dirname(run["dir"])
    return os.path.basename(os.path.dirname(parent)) if os.path.basename(parent) == "members" else None


def is_quantum(runs: list[dict]) -> bool:
    return bool(runs[0]["config"].get("quantum"))


def group_runs(runs: list[dict]) -> dict[str, list[dict]]:
    """Runs of the same config (seed and out aside). Where each config is one sweep of its own
    (a study's raw/<method>/), the sweep's name labels it; otherwise the kind and what else
    differs between configs of that kind (so a classical baseline is not labelled with the
    circuit learning rates a quantum sweep beside it varied, which it never used)."""
    keyed: dict[str, list] = {}
    for run in runs:
        key = json.dumps({k: v for k, v in run["config"].items() if k not in IGNORED_KEYS}, sort_keys=True)
        keyed.setdefault(key, []).append(run)
    configs = [json.loads(k) for k in keyed]

    def differing(kind_configs):
        return sorted({k for c in kind_configs for k in c
                       if any(c.get(k) != o.get(k) for o in kind_configs)} - {"quantum"})

    by_kind = {q: differing([c for c in configs if bool(c.get("quantum")) == q]) for q in (False, True)}
    sweeps = [{sweep_name(r) for r in members} for members in keyed.values()]
    if all(len(n) == 1 and None not in n for n in sweeps) and len(set().union(*sweeps)) == len(sweeps):
        groups = {sweep_name(members[0]): sorted(members, key=lambda r: r["config"].get("seed", 0))
                  for members in keyed.values()}
        return dict(sorted(groups.items(), key=lambda kv: (is_quantum(kv[1]), kv[0] != DEFAULT, kv[0])))
    groups = {}
    for (key, members), cfg in zip(keyed.items(), configs):
        quantum = bool(cfg.get("quantum"))
        extra = ", ".join(f"{k}={cfg.get(k)}" for k in by_kind[quantum])
        label = "quantum" if quantum else "classical"
        label = f"{label} ({extra})" if extra else label
        groups[label] = sorted(members, key=lambda r: r["config"].get("seed", 0))
    # Classical first: the paper's baseline column.
    return dict(sorted(groups.items(), key=lambda kv: (kv[0].startswith("quantum"), kv[0])))


# ------------------------------------------------------------------ figures


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _band(curves: list[np.ndarray], points: int = 120) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mean of per-seed curves over their common length, with a 95% bootstrap band across seeds."""
    n = min(len(c) for c in curves)
    x = np.unique(np.linspace(0, n - 1, min(points, n)).astype(int))
    stack = np.stack([c[:n] for c in curves])
    lo, hi = np.array([stats.bootstrap_ci(stack[:, i], n_boot=1000) for i in x]).T
    return x, stack[:, x].mean(0), lo, hi


def plot_all(groups: dict, out_dir: str, window: int) -> list[str]:
    plt = _plt()
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    figs = {name: plt.subplots(figsize=(7, 4.5)) for name in FIGURES}
    for g, (label, runs) in enumerate(groups.items()):
        color = colors[g % len(colors)]
        rets = [r["episodes"]["return"] for r in runs if r["episodes"]["return"].size]
        ax = figs["return_per_episode.png"][1]
        for i, ret in enumerate(rets):
            ax.plot(np.arange(1, ret.size + 1), ret, color=color, alpha=0.3, lw=0.6,
                    label=f"{label} (each of {len(rets)} seeds)" if i == 0 else None)
        if len(rets) > 1:
            n = min(r.size for r in rets)
            ax.plot(np.arange(1, n + 1), np.mean([r[:n] for r in rets], 0), color=color, lw=1.4,
                    label=f"{label} (mean over seeds)")
        ax = figs["average_return.png"][1]
        smooth = [stats.moving_average(ret, window) for ret in rets]
        if smooth:
            x, mean, lo, hi = _band(smooth)
            ax.plot(x + 1, mean, color=color, label=f"{label} (mean of {len(smooth)} seeds)")
            ax.fill_between(x + 1, lo, hi, color=color, alpha=0.2, lw=0)
        ax = figs["sps_vs_average_return.png"][1]
        pts = np.array([[_num(r.get("avg_return")), _num(r.get("sps"))] for run in runs for r in run["rows"]])
        if pts.size:
            ax.scatter(pts[:, 0], pts[:, 1], s=6, color=color, alpha=0.5, label=label)
        ax = figs["cumulative_steps.png"][1]
        for i, run in enumerate(runs):
            steps = run["episodes"]["env_steps"]
            ax.plot(np.arange(1, steps.size + 1), steps, color=color, alpha=0.7, lw=0.8,
                    label=label if i == 0 else None)
        ax = figs["eval_return.png"][1]
        curves = [np.array([[r["env_steps"], r["eval_return"]] for r in run["rows"]
                            if r.get("eval_return") is not None]) for run in runs]
        curves = [c for c in curves if c.size]
        if curves:
            x, mean, lo, hi = _band([c[:, 1] for c in curves], points=10**6)
            steps = curves[0][x, 0]
            ax.plot(steps, mean, "o-", ms=3, color=color, label=f"{label} (mean of {len(curves)} seeds)")
            ax.fill_between(steps, lo, hi, color=color, alpha=0.2, lw=0)
    axes = {
        "return_per_episode.png": ("training episode", "return"),
        "average_return.png": ("training episode", f"return, moving average over {window} episodes"),
        "sps_vs_average_return.png": ("average return of the chunk's episodes", "env steps per second"),
        "cumulative_steps.png": ("training episode", "cumulative env steps (all envs)"),
        "eval_return.png": ("env steps", "deterministic eval return"),
    }
    written = []
    for name, (fig, ax) in figs.items():
        ax.set_title(FIGURES[name])
        ax.set_xlabel(axes[name][0])
        ax.set_ylabel(axes[name][1])
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(os.path.join(out_dir, name), dpi=110)
        plt.close(fig)
        written.append(name)
    return written


# ------------------------------------------------------------------ tables


def _cell(s: dict, fmt: str, which: str = "mean") -> str:
    if not s["n"]:
        return "n/a"
    value, (lo, hi) = s[which], s[f"{which}_ci"]
    return fmt.format(value) if s["n"] == 1 else f"{fmt.format(value)} [{fmt.format(lo)}, {fmt.format(hi)}]"


def counted_params(config: dict) -> dict:
    """The exact parameter counts of a run's networks, from its config as this code builds them.
    Not its params.json: runs from before the final layer's RZ angles (which cannot change the
    output) left the circuit counted them there, 17 in a 17-qubit actor."""
    import jax

    from qdrl_jax.cli import param_counts
    from qdrl_jax.config import ENVS, Config
    from qdrl_jax.sac import make_sac

    cfg = Config.from_dict(config)
    sac = make_sac(cfg, ENVS[cfg.env].obs_dim, ENVS[cfg.env].act_dim)
    return param_counts(jax.eval_shape(sac.init, jax.random.PRNGKey(0)))


def _params(runs: list[dict]) -> tuple[str, str]:
    p = next((r["params"] for r in runs if r["params"]), None)
    if not p:
        return "n/a", "n/a"

    def fmt(counts):
        parts = ", ".join(f"{k} {v:,}" for k, v in counts.items() if k != "total")
        return f"{counts['total']:,} ({parts})"

    return fmt(p["actor"]), fmt(p["critic"])


def build_tables(groups: dict, baseline: str | None = None, target: float | None = None) -> tuple[list[str], dict]:
    data = {}
    for label, runs in groups.items():
        data[label] = {key: stats.summarize([r["summary"][key] for r in runs]) for key, _, _ in COLUMNS}
        data[label]["seeds"] = [r["config"].get("seed") for r in runs]
        data[label]["env_steps"] = [r["summary"]["env_steps"] for r in runs]
        data[label]["params"] = next((r["params"] for r in runs if r["params"]), None)
    header = "| method | seeds | env steps / seed | " + " | ".join(h for _, h, _ in COLUMNS) + " | actor params | critic params |"
    lines = ["### Mean across seeds [95% bootstrap CI]", "", header, "|" + " --- |" * (len(COLUMNS) + 5)]
    for label, runs in groups.items():
        actor, critic = _params(runs)
        steps = sorted(set(data[label]["env_steps"]))
        lines.append(f"| {label} | {len(runs)} | {', '.join(f'{s:,}' for s in steps)} | "
                     + " | ".join(_cell(data[label][k], f) for k, _, f in COLUMNS) + f" | {actor} | {critic} |")
    lines += ["", "### Interquartile mean across seeds [95% bootstrap CI]", "",
              "| method | " + " | ".join(h for _, h, _ in COLUMNS) + " |", "|" + " --- |" * (len(COLUMNS) + 1)]
    for label in groups:
        lines.append(f"| {label} | " + " | ".join(_cell(data[label][k], f, "iqm") for k, _, f in COLUMNS) + " |")
    lines += ["", "### Per seed", "", "| method | seed | env steps | " + " | ".join(h for _, h, _ in COLUMNS) + " | run |",
              "|" + " --- |" * (len(COLUMNS) + 4)]
    for label, runs in groups.items():
        for r in runs:
            s = r["summary"]
            cells = " | ".join("n/a" if not math.isfinite(s[k]) else f.format(s[k]) for k, _, f in COLUMNS)
            lines.append(f"| {label} | {r['config'].get('seed')} | {s['env_steps']:,} | {cells} | `{r['name']}` |")
    reached, reached_data = time_to_target(groups, target)
    for label, d in reached_data.items():
        data[label]["time_to_target"] = d
    lines += design_table(groups, baseline) + walking(groups) + reached + comparison(groups, baseline)
    sweeps = sweep_throughput(groups)
    if sweeps:
        lines += ["", "### Sweep programs (all seeds of a method vmapped into one program)", "",
                  "| method | sweep | members | device | env steps/s, all members | compile s | train s | eval s |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for label, name, sm in sweeps:
            lines.append(f"| {label} | `{name}` | {len(sm['members'])} | {sm.get('device', '?')} | "
                         f"{_num(sm.get('sps_total')):,.0f} | {_num(sm.get('compile_s')):.0f} | "
                         f"{_num(sm.get('train_s')):.0f} | {_num(sm.get('eval_s')):.0f} |")
    gym = [(label, r) for label, runs in groups.items() for r in runs if r["gymnasium"]]
    if gym:
        lines += ["", "### Deterministic policy in Gymnasium Walker2d-v4 (CPU MuJoCo) vs MJX", "",
                  "| method | seed | Gymnasium return (mean ± sd) | episodes | MJX eval return | logged MJX eval return |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for label, r in gym:
            g = r["gymnasium"]
            mjx = g.get("mjx_return_mean")
            lines.append(f"| {label} | {r['config'].get('seed')} | {g['gymnasium_return_mean']:.1f} ± "
                         f"{g['gymnasium_return_std']:.1f} | {g['episodes']} | "
                         f"{'n/a' if mjx is None else f'{mjx:.1f}'} | {_fmt_opt(g.get('logged_eval_return'))} |")
    return lines, data


def comparison(groups: dict, baseline: str | None = None) -> list[str]:
    """Quantum minus classical, per metric, with a two-sample bootstrap interval, said in words:
    one table per (classical, quantum) pair of groups."""
    classical = [label for label, runs in groups.items() if not is_quantum(runs)]
    quantum = [label for label, runs in groups.items() if is_quantum(runs)]
    if not classical and baseline in groups:
        return against_baseline(groups, baseline)
    design = is_design(groups, baseline)
    if design:  # its own table holds the variants
        quantum = [baseline]
    pairs = [(c, q) for c in classical for q in quantum]
    if not pairs:
        return []
    lines = ["", "### Quantum minus classical (difference of seed means, 95% two-sample bootstrap CI)"]
    tuned = [label for label in quantum if "(" in label]  # configs of one sweep's grid
    if design or len(tuned) > 1:
        lines += ["", f"{len(groups) - len(classical)} quantum configurations. Where they were compared on these same seeds, the best "
                      "of them overstates what that configuration would do on fresh seeds (it was picked for being "
                      "high): confirm a pick on new seeds before reading its interval as a result."]
    for c_label, q_label in pairs:
        if len(pairs) > 1:
            lines += ["", f"#### {q_label} − {c_label}"]
        lines += ["", "| metric | classical | quantum | quantum - classical | reading |", "| --- | --- | --- | --- | --- |"]
        lines += difference_rows(groups[c_label], groups[q_label], "quantum", "classical")
    return lines


def against_baseline(groups: dict, baseline: str) -> list[str]:
    """Without a classical group (report.py --baseline): each other group minus the baseline."""
    lines = ["", f"### Each configuration minus `{baseline}` (difference of seed means, 95% two-sample bootstrap CI)"]
    for label in groups:
        if label != baseline:
            lines += ["", f"#### {label} − {baseline}", "",
                      f"| metric | {baseline} | {label} | {label} − {baseline} | reading |", "| --- | --- | --- | --- | --- |"]
            lines += difference_rows(groups[baseline], groups[label], label, baseline)
    return lines


def difference_rows(reference: list, other: list, other_name: str, reference_name: str) -> list[str]:
    """Rows of other minus reference for the return metrics, each read in words."""
    rows = []
    for key, header, fmt in COLUMNS:
        if key not in ("final_eval_return", "best_eval_return", "last3_eval_return", "avg_return", "max_return"):
            continue
        a = np.array([_num(r["summary"][key]) for r in reference])
        b = np.array([_num(r["summary"][key]) for r in other])
        a, b = a[np.isfinite(a)], b[np.isfinite(b)]
        if not (a.size and b.size):
            continue
        lo, hi = stats.bootstrap_diff_ci(a, b)
        reading = (f"{other_name} higher" if lo > 0 else f"{reference_name} higher" if hi < 0
                   else "no clear difference (CI holds 0)")
        rows.append(f"| {header} | {fmt.format(a.mean())} | {fmt.format(b.mean())} | "
                    f"{fmt.format(b.mean() - a.mean())} [{fmt.format(lo)}, {fmt.format(hi)}] | {reading} |")
    return rows


def is_design(groups: dict, baseline: str | None) -> bool:
    """A design study (report.py --baseline): one classical group, the baseline quantum group and
    at least one variant of it."""
    kinds = [is_quantum(runs) for runs in groups.values()]
    return baseline in groups and kinds.count(False) == 1 and kinds.count(True) >= 2


def design_table(groups: dict, baseline: str | None) -> list[str]:
    """A design study's table (is_design): each variant's final evaluation against the baseline
    quantum group and against classical, and the share of the gap between them it closes (a
    point estimate)."""
    if not is_design(groups, baseline):
        return []
    classical = [label for label, runs in groups.items() if not is_quantum(runs)]
    variants = [label for label, runs in groups.items() if is_quantum(runs) and label != baseline]
    key = "final_eval_return"
    final = {label: np.array([_num(r["summary"][key]) for r in runs]) for label, runs in groups.items()}
    base, cls = final[baseline], final[classical[0]]
    gap = cls.mean() - base.mean()
    lines = ["", f"### Each quantum variant against `{baseline}` (the default circuit) and `{classical[0]}`", "",
             "Final eval return, mean across seeds [95% bootstrap CI]; differences of seed means with 95% "
             f"two-sample bootstrap CIs; *gap closed*: (variant − {baseline}) / ({classical[0]} − {baseline}), "
             "of the means.", "",
             f"| config | seeds | actor params | final eval | − {baseline} | − {classical[0]} | gap closed |",
             "| --- | ---: | --- | --- | --- | --- | ---: |"]
    for label in [classical[0], baseline, *variants]:
        v = final[label]
        s = stats.summarize(v)
        cells = [f"{label}", str(v.size), _params(groups[label])[0], _cell(s, "{:,.0f}")]
        if label == classical[0]:
            cells += ["", "", ""]
        elif label == baseline:
            lo, hi = stats.bootstrap_diff_ci(cls, base)
            cells += ["", f"{base.mean() - cls.mean():,.0f} [{lo:,.0f}, {hi:,.0f}]", "0%"]
        else:
            diffs = []
            for ref in (base, cls):
                lo, hi = stats.bootstrap_diff_ci(ref, v)
                diffs.append(f"{v.mean() - ref.mean():,.0f} [{lo:,.0f}, {hi:,.0f}]")
            share = f"{(v.mean() - base.mean()) / gap:.0%}" if gap > 0 else "n/a"
            cells += [*diffs, share]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def walking(groups: dict) -> list[str]:
    """Humanoid runs that walk: their deterministic evaluation at >= WALKING m/s, at the end or
    at any evaluation."""
    if any(r["config"].get("env") != "humanoid" for runs in groups.values() for r in runs):
        return []
    rows = []
    for label, runs in groups.items():
        final = [_num(r["summary"]["final_eval_forward_velocity"]) for r in runs]
        peak = [_num(r["summary"]["max_eval_forward_velocity"]) for r in runs]
        if not np.isfinite(final).any():
            return []
        rows.append(f"| {label} | {sum(f >= WALKING for f in final)} of {len(runs)} | "
                    f"{sum(p >= WALKING for p in peak)} of {len(runs)} | {np.nanmax(peak):.2f} |")
    return ["", f"### Walking: deterministic evaluation at ≥ {WALKING:g} m/s forward", "",
            "| method | seeds walking at the end | seeds walking at any evaluation | fastest evaluation (m/s) |",
            "| --- | --- | --- | ---: |", *rows]


def first_at(rows: list[dict], target: float) -> tuple[int, float] | None:
    """(env steps, wall_s) of a run's first deterministic evaluation at or above target, or None."""
    row = next((r for r in rows if _num(r.get("eval_return")) >= target), None)
    return None if row is None else (int(row["env_steps"]), _num(row.get("wall_s")))


def _spread(values: np.ndarray) -> str:
    """'median [min, max]', where inf is a seed that never reached the target (NaN: no wall_s logged)."""
    def show(x):
        return f"{x:,.0f}" if math.isfinite(x) else "not reached" if x == math.inf else "n/a"
    if values.min() == math.inf:  # no seed reached it: one "not reached", not three
        return show(math.inf)
    return f"{show(np.median(values))} [{show(values.min())}, {show(values.max())}]"


def time_to_target(groups: dict, target: float | None) -> tuple[list[str], dict]:
    """How soon each group's runs first evaluate at >= target: the median over all its seeds, a
    seed that never does counting as slower than any that does (so the median is "not reached"
    when fewer than half reach it), with the range and each seed's seconds."""
    if target is None:
        return [], {}
    lines = ["", f"### Time to a deterministic evaluation ≥ {target:,g}", "",
             "Seconds are the log's `wall_s` at that evaluation: from the start of the run's first program "
             "(after Python's imports and building the envs), compile and every earlier evaluation "
             "included; a sweep's members share one clock. *not reached*: not within the run's env steps.", "",
             "| method | seeds reaching it | seconds, median [min, max] | env steps, median [min, max] | seconds per seed |",
             "| --- | --- | --- | --- | --- |"]
    data = {}
    for label, runs in groups.items():
        hits = [first_at(r["rows"], target) for r in runs]
        steps = np.array([math.inf if h is None else h[0] for h in hits], dtype=np.float64)
        secs = np.array([math.inf if h is None else h[1] for h in hits], dtype=np.float64)
        per_seed = ", ".join(f"{r['config'].get('seed')}: " + ("—" if h is None else f"{h[1]:.0f}")
                             for r, h in zip(runs, hits))
        lines.append(f"| {label} | {sum(h is not None for h in hits)} of {len(runs)} | {_spread(secs)} | "
                     f"{_spread(steps)} | {per_seed} |")
        data[label] = {"target": target, "env_steps": [None if h is None else h[0] for h in hits],
                       "wall_s": [None if h is None else h[1] for h in hits]}
    return lines, data


def sweep_throughput(groups: dict) -> list[tuple]:
    """(label, sweep dir, summary.json) of each sweep that a group's runs are members of."""
    found = []
    for label, runs in groups.items():
        seen = dict.fromkeys(os.path.dirname(os.path.dirname(r["dir"])) for r in runs
                             if os.path.basename(os.path.dirname(r["dir"])) == "members")
        for sweep_dir in seen:
            sm = _read_json(os.path.join(sweep_dir, "summary.json"))
            if sm:
                found.append((label, os.path.basename(sweep_dir), sm))
    return found


def _fmt_opt(value) -> str:
    return "n/a" if value is None or not math.isfinite(value) else f"{value:.1f}"


# ------------------------------------------------------------------ report


def commands_text(paths, out_dir: str, argv) -> list[str]:
    cmds = []
    for base in dict.fromkeys([out_dir, *paths]):
        path = os.path.join(base, "commands.txt")
        if os.path.exists(path):
            cmds += [c for c in open(path).read().splitlines() if c.strip()]
        for root, dirs, files in os.walk(base):
            dirs[:] = sorted(d for d in dirs if d not in ("members", "checkpoints", "tb"))
            if "sweep.json" in files:
                cmd = (_read_json(os.path.join(root, "sweep.json")) or {}).get("command")
                if cmd:
                    cmds.append(shlex.join(cmd))
    # A sweep logged as `python -m qdrl_jax.sweep ...` in commands.txt and as `qdrl-sweep ...` in its
    # sweep.json is one command: keep the first.
    kept = {}
    for c in cmds:
        kept.setdefault(re.sub(r"^python3? -m qdrl_jax\.sweep(?= |$)", "qdrl-sweep", c), c)
    cmds = list(kept.values())
    cmds.append("python experiments/report.py " + shlex.join(argv))
    return cmds


def write_report(paths, out_dir: str, window: int, argv, title: str | None = None, baseline: str | None = None,
                 target: float | None = None) -> str:
    for path in paths:
        if not os.path.isdir(path):
            raise UsageError(f"{path}: " + ("not a directory" if os.path.exists(path) else "no such directory"))
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise UsageError(f"--out {out_dir} is a file; give a directory")
    runs = [load_run(d) for d in find_runs(paths)]
    if not runs:
        raise UsageError(f"no runs (directories with config.json and metrics.jsonl) under {', '.join(paths)}")
    empty = [r["dir"] for r in runs if not r["rows"]]  # e.g. a sweep stopped before its first segment ended
    runs = [r for r in runs if r["rows"]]
    if not runs:
        raise UsageError(f"no run under {', '.join(paths)} has logged a chunk yet")
    if empty:
        print(f"note: left out {len(empty)} run(s) with no logged chunk: "
              + ", ".join(os.path.relpath(d) for d in empty), file=sys.stderr)
    envs = sorted({r["config"].get("env", "?") for r in runs})
    if len(envs) > 1:
        raise UsageError(f"the runs are of several envs ({', '.join(envs)}); report each env on its own")
    for r in runs:
        r["name"] = os.path.relpath(r["dir"], out_dir)
    groups = group_runs(runs)
    if baseline is not None and baseline not in groups:
        raise UsageError(f"--baseline {baseline!r} is none of the groups: {', '.join(groups)}")
    # Everything read (the sweeps' summary.json and sweep.json too) before anything is written: a
    # damaged file is refused with no figure or directory left behind.
    table, data = build_tables(groups, baseline, target)
    commands = commands_text(paths, out_dir, argv)
    rel = lambda p: os.path.relpath(p, out_dir)  # noqa: E731
    # One <method>.gif per method, its best member whichever grid point that is (the caption names
    # the run), so under the method's name, not under each of its configs' labels.
    methods = dict.fromkeys(label.split(" ")[0] for label in groups)
    gifs = [(m, path, gif_caption(path, out_dir)) for m in methods
            if os.path.exists(path := os.path.join(out_dir, f"{m}.gif"))]
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as err:
        raise UsageError(f"--out {out_dir}: cannot make it ({err.strerror or err})") from None
    figures = plot_all(groups, out_dir, window)
    env = runs[0]["config"].get("env", "?")
    lines = [f"# {title or 'Classical vs quantum SAC'} on {env}", "",
             "Regenerated from the run logs by `experiments/report.py`. Training-episode metrics (the paper's: "
             "stochastic policy while training) are per seed, then mean and IQM across seeds with 95% "
             "percentile-bootstrap intervals (10,000 resamples; with 5 seeds read them as rough). "
             "`final eval return` is the deterministic (mean-action) policy on separate evaluation envs "
             "at the end of training, `best eval return` the best of a run's evaluations (the policy in its "
             "policy_best.msgpack) and `mean of the last 3 evals` less at the mercy of one evaluation; `steps/s` counts env transitions summed over envs per second of "
             "training (compile and evaluation excluded); `running speed` is the mean forward velocity "
             "of the training episodes (in a sweep, per member: all members advance together, so the "
             "program's total is that times the number of members, listed below the tables). Bands in "
             "the figures are 95% bootstrap intervals of the mean across seeds. Parameter counts are "
             "exact (`qdrl_jax.networks.count_params`).", "",
             *notes(out_dir), "## Commands", "", "```", *commands, "```", "",
             "## Results", "", *table, ""]
    lines += ["## Figures", ""]
    for name in figures:
        lines += [f"### {FIGURES[name]}", "", f"![{FIGURES[name]}]({name})", ""]
    if gifs:
        lines += ["## Policies", ""]
        for method, path, caption in gifs:
            lines += [f"**{method}**" + caption, "", f"![{method}]({rel(path)})", ""]
    lines += ["## Runs", "", *[f"- {label}: " + ", ".join(f"`{r['name']}`" for r in rs) for label, rs in groups.items()], ""]
    with open(os.path.join(out_dir, "REPORT.md"), "w") as f:
        f.write("\n".join(lines))
    with open(os.path.join(out_dir, "report.json"), "w") as f:
        json.dump(json_safe(data), f, indent=2)
    return os.path.join(out_dir, "REPORT.md")


def notes(out_dir: str) -> list[str]:
    """The study's own reading of its results (out_dir/notes.md, written by hand), ahead of the
    regenerated tables."""
    path = os.path.join(out_dir, "notes.md")
    if not os.path.exists(path):
        return []
    return ["## Reading", "", open(path).read().strip(), ""]


def gif_caption(gif_path: str, out_dir: str) -> str:
    """Which run the GIF shows and what its rendered episode scored, from the .json that
    `qdrl_jax.render` writes beside it (absent, or another file, for GIFs made by other means)."""
    try:
        info = _read_json(os.path.splitext(gif_path)[0] + ".json")
    except UsageError:
        return ""
    if not isinstance(info, dict) or not info.get("episodes"):
        return ""
    ep = info["episodes"][0]
    run = os.path.relpath(info["run"], out_dir) if info.get("run") else "?"
    return (f": `{run}` after {info.get('env_steps', 0):,} env steps, deterministic episode return "
            f"{ep['return']:.1f} over {ep['length']} steps, {ep['forward_velocity']:+.2f} m/s"
            + (f" (`{info['command']}`)" if info.get("command") else ""))


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = Parser(description=__doc__.split("\n\n")[0])
    parser.add_argument("paths", nargs="+", help="results, sweep or run directories (searched recursively)")
    parser.add_argument("--out", default=None, help="where to write REPORT.md and figures (default: first path)")
    parser.add_argument("--window", type=positive_int, default=100, help="episodes in the moving average (default: 100)")
    parser.add_argument("--title", default=None, help="report title")
    parser.add_argument("--baseline", default=None,
                        help="the quantum group the others are read against (e.g. quantum): a design study, or, "
                             "without a classical group, a study of one circuit under shots or noise")
    parser.add_argument("--target-return", type=finite_float, default=None, metavar="R",
                        help="also tabulate how soon each run's deterministic evaluation first reached R "
                             "(seconds and env steps)")
    args = parser.parse_args(argv)
    try:
        path = write_report(args.paths, args.out or args.paths[0], args.window, argv, args.title, args.baseline,
                            args.target_return)
    except (UsageError, ValueError) as err:  # ValueError: a log that is not JSON (read_jsonl)
        return refuse(parser.prog, err)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
