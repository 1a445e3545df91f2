"""The paper's Walker2d experiment, done with seeds: classical vs quantum SAC at equal env steps.

  python experiments/paper_walker2d.py                                 # 1M steps, 5 seeds per method
  python experiments/paper_walker2d.py --steps 200000 --seeds 3 --name walker2d-short
  python experiments/paper_walker2d.py --methods quantum -- --circuit-lr 1e-2   # extra sweep flags after --
  python experiments/paper_walker2d.py --report-only --name walker2d-1m     # the committed study's report
  python experiments/paper_walker2d.py --report-only --gifs --name walker2d-1m    # render the GIFs here

Each method is one `python -m qdrl_jax.sweep` program (all seeds vmapped), trained for the same
env-step budget with the same SAC settings; only the actor differs (the paper's 17-qubit,
2-layer re-uploading circuit vs the (256, 256) MLP). Deterministic evaluation runs on separate
envs every --eval-every chunks. Each sweep writes experiments/results/<name>/raw/<method>/
(sweep.json, summary.json, and per member config.json, params.json, metrics.jsonl,
episodes.csv, policy.msgpack and policy_best.msgpack, which a study commits for --report-only and
eval_gymnasium.py; its checkpoints/ and tb/ are git-ignored), the exact commands go to
commands.txt, and experiments/report.py then writes REPORT.md, report.json and the figures into
experiments/results/<name>/ (GIFs named <method>.gif placed there are embedded).
"""

from __future__ import annotations

import json
import os
import shlex
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path[:0] = [ROOT, HERE]

from qdrl_jax.flags import UsageError  # noqa: E402

# Each method is one sweep: its name (the results' raw/<name>/ and the report's label) and flags.
METHODS = {"classical": ["--no-quantum"], "quantum": ["--quantum"]}
# --quick: a CPU smoke test of the whole pipeline (minutes, mostly compilation), not an experiment:
# these sweep flags, and QUICK_BUDGET where --steps and --seeds are not given.
QUICK = ["--num-envs", "4", "--batch-size", "16", "--updates-per-step", "1", "--learning-starts", "64",
         "--buffer-size", "1024", "--steps-per-chunk", "8", "--hidden", "32,32", "--episode-length", "50"]
QUICK_BUDGET = {"steps": 600, "seeds": 2}


def check_args(args, methods: dict) -> list[str]:
    """The chosen methods, or UsageError."""
    if not args.name or args.name in (".", "..") or os.sep in args.name or (os.altsep and os.altsep in args.name):
        raise UsageError(f"--name {args.name!r}: give a directory name under experiments/results/, without a path")
    chosen = [m for m in args.methods.split(",") if m.strip()]
    unknown = sorted(set(chosen) - set(methods))
    if not chosen or unknown:
        raise UsageError(f"--methods {args.methods!r}: choose from {', '.join(methods)}")
    if len(set(chosen)) < len(chosen):
        raise UsageError(f"--methods {args.methods!r} names a method twice")
    rel = os.path.join("experiments", "results", args.name)
    if args.report_only and not os.path.isdir(os.path.join(rel, "raw")):
        raise UsageError(f"--report-only: {rel} holds no study (no raw/); train it first, without --report-only")
    if not args.report_only:
        taken = [m for m in chosen if os.path.exists(os.path.join(rel, "raw", m))]
        if taken:
            raise UsageError(f"{rel} already holds {', '.join(taken)}; choose another --name, or --report-only")
    return chosen


def check_sweeps(env: str, chosen: list[str], methods: dict, args, extra: list[str], rel: str, prog: str) -> dict:
    """{method: its sweep's argv}, each parsed and its grid validated as the sweep does before it
    compiles, so that flags one method refuses stop the study before any method trains."""
    from qdrl_jax import sweep_cli
    from qdrl_jax.sweep import SweepError

    argvs = {}
    for method in chosen:
        argvs[method] = sweep_argv(env, methods[method], args, extra, os.path.join(rel, "raw", method))
        try:
            # argparse's errors exit 2 in one line, naming the script and the method
            sweep_cli.parse_args(argvs[method], prog=f"{prog} ({method}'s sweep)")
        except SweepError as err:
            raise UsageError(f"{method}: {err}") from None
    return argvs


def sweep_argv(env: str, flags: list[str], args, extra: list[str], out: str) -> list[str]:
    argv = ["--env", env, *flags, "--seeds", str(args.seeds),
            "--seed", str(args.first_seed), "--total-steps", str(args.steps), "--eval-every", str(args.eval_every),
            "--eval-episodes", str(args.eval_episodes), "--out", out]
    if args.num_envs:
        argv += ["--num-envs", str(args.num_envs)]
    return argv + (QUICK if args.quick else []) + extra


def run_paper(env: str, argv=None, script: str = "paper_walker2d.py", default_steps: int = 1_000_000,
              methods: dict[str, list[str]] = METHODS, name: str | None = None,
              title: str = "classical vs quantum SAC", report_args: tuple = (), description: str | None = None) -> int:
    from qdrl_jax.flags import Parser, count, positive_int, refuse

    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    parser = Parser(description=description or __doc__.split("\n\n")[0].replace("Walker2d", env))
    parser.add_argument("--name", default=name or env, help=f"results/<name> directory (default: {name or env})")
    parser.add_argument("--steps", type=positive_int, default=None,
                        help=f"env steps per seed, summed over envs (default: {default_steps:,}; "
                             f"with --quick {QUICK_BUDGET['steps']:,})")
    parser.add_argument("--seeds", type=positive_int, default=None,
                        help=f"seeds per method (default: 5; with --quick {QUICK_BUDGET['seeds']})")
    parser.add_argument("--first-seed", type=int, default=0, help="the first seed (default: 0)")
    parser.add_argument("--eval-every", type=count, default=12,
                        help="chunks between deterministic evaluations (default: 12; 0: only at the end)")
    parser.add_argument("--eval-episodes", type=positive_int, default=8, help="episodes per evaluation (default: 8)")
    parser.add_argument("--num-envs", type=positive_int, default=None, help="parallel envs per seed (default: env's)")
    parser.add_argument("--methods", default=",".join(methods), help=f"comma list of {', '.join(methods)}")
    parser.add_argument("--report-only", action="store_true", help="only regenerate the report from the logs")
    parser.add_argument("--gifs", action="store_true",
                        help="with --report-only: first render each method's best seed (from its checkpoint or "
                             "policy.msgpack, e.g. on a machine with OpenGL after training on one without)")
    parser.add_argument("--quick", action="store_true", help="tiny nets, envs and episodes: a CPU smoke test")
    args = parser.parse_args(argv)
    for key, value in QUICK_BUDGET.items():
        if getattr(args, key) is None:
            setattr(args, key, value if args.quick else {"steps": default_steps, "seeds": 5}[key])
    os.chdir(ROOT)  # paths in the logged commands are relative to the repository root
    rel = os.path.join("experiments", "results", args.name)
    try:
        chosen = check_args(args, methods)
        if args.report_only and extra:
            raise UsageError(f"--report-only trains nothing: drop the sweep flags after -- ({shlex.join(extra)})")
        sweeps = {} if args.report_only else check_sweeps(env, chosen, methods, args, extra, rel, parser.prog)
    except UsageError as err:
        return refuse(parser.prog, err)
    os.makedirs(rel, exist_ok=True)
    if sweeps:
        from qdrl_jax import sweep_cli

        header = f"python experiments/{script} " + shlex.join(argv + (["--", *extra] if extra else [])) + "\n"
        for i, (method, s_argv) in enumerate(sweeps.items()):
            command = "python -m qdrl_jax.sweep " + shlex.join(s_argv)
            print(f"== {method}: {command}", flush=True)
            code = sweep_cli.main(s_argv)
            if code:
                for path in (os.path.join(rel, "raw"), rel):  # refused before it wrote a file
                    if os.path.isdir(path) and not os.listdir(path):
                        os.rmdir(path)
                return code
            # Each sweep's command as it ends, so that a later method's failure loses no record of this one.
            with open(os.path.join(rel, "commands.txt"), "a") as f:
                f.write((header if i == 0 else "") + command + "\n")
    if not args.report_only or args.gifs:
        for method in chosen:
            render_best_seed(rel, method)
    import report

    report_args = list(report_args)
    if "--baseline" in report_args:  # a study without the baseline's sweep yet is read without it
        at = report_args.index("--baseline")
        if not os.path.isdir(os.path.join(rel, "raw", report_args[at + 1])):
            print(f"note: no {report_args[at + 1]} sweep in {rel} yet: the report has no baseline", flush=True)
            del report_args[at:at + 2]
    return report.main([rel, "--title", f"{args.name}: {title}", *report_args])


def render_best_seed(rel: str, method: str) -> None:
    """<method>.gif of the member with the best final evaluation, for REPORT.md to embed."""
    summary_path = os.path.join(rel, "raw", method, "summary.json")
    members = json.load(open(summary_path))["members"] if os.path.exists(summary_path) else []
    scored = [m for m in members if isinstance(m.get("final_eval_return"), (int, float))]
    if not scored:
        return
    best = max(scored, key=lambda m: m["final_eval_return"])
    try:
        from qdrl_jax.render import render_run

        render_run(best["dir"], episodes=1, out=os.path.join(rel, f"{method}.gif"), gif_downsample=3)
    except Exception as err:  # rendering needs headless GL; the report stands without the GIF
        print(f"warning: no {method}.gif ({type(err).__name__}: {err}); render later with "
              f"python -m qdrl_jax.render {best['dir']} --out {rel}/{method}.gif", flush=True)


TARGET_RETURN = "3000"  # the report's time to a policy that walks: the README's headline wall-clock figure

if __name__ == "__main__":
    raise SystemExit(run_paper("walker2d", report_args=("--target-return", TARGET_RETURN)))
