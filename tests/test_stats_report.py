"""Across-seed statistics against direct numpy calculations, the report built from small logs, and
the committed study's report regenerated from its committed files."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
import scipy.stats

from qdrl_jax import stats
from qdrl_jax.config import Config

import experiment_scripts

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize("n", range(1, 14))
def test_iqm_is_the_mean_of_the_middle_half(n):
    x = np.random.default_rng(n).normal(size=n) * 10
    assert stats.iqm(x) == pytest.approx(scipy.stats.trim_mean(x, 0.25))
    ranks = np.argsort(np.argsort(x))  # rank of each value; keep ranks in [n//4, n - n//4)
    keep = (ranks >= n // 4) & (ranks < n - n // 4)
    assert stats.iqm(x) == pytest.approx(x[keep].mean())


def test_iqm_ignores_outliers_the_mean_does_not():
    x = np.arange(8.0)
    spoiled = x.copy()
    spoiled[-1] = 1e9  # one diverged seed
    assert stats.iqm(spoiled) == stats.iqm(x) == np.mean([2, 3, 4, 5])
    assert np.mean(spoiled) > 1e8


def hand_bootstrap(x, stat, n_boot, confidence, seed):
    rng = np.random.default_rng(seed)
    values = [stat(x[rng.integers(0, len(x), size=len(x))]) for _ in range(n_boot)]
    tail = 100 * (1 - confidence) / 2
    return np.percentile(values, tail), np.percentile(values, 100 - tail)


@pytest.mark.parametrize("stat", [np.mean, stats.iqm, lambda v: float(np.max(v) - np.min(v))],
                         ids=["mean", "iqm", "range_without_axis"])
def test_bootstrap_matches_a_hand_written_loop(stat):
    x = np.random.default_rng(7).gamma(2.0, 3.0, size=9)
    got = stats.bootstrap_ci(x, stat, n_boot=2000, confidence=0.9, seed=11)
    want = hand_bootstrap(x, stat, 2000, 0.9, 11)
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_bootstrap_interval_properties():
    x = np.random.default_rng(0).normal(5.0, 2.0, size=20)
    lo, hi = stats.bootstrap_ci(x, seed=1)
    lo50, hi50 = stats.bootstrap_ci(x, seed=1, confidence=0.5)
    assert x.min() <= lo < lo50 < x.mean() < hi50 < hi <= x.max()
    assert stats.bootstrap_ci([3.0]) == (3.0, 3.0)
    assert all(np.isnan(stats.bootstrap_ci([])))
    s = stats.summarize([1.0, 2.0, float("nan"), 4.0])
    assert s["n"] == 3 and s["mean"] == pytest.approx(7 / 3) and len(s["values"]) == 4


def test_bootstrap_difference_matches_a_hand_written_loop():
    rng = np.random.default_rng(3)
    a, b = rng.normal(0.0, 1.0, size=5), rng.normal(1.5, 2.0, size=7)
    got = stats.bootstrap_diff_ci(a, np.append(b, np.nan), n_boot=3000, confidence=0.9, seed=4)
    draw = np.random.default_rng(4)
    ia, ib = draw.integers(0, 5, size=(3000, 5)), draw.integers(0, 7, size=(3000, 7))
    diffs = [b[ib[k]].mean() - a[ia[k]].mean() for k in range(3000)]
    np.testing.assert_allclose(got, np.percentile(diffs, [5.0, 95.0]), rtol=1e-12)
    assert all(np.isnan(stats.bootstrap_diff_ci([], b)))


def test_moving_average_is_the_trailing_mean():
    x = np.random.default_rng(2).normal(size=30)
    want = [x[max(0, i - 4):i + 1].mean() for i in range(30)]
    np.testing.assert_allclose(stats.moving_average(x, 5), want)


# ------------------------------------------------------------------ report from a small fixture

GIF_1X1 = (b"GIF89a\x01\x00\x01\x00\x80\x00\x00\x00\x00\x00\xff\xff\xff!\xf9\x04\x01\x00\x00\x00\x00,"
           b"\x00\x00\x00\x00\x01\x00\x01\x00\x00\x02\x02D\x01\x00;")
COUNTED = {"classical": 73_484, "quantum": 386}  # walker2d: the quantum circuit 170, head 216
PARAMS = {"classical": {"actor": {"mlp": 73484, "total": 73484}, "critic": {"mlp": 140290, "total": 140290}},
          "quantum": {"actor": {"circuit": 187, "head": 216, "total": 403}, "critic": {"mlp": 140290, "total": 140290}}}


def write_run(run_dir, quantum: bool, seed: int, rng, **overrides) -> dict:
    """A run directory as cli.run or a sweep member writes it, with random but known contents."""
    os.makedirs(run_dir)
    config = Config(**{"env": "walker2d", **overrides}, quantum=quantum, seed=seed, out=str(run_dir), total_steps=4000)
    (run_dir / "config.json").write_text(config.to_json())
    (run_dir / "params.json").write_text(json.dumps(PARAMS["quantum" if quantum else "classical"]))
    n = int(rng.integers(20, 40))
    returns = rng.normal(300 if quantum else 200, 50, size=n)
    steps = np.sort(rng.choice(np.arange(100, 4000), size=n, replace=False))
    lines = ["episode,env_steps,return,length,forward_velocity"]
    lines += [f"{i},{s},{r},{int(rng.integers(10, 1000))},{rng.normal(1.0, 0.2)}" for i, (s, r) in enumerate(zip(steps, returns))]
    (run_dir / "episodes.csv").write_text("\n".join(lines) + "\n")
    rows = []
    for c in range(1, 5):
        row = {"chunk": c, "env_steps": 1000 * c, "episodes": c * n // 4, "avg_return": float(rng.normal(250, 30)),
               "sps": float(rng.uniform(1e4, 2e4)), "wall_s": 10.0 * c}
        if c % 2 == 0:
            row["eval_return"] = float(rng.normal(280, 20))
            row["eval_forward_velocity"] = float(rng.uniform(0.0, 2.0))
        rows.append(row)
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return {"episodes": n, "avg_return": returns.mean(), "max_return": returns.max(), "eval": rows[-1]["eval_return"],
            "velocities": [r["eval_forward_velocity"] for r in rows if "eval_forward_velocity" in r]}


def test_report_regenerates_table_and_figures(tmp_path, capsys):
    rng = np.random.default_rng(0)
    results = tmp_path / "results"
    truth = {"classical": [], "quantum": []}
    # Classical as a sweep's members, quantum as plain train run directories.
    for seed in range(3):
        truth["classical"].append(write_run(results / "classical" / "members" / f"c0-s{seed}", False, seed, rng))
        truth["quantum"].append(write_run(results / "runs" / f"walker2d-quantum-{seed}", True, seed, rng))
    # The paper scripts log each sweep in commands.txt; its sweep.json records it too, as qdrl-sweep.
    (results / "commands.txt").write_text("python experiments/paper_walker2d.py\npython -m qdrl_jax.sweep --seeds 3\n")
    (results / "classical" / "sweep.json").write_text(json.dumps({"command": ["qdrl-sweep", "--seeds", "3"]}))
    stopped = results / "classical" / "members" / "c0-s9"  # a member whose sweep stopped before its first chunk
    stopped.mkdir()
    (stopped / "config.json").write_text(Config(env="walker2d", seed=9).to_json())
    (stopped / "metrics.jsonl").write_text("")
    (results / "quantum.gif").write_bytes(GIF_1X1)
    render_info = {"run": str(results / "runs" / "walker2d-quantum-1"), "env_steps": 4096, "command": "python -m qdrl_jax.render X",
                   "episodes": [{"episode": 0, "return": 123.45, "length": 1000, "forward_velocity": 0.5}]}
    (results / "quantum.json").write_text(json.dumps(render_info))

    report = experiment_scripts.load("report")
    assert report.main([str(results), "--window", "5"]) == 0
    assert "left out 1 run(s) with no logged chunk" in capsys.readouterr().err
    text = (results / "REPORT.md").read_text()
    assert "c0-s9" not in text
    import matplotlib.image

    for name in report.FIGURES:
        path = results / name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 1000
        image = matplotlib.image.imread(str(path))
        assert image.shape[0] > 100 and image.shape[1] > 100 and image.std() > 0  # not blank
        assert f"]({name})" in text

    data = json.loads((results / "report.json").read_text())
    assert list(data) == ["classical", "quantum"]
    for label, runs in truth.items():
        row = next(line for line in text.splitlines() if line.startswith(f"| {label} | 3 |"))
        cells = [c.strip() for c in row.strip("|").split("|")]
        episodes = np.mean([r["episodes"] for r in runs])
        avg = np.mean([r["avg_return"] for r in runs])
        best = np.mean([r["max_return"] for r in runs])
        assert cells[3].startswith(f"{episodes:.0f} [") and cells[4].startswith(f"{avg:.1f} [")
        assert cells[5].startswith(f"{best:.1f} [")
        assert cells[6].startswith(f"{np.mean([r['eval'] for r in runs]):.1f} [")
        # Counted from the config, not from a run's params.json (this fixture's holds the old count).
        assert cells[-2].startswith(f"{COUNTED[label]:,} (")
        s = data[label]["avg_return"]
        per_seed = [r["avg_return"] for r in runs]
        assert s["values"] == pytest.approx(per_seed)
        assert min(per_seed) <= s["mean_ci"][0] <= s["mean"] <= s["mean_ci"][1] <= max(per_seed)
        for r in runs:  # the per-seed table
            assert f"{r['avg_return']:.1f} | {r['max_return']:.1f}" in text
    diff = np.mean([r["avg_return"] for r in truth["quantum"]]) - np.mean([r["avg_return"] for r in truth["classical"]])
    row = next(line for line in text.splitlines() if line.startswith("| average return |"))
    assert f"| {diff:.1f} [" in row and row.endswith("| quantum higher |")  # fixture: ~300 vs ~200 per episode
    assert "python experiments/paper_walker2d.py\npython -m qdrl_jax.sweep --seeds 3\npython experiments/report.py" in text
    assert "quantum.gif" in text and "classical.gif" not in text
    assert ("**quantum**: `runs/walker2d-quantum-1` after 4,096 env steps, deterministic episode return 123.5 "
            "over 1000 steps, +0.50 m/s (`python -m qdrl_jax.render X`)") in text


def test_report_of_a_quantum_tuning_sweep_beside_a_classical_baseline(tmp_path):
    """Several quantum configs: labels name only what varies within a kind, and each config
    gets its own difference table against the baseline, with the selection caveat; the kind's one
    GIF (its best member) is shown once, under the kind."""
    rng = np.random.default_rng(1)
    results = tmp_path / "results"
    truth = {"classical": [write_run(results / "c" / f"s{seed}", False, seed, rng) for seed in range(3)]}
    for i, lr in enumerate((1e-3, 1e-2)):
        truth[f"quantum (circuit_lr={lr})"] = [write_run(results / "q" / f"c{i}-s{seed}", True, seed, rng, circuit_lr=lr)
                                               for seed in range(3)]
    (results / "quantum.gif").write_bytes(GIF_1X1)
    report = experiment_scripts.load("report")
    assert report.main([str(results), "--window", "5"]) == 0
    assert list(json.loads((results / "report.json").read_text())) == list(truth)
    text = (results / "REPORT.md").read_text()
    assert "overstates" in text
    assert text.count("](quantum.gif)") == 1 and "\n**quantum**\n" in text
    classical_avg = np.mean([r["avg_return"] for r in truth["classical"]])
    for label in list(truth)[1:]:
        section = text.split(f"#### {label} − classical\n", 1)[1]
        row = next(line for line in section.splitlines() if line.startswith("| average return |"))
        diff = np.mean([r["avg_return"] for r in truth[label]]) - classical_avg
        assert f"| {classical_avg:.1f} | " in row and f"| {diff:.1f} [" in row


def test_design_study_rows_against_the_default_circuit(tmp_path):
    """Sweeps of their own (a study's raw/<row>/) are labelled by their names; with a classical
    baseline, the default circuit "quantum" and variants, each variant is read against both, with
    the share of the gap it closes, and only the default circuit gets the pairwise table."""
    rng = np.random.default_rng(3)
    results = tmp_path / "results"
    rows = {"classical": (False, {}), "quantum": (True, {}), "quantum-L1": (True, {"n_layers": 1}),
            "quantum-no-entangler": (True, {"entangler": "none"})}
    truth = {name: [write_run(results / "raw" / name / "members" / f"c0-s{seed}", q, seed, rng, **kw)
                    for seed in range(3)] for name, (q, kw) in rows.items()}
    (results / "notes.md").write_text("**The reading.** Written by hand.\n")
    report = experiment_scripts.load("report")
    assert report.main([str(results), "--window", "5", "--baseline", "quantum"]) == 0
    text = (results / "REPORT.md").read_text()
    assert list(json.loads((results / "report.json").read_text())) == list(rows)
    assert text.index("## Reading\n\n**The reading.** Written by hand.") < text.index("## Commands")
    final = {name: np.array([r["eval"] for r in runs]) for name, runs in truth.items()}
    gap = final["classical"].mean() - final["quantum"].mean()
    design = text.split("### Each quantum variant", 1)[1]
    for name in ("quantum-L1", "quantum-no-entangler"):
        row = next(line for line in design.splitlines() if line.startswith(f"| {name} | 3 | "))
        cells = [c.strip() for c in row.strip("|").split("|")]
        lo, hi = stats.bootstrap_diff_ci(final["quantum"], final[name])
        assert cells[4] == f"{final[name].mean() - final['quantum'].mean():,.0f} [{lo:,.0f}, {hi:,.0f}]"
        assert cells[6] == f"{(final[name].mean() - final['quantum'].mean()) / gap:.0%}"
    assert "#### " not in text and "| quantum - classical | reading |" in text  # one pairwise table
    assert "Walking" not in text  # walker2d: no walking table


def test_without_a_classical_group_each_configuration_is_read_against_the_baseline(tmp_path):
    """A study of one circuit under shots (report.py --baseline quantum, no classical runs): each
    other group gets its difference table against the exact circuit."""
    rng = np.random.default_rng(5)
    results = tmp_path / "results"
    rows = {"quantum": {}, "shots-100": {"shots": 100}, "shots-1000": {"shots": 1000}}
    truth = {name: [write_run(results / "raw" / name / "members" / f"c0-s{seed}", True, seed, rng, **kw)
                    for seed in range(3)] for name, kw in rows.items()}
    report = experiment_scripts.load("report")
    assert report.main([str(results), "--window", "5", "--baseline", "quantum"]) == 0
    text = (results / "REPORT.md").read_text()
    assert "quantum - classical" not in text and "### Each quantum variant" not in text
    final = {name: np.array([r["eval"] for r in runs]) for name, runs in truth.items()}
    for name in ("shots-100", "shots-1000"):
        section = text.split(f"#### {name} − quantum\n", 1)[1]
        row = next(line for line in section.splitlines() if line.startswith("| final eval return |"))
        lo, hi = stats.bootstrap_diff_ci(final["quantum"], final[name])
        reading = f"{name} higher" if lo > 0 else "quantum higher" if hi < 0 else "no clear difference (CI holds 0)"
        assert row == (f"| final eval return | {final['quantum'].mean():.1f} | {final[name].mean():.1f} | "
                       f"{final[name].mean() - final['quantum'].mean():.1f} [{lo:.1f}, {hi:.1f}] | {reading} |")


def test_humanoid_report_says_which_runs_walk(tmp_path):
    rng = np.random.default_rng(4)
    results = tmp_path / "results"
    truth = {name: [write_run(results / name / "members" / f"c0-s{seed}", q, seed, rng, env="humanoid")
                    for seed in range(4)] for name, q in (("classical", False), ("quantum", True))}
    report = experiment_scripts.load("report")
    assert report.main([str(results), "--window", "5"]) == 0
    text = (results / "REPORT.md").read_text()
    for name, runs in truth.items():
        end = sum(r["velocities"][-1] >= 1.0 for r in runs)
        ever = sum(max(r["velocities"]) >= 1.0 for r in runs)
        fastest = max(max(r["velocities"]) for r in runs)
        assert f"| {name} | {end} of 4 | {ever} of 4 | {fastest:.2f} |" in text


def test_time_to_target_counts_each_seeds_first_evaluation_at_or_above_it(tmp_path):
    """--target-return R: each seed's first evaluation >= R (its env steps and wall_s), the median
    over all seeds with a seed that never reaches R counted as slower than any that does."""
    results = tmp_path / "results"
    evals = {"classical": [[100, 310], [320, 290], [250, 300]],  # reached at chunk 4, 2, 4
             "quantum": [[100, 200], [150, 305], [90, 100]]}     # only seed 1 reaches it
    for label, per_seed in evals.items():
        for seed, returns in enumerate(per_seed):
            run_dir = results / label / f"s{seed}"
            write_run(run_dir, label == "quantum", seed, np.random.default_rng(seed))
            rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
            for row, value in zip([r for r in rows if "eval_return" in r], returns):
                row["eval_return"] = float(value)
            (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    report = experiment_scripts.load("report")
    assert report.main([str(results), "--window", "5", "--target-return", "300"]) == 0
    text = (results / "REPORT.md").read_text()
    assert "### Time to a deterministic evaluation ≥ 300" in text
    # write_run logs an evaluation at chunks 2 and 4: env steps 1000 c, wall_s 10 c.
    assert "| classical | 3 of 3 | 40 [20, 40] | 4,000 [2,000, 4,000] | 0: 40, 1: 20, 2: 40 |" in text
    assert ("| quantum | 1 of 3 | not reached [40, not reached] | not reached [4,000, not reached] "
            "| 0: —, 1: 40, 2: — |") in text
    data = json.loads((results / "report.json").read_text())
    assert data["quantum"]["time_to_target"] == {"target": 300.0, "env_steps": [None, 4000, None],
                                                 "wall_s": [None, 40.0, None]}
    assert report.main([str(results), "--window", "5", "--target-return", "1000"]) == 0  # no seed reaches it
    assert "| quantum | 0 of 3 | not reached | not reached | 0: —, 1: —, 2: — |" in (results / "REPORT.md").read_text()
    assert report.main([str(results), "--window", "5"]) == 0  # without it: no such table
    assert "Time to a deterministic evaluation" not in (results / "REPORT.md").read_text()


def test_a_killed_runs_cut_off_last_episode_row_is_left_out(tmp_path):
    run_dir = tmp_path / "results" / "run"
    write_run(run_dir, False, 0, np.random.default_rng(5))
    lines = (run_dir / "episodes.csv").read_text().splitlines()
    (run_dir / "episodes.csv").write_text("\n".join(lines[:-1] + [lines[-1][:lines[-1].index(",") + 2]]))
    report = experiment_scripts.load("report")
    episodes = report.load_run(str(run_dir))["episodes"]
    want = [float(line.split(",")[2]) for line in lines[1:-1]]
    assert episodes["return"].tolist() == want and all(v.size == len(want) for v in episodes.values())
    assert report.main([str(tmp_path / "results"), "--window", "5"]) == 0


@pytest.mark.parametrize("name,text,message", [
    ("config.json", "[1]", "config.json is not a qdrl-jax config (not a JSON object)"),
    ("config.json", "{", "config.json is not JSON"),
    ("config.json", '{"env": "nosuch"}', "config.json is not a qdrl-jax config ('nosuch')"),
    ("episodes.csv", "episode,env_steps,return,length,forward_velocity\n0,10,1.5,10,0.1\n1,20\n2,30,1.0,10,0.1\n",
     "episodes.csv: line 3 is not an episode row"),
    ("episodes.csv", "episode,env_steps,return,length\n0,10,1.5,10\n", "episodes.csv: no forward_velocity column"),
    ("gymnasium_eval.json", '{"gymnasium_return_mean": ', "gymnasium_eval.json is not JSON"),
])
def test_damaged_logs_are_refused_in_one_line_naming_the_file(tmp_path, refusal, name, text, message):
    run_dir = tmp_path / "results" / "run"
    write_run(run_dir, True, 0, np.random.default_rng(6))
    (run_dir / name).write_text(text)
    files = sorted(run_dir.iterdir())
    report = experiment_scripts.load("report")
    line = refusal(lambda: report.main([str(tmp_path / "results"), "--out", str(tmp_path / "report")]))
    assert f"{run_dir}/{message}" in line, line
    assert sorted(tmp_path.iterdir()) == [tmp_path / "results"] and sorted(run_dir.iterdir()) == files
    assert (run_dir / name).read_text() == text


def test_the_committed_study_report_regenerates_from_its_committed_files(tmp_path, monkeypatch):
    """experiments/results/walker2d-1m keeps what `paper_walker2d.py --report-only` reads: its
    REPORT.md and report.json come back the same from a copy without checkpoints or logs."""
    study = os.path.join("experiments", "results", "walker2d-1m")
    shutil.copytree(os.path.join(ROOT, study), tmp_path / study,
                    ignore=shutil.ignore_patterns("checkpoints", "tb", "videos", "*.log"))
    for name in ("REPORT.md", "report.json"):
        (tmp_path / study / name).unlink()
    monkeypatch.chdir(tmp_path)  # the report names its paths relative to the repository root
    report = experiment_scripts.load("report")
    assert report.main([study, "--title", "walker2d-1m: classical vs quantum SAC", "--target-return", "3000"]) == 0
    for name in ("REPORT.md", "report.json"):
        with open(os.path.join(ROOT, study, name)) as committed:
            assert (tmp_path / study / name).read_text() == committed.read(), name
