"""The ``findjax`` command line: one command, one subcommand per job."""
from __future__ import annotations

import argparse
import json
import sys
import time

_T0 = time.monotonic()  # --time-budget counts from the process's start (imports and compiles included)

import findjax  # noqa: F401  (sets the CPU XLA flag before jax starts)


def _cmd_rollout(args) -> int:
    from findjax.sim import demo

    res = demo.run(num_workspaces=args.workspaces, steps=args.steps, seed=args.seed, out=args.out,
                   render=not args.no_render, impl=args.impl)
    print(json.dumps(res, indent=1))
    return 0


def _train_overrides(args) -> dict:
    from findjax.train.config import merge, parse_overrides

    over: dict = {}
    if args.config:
        with open(args.config) as f:
            over = json.load(f)
        if not isinstance(over, dict):
            raise SystemExit(f"--config {args.config}: a JSON object of sections expected")
    over = merge(over, parse_overrides(args.set))
    for flag, key in (("chunks", "chunks"), ("seeds", "seeds"), ("seed", "seed")):
        v = getattr(args, flag, None)
        if v is not None:
            over = merge(over, {"run": {key: v}})
    return over


def _parse_variants(items) -> dict | None:
    """``name`` or ``name:section.field=value,section.field=value`` -> {name: nested overrides}."""
    from findjax.train.config import parse_overrides

    if not items:
        return None
    out = {}
    for item in items:
        name, _, rest = item.partition(":")
        out[name] = parse_overrides([kv for kv in rest.split(",") if kv]) if rest else {}
    return out


def _cmd_train(args) -> int:
    from findjax.train import run
    from findjax.train.config import ConfigError

    try:
        res = run.run(preset=args.preset, overrides=_train_overrides(args), out=args.out,
                      variants=_parse_variants(getattr(args, "variant", None)), resume=args.resume,
                      deadline=None if args.time_budget is None else _T0 + args.time_budget,
                      final_reserve_s=args.final_reserve)
    except ConfigError as e:
        print(f"findjax {args.cmd}: configuration error: {e}", file=sys.stderr)
        return 2
    res.pop("state", None)
    print(json.dumps({k: res[k] for k in ("run", "chunks_done", "stopped_by_budget", "last_eval", "final_eval",
                                          "wall_s_this_process")}, indent=1))
    return 0


def _cmd_demos(args) -> int:
    from findjax.policy import demos

    return int(demos.main(args.rest) or 0)


def _cmd_stats(args) -> int:
    from findjax.agent import stats

    extra = (["--seconds-per-step", str(args.seconds_per_step)] if args.seconds_per_step else [])
    return stats.main([args.run, "--member", str(args.member)] + extra)


def _cmd_plot(args) -> int:
    from findjax import analysis

    run = analysis.load_run(args.run)
    for p in analysis.plot_run(run, args.out, member=args.member):
        print(p)
    print(json.dumps(analysis.final_table(run), indent=1))
    return 0


def _cmd_eval(args) -> int:
    from findjax.train import run as run_mod

    res = run_mod.evaluate_checkpoint(args.run, step=args.step, rollouts=args.rollouts, seed=args.seed,
                                      overrides=args.set)
    print(json.dumps(res, indent=1))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="findjax", description="FIND in MJX: agentic reset-free residual RL, batched.")
    sub = p.add_subparsers(dest="cmd", required=True)

    def train_args(t, out):
        t.add_argument("--preset", default="cpu", help="cpu (default, minutes on a laptop) or gpu")
        t.add_argument("--config", default=None, help="JSON file of overrides: {section: {field: value}}")
        t.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                       help="override one field, e.g. train.num_workspaces=8, hparams.gate_on=0, loop.eps=0.1, "
                            "run.eval_every=2000 (repeatable)")
        t.add_argument("--chunks", type=int, default=None, help="jitted chunks to run (run.chunks)")
        t.add_argument("--seeds", type=int, default=None, help="seeds, vmapped in one program (run.seeds)")
        t.add_argument("--seed", type=int, default=None, help="first seed (run.seed)")
        t.add_argument("--out", default=out, help="run folder")
        t.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
        t.add_argument("--time-budget", type=float, default=None, metavar="S",
                       help="wall-clock seconds for this process: no chunk starts that would pass it (less "
                            "--final-reserve); the final evaluation still runs and the run stays resumable")
        t.add_argument("--final-reserve", type=float, default=0.0, metavar="S",
                       help="seconds of --time-budget kept for the final evaluation")

    t = sub.add_parser("train", help="FIND training (fused jitted loop); the default is a small CPU run")
    train_args(t, "runs/train")
    t.set_defaults(fn=_cmd_train)

    sw = sub.add_parser("sweep", help="several variants x seeds of traced values in one vmapped training program")
    train_args(sw, "runs/sweep")
    sw.add_argument("--variant", action="append", required=True, metavar="NAME[:SECTION.FIELD=VALUE,...]",
                    help="e.g. --variant full --variant no_curriculum:loop.use_curriculum=0 "
                         "--variant no_gate:hparams.gate_on=0 (only hparams.* and loop.* may differ)")
    sw.set_defaults(fn=_cmd_train)

    r = sub.add_parser("rollout", help="short batched rollout of the workspace: throughput + a rendered clip")
    r.add_argument("--workspaces", type=int, default=8)
    r.add_argument("--steps", type=int, default=150, help="control steps per timed call (20 ms each)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--out", default="runs/rollout")
    r.add_argument("--no-render", action="store_true")
    r.add_argument("--impl", choices=("jax", "warp"), default="jax", help="MJX implementation (warp: needs warp-lang)")
    r.set_defaults(fn=_cmd_rollout)

    d = sub.add_parser("demos", help="record scripted-expert demonstrations as a LeRobot v3.0 dataset",
                       add_help=False)
    d.add_argument("rest", nargs=argparse.REMAINDER, help="see `findjax demos --help`")
    d.set_defaults(fn=_cmd_demos)

    s = sub.add_parser("stats", help="autonomy statistics (the paper's Table 1) of a run")
    s.add_argument("run", help="a run folder, or a run's episodes .npz")
    s.add_argument("--member", type=int, default=0)
    s.add_argument("--seconds-per-step", type=float, default=None)
    s.set_defaults(fn=_cmd_stats)

    pl = sub.add_parser("plot", help="the paper's figures (learning curves, task sampling, per task) of a run")
    pl.add_argument("run", help="a run folder")
    pl.add_argument("--out", default=None, help="figure folder (default: RUN/figures)")
    pl.add_argument("--member", type=int, default=0, help="member for the per-member figures")
    pl.set_defaults(fn=_cmd_plot)

    ev = sub.add_parser("eval", help="independent evaluation of a run's checkpoint (oracle judge, fresh layouts)")
    ev.add_argument("run", help="a run folder")
    ev.add_argument("--step", type=int, default=None, help="checkpoint (chunk) to load; default the latest")
    ev.add_argument("--rollouts", type=int, default=None, help="episodes per task (default: the run's)")
    ev.add_argument("--seed", type=int, default=12345)
    ev.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                    help="evaluate with this traced value instead of the run's, e.g. hparams.gate_on=0 (the same "
                         "parameters without the critic gate) or hparams.residual_scale=0 (the base policy); "
                         "hparams.* and loop.* only (repeatable)")
    ev.set_defaults(fn=_cmd_eval)

    from findjax.adapters import robot_loop, vlm_eval  # light imports: jax starts only when a command runs

    robot_loop.register(sub)
    vlm_eval.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["demos"]:  # its own parser (findjax.policy.demos.main) takes every option
        from findjax.policy import demos

        return int(demos.main(argv[1:]) or 0)
    args = build_parser().parse_args(argv)
    return int(args.fn(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
