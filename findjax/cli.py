"""The ``findjax`` command line: one command, one subcommand per job. Library modules expose functions; every
option and its parsing lives here."""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import time

_T0 = time.monotonic()  # --time-budget counts from the process's start (imports and compiles included)

import findjax  # noqa: F401,E402  (sets the CPU XLA flag before jax starts)


# ---------------------------------------------------------------------------------------------------------------
# train / sweep / eval
# ---------------------------------------------------------------------------------------------------------------
def _train_overrides(args) -> dict:
    from findjax.train.config import merge, parse_overrides

    from findjax.train.config import ConfigError

    over: dict = {}
    if args.config:
        try:
            with open(args.config) as f:
                over = json.load(f)
        except FileNotFoundError:
            raise ConfigError(f"--config {args.config}: no such file") from None
        except (OSError, UnicodeDecodeError) as e:
            raise ConfigError(f"--config {args.config}: cannot be read ({e})") from None
        except json.JSONDecodeError as e:
            raise ConfigError(f"--config {args.config}: not valid JSON (line {e.lineno}, column {e.colno}: "
                              f"{e.msg}); expected {{\"section\": {{\"field\": value}}}}") from None
        if not isinstance(over, dict):
            raise ConfigError(f"--config {args.config}: a JSON object of sections expected, e.g. "
                              f"{{\"train\": {{\"num_workspaces\": 8}}}}")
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

    if args.fresh and not args.resume:
        raise _UsageError("--fresh goes with --resume (a new run starts fresh anyway)")
    res = run.run(preset=args.preset, overrides=_train_overrides(args), out=args.out,
                  variants=_parse_variants(getattr(args, "variant", None)), resume=args.resume,
                  deadline=None if args.time_budget is None else _T0 + args.time_budget,
                  final_reserve_s=args.final_reserve, fresh=args.fresh)
    res.pop("state", None)
    print(train_summary(res))
    return 0


def _mean_success(records) -> float | None:
    vals = [r["mean_success"] for r in records or [] if r.get("mean_success") is not None]
    return sum(vals) / len(vals) if vals else None


def train_summary(summary: dict) -> str:
    """A few lines for a person at the end of ``findjax train``: success before and after, the run folder, the
    next commands. The whole record stays in the run's summary.json."""
    from findjax.io import runs

    out = summary["run"]
    before = _mean_success([e for e in runs.read_evals(out) if e.get("online_steps") == 0])
    fe = summary.get("final_eval")
    after, how = ((_mean_success(fe["members"]), f"final evaluation, {fe['rollouts_per_task']} episodes per task")
                  if fe else (_mean_success(summary.get("last_eval")), "last evaluation"))
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    steps = (summary.get("last_metrics") or [{}])[0].get("online_steps")
    lines = [f"run folder: {out} ({summary['chunks_done']} chunks"
             + (f", {steps} online steps per member" if steps else "")
             + (", stopped by --time-budget: --resume continues" if summary.get("stopped_by_budget") else "")
             + (", already finished" if summary.get("already_finished") else "") + ")",
             f"mean success over the 8 tasks (oracle judge, fresh layouts): base policy {fmt(before)} -> "
             f"trained {fmt(after)} ({how})",
             "next:",
             f"  findjax plot {out}        the paper's figures (learning curves, task sampling, per task)",
             f"  findjax stats {out}       autonomy statistics (the paper's Table 1)",
             f"  findjax notebook {out}    the analysis notebook on this run",
             f"every figure of the run: {os.path.join(out, 'summary.json')}"]
    return "\n".join(lines)


def _cmd_eval(args) -> int:
    from findjax.train import run as run_mod

    from findjax.io.runs import jsonable

    res = run_mod.evaluate_checkpoint(args.run, step=args.step, rollouts=args.rollouts, seed=args.seed,
                                      overrides=args.set)
    print(json.dumps(jsonable(res), indent=1, allow_nan=False))
    return 0


def _train_args(t, out):
    t.add_argument("--preset", default="cpu", help="cpu (default, minutes on a laptop) or gpu")
    t.add_argument("--config", default=None, help="JSON file of overrides: {section: {field: value}}")
    t.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override one field, e.g. train.num_workspaces=8, hparams.gate_on=0, loop.eps=0.1, "
                        "run.eval_every=2000 (repeatable)")
    t.add_argument("--chunks", type=int, default=None, help="jitted chunks to run (run.chunks)")
    t.add_argument("--seeds", type=int, default=None, help="seeds, vmapped in one program (run.seeds)")
    t.add_argument("--seed", type=int, default=None, help="first seed (run.seed)")
    t.add_argument("--out", default=out, help="run folder")
    t.add_argument("--resume", action="store_true", help="continue the run in --out from its newest readable "
                                                         "checkpoint (a finished run is left as it is)")
    t.add_argument("--fresh", action="store_true", help="with --resume: start the run again from step 0 when no "
                                                        "checkpoint can be read (else --resume stops)")
    t.add_argument("--time-budget", type=float, default=None, metavar="S",
                   help="wall-clock seconds for this process: no chunk starts that would pass it (less "
                        "--final-reserve); the final evaluation still runs and the run stays resumable")
    t.add_argument("--final-reserve", type=float, default=0.0, metavar="S",
                   help="seconds of --time-budget kept for the final evaluation")


# ---------------------------------------------------------------------------------------------------------------
# rollout / demos
# ---------------------------------------------------------------------------------------------------------------
def _cmd_rollout(args) -> int:
    from findjax.sim import rollout

    res = rollout.run(num_workspaces=args.workspaces, steps=args.steps, seed=args.seed, out=args.out,
                      render=not args.no_render)
    print(json.dumps(res, indent=1))
    return 0


def _cmd_demos(args) -> int:
    import jax

    from findjax.io.demos import save_demos
    from findjax.policy.record import record_demos, summarize
    from findjax.sim.workspace import Workspace
    from findjax.tasks import task_id

    if os.path.exists(args.out) and not args.overwrite:
        print(f"findjax demos: {args.out} exists (pass --overwrite to replace it)", file=sys.stderr)
        return 2
    try:
        tasks = None if args.tasks is None else [task_id(s.strip()) for s in args.tasks.split(",") if s.strip()]
    except ValueError as e:
        print(f"findjax demos: --tasks: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    ws = Workspace()
    episodes, stats = record_demos(ws, jax.random.PRNGKey(args.seed), args.episodes_per_task,
                                   num_workspaces=args.num_workspaces, horizon=args.horizon,
                                   keep_failed=args.keep_failed, tasks=tasks, max_rounds=args.max_rounds,
                                   return_stats=True, log=lambda s: print(s, flush=True))
    if not episodes:
        print("findjax demos: no episode kept; nothing written", file=sys.stderr)
        return 1
    save_demos(args.out, episodes, overwrite=args.overwrite)
    print(f"{'task':18s} {'episodes':>8s} {'transitions':>11s} {'mean_len':>8s} {'attempts':>8s} {'success':>7s}")
    for r in summarize(episodes, stats):
        print(f"{r['task']:18s} {r['episodes']:8d} {r['transitions']:11d} {r['mean_length']:8.1f} "
              f"{r.get('attempts', 0):8d} {r.get('success_rate', 0.0):7.3f}")
    print(f"wrote {len(episodes)} episodes, {sum(len(e['next.done']) for e in episodes)} frames to {args.out} "
          f"({time.perf_counter() - t0:.0f} s, {jax.devices()[0]})")
    return 0


# ---------------------------------------------------------------------------------------------------------------
# stats / plot
# ---------------------------------------------------------------------------------------------------------------
def _cmd_stats(args) -> int:
    from findjax.analysis import table1

    if os.path.isdir(args.run):
        st = table1.stats_from_run(args.run, args.member)
    else:
        st = table1.stats_from_npz(args.run, args.seconds_per_step)
    print(table1.format_table(st, paper=not args.no_paper))
    return 0


def _cmd_plot(args) -> int:
    from findjax.analysis import figures
    from findjax.io.runs import jsonable, load_run

    run = load_run(args.run)
    for p in figures.plot_run(run, args.out, member=args.member):
        print(p)
    print(json.dumps(jsonable(figures.final_table(run)), indent=1, allow_nan=False))  # strict JSON: NaN -> null
    return 0


# ---------------------------------------------------------------------------------------------------------------
# robot / vlm-eval / vlm-dataset
# ---------------------------------------------------------------------------------------------------------------
def _cmd_robot(args) -> int:
    import logging

    from findjax.adapters.openpi import DROID_KEY_MAP, OpenPIClient
    from findjax.adapters.vlm import VLMAgent, VLMConfig
    from findjax.robot import loop as robot_loop
    from findjax.robot.learner import AsyncConfig

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.sim:
        from findjax.robot.sim_robot import SimRobot

        robot = SimRobot(convention=args.convention, seed=args.seed, image_size=(args.image_size, args.image_size))
    elif args.franky_ip:
        from findjax.adapters.robot import FrankyRobot, opencv_camera

        cams = dict(c.split("=", 1) for c in args.camera)
        if set(cams) != {"exterior", "wrist"}:
            raise SystemExit("--camera exterior=DEV --camera wrist=DEV are both needed with --franky-ip")
        robot = FrankyRobot(args.franky_ip, {k: opencv_camera(v) for k, v in cams.items()},
                            convention=args.convention)
    else:
        raise SystemExit("findjax robot: pass --sim (SimRobot) or --franky-ip with --camera options")
    key_map = None
    if args.convention == "ee_pose":
        key_map = dict(DROID_KEY_MAP, **{"observation/cartesian_position": "ee_pose"})
    client = OpenPIClient(args.policy_url, port=None, api_key=os.environ.get(args.policy_api_key_env) or None,
                          action_convention=args.convention, open_loop_horizon=args.open_loop_horizon,
                          **({"key_map": key_map} if key_map else {}))
    agent = VLMAgent(VLMConfig(model=args.vlm_model, base_url=args.vlm_base_url, api_key_env=args.vlm_api_key_env,
                               timeout_s=args.vlm_timeout))
    channel = robot_loop.InterventionChannel()
    if args.commands:
        channel.watch_file(args.commands)
    if not args.no_stdin:
        channel.start_stdin()
    print(robot_loop.COMMAND_HELP, flush=True)
    cfg = robot_loop.RobotLoopConfig(max_steps=args.max_steps, obs_mode=args.obs_mode, seed=args.seed,
                                     auto_recover=args.auto_recover, record_images=not args.no_images)
    summary = robot_loop.run_robot(robot, agent, client, args.out, args.episodes, config=cfg, channel=channel,
                                   seed=args.seed, async_config=AsyncConfig(max_ahead=args.max_ahead),
                                   min_replay=args.min_replay)
    summary.pop("records", None)
    print(json.dumps(robot_loop._jsonable(summary), indent=1))
    return 130 if summary.get("interrupted") else 0


def _robot_args(p) -> None:
    p.add_argument("--policy-url", default="ws://127.0.0.1:8000", help="openpi policy server (ws://host:port)")
    p.add_argument("--policy-api-key-env", default="OPENPI_API_KEY", help="env var with the server's key, if any")
    p.add_argument("--vlm-base-url", default=None, help="OpenAI-compatible endpoint (default: the SDK's)")
    p.add_argument("--vlm-model", required=True, help="the VLM's model name at that endpoint")
    p.add_argument("--vlm-api-key-env", default="OPENAI_API_KEY", help="env var with the VLM endpoint's key")
    p.add_argument("--vlm-timeout", type=float, default=30.0, help="seconds per VLM request")
    p.add_argument("--sim", action="store_true", help="run on a SimRobot (one simulated workspace)")
    p.add_argument("--franky-ip", default=None, help="a Franka through franky-control (untested example)")
    p.add_argument("--camera", action="append", default=[], help="NAME=DEVICE for --franky-ip (exterior, wrist)")
    p.add_argument("--convention", choices=("joint_velocity", "ee_pose"), default="joint_velocity",
                   help="action convention of the policy server (DROID pi0.5: joint_velocity)")
    p.add_argument("--open-loop-horizon", type=int, default=8, help="actions of a chunk executed before re-query")
    p.add_argument("--episodes", type=int, default=10, help="episodes to run")
    p.add_argument("--max-steps", type=int, default=300, help="control steps per episode at most")
    p.add_argument("--obs-mode", choices=("proprio", "image"), default="image", help="the learner's observation")
    p.add_argument("--image-size", type=int, default=224, help="--sim: camera size")
    p.add_argument("--no-images", action="store_true", help="leave camera views out of the dataset")
    p.add_argument("--max-ahead", type=int, default=2000, help="env steps the collector may run ahead of the learner")
    p.add_argument("--min-replay", type=int, default=None, help="transitions before the learner starts")
    p.add_argument("--auto-recover", action="store_true", help="--sim: re-lay out the scene when nothing is feasible")
    p.add_argument("--commands", default=None, help="also read commands appended to this file")
    p.add_argument("--no-stdin", action="store_true", help="do not read commands from stdin")
    p.add_argument("--seed", type=int, default=0, help="seed of the learner and the SimRobot")
    p.add_argument("--out", default="runs/robot", help="run folder")


def _cmd_vlm_eval(args) -> int:
    from pathlib import Path

    from findjax.adapters.vlm import VLMAgent, VLMConfig
    from findjax.robot import vlm_eval

    agent = VLMAgent(VLMConfig(model=args.vlm_model, base_url=args.vlm_base_url, api_key_env=args.vlm_api_key_env,
                               timeout_s=args.timeout, max_retries=args.max_retries))
    res = vlm_eval.evaluate(agent, args.set, limit=args.limit, what=args.what)
    res["model"] = args.vlm_model
    print(vlm_eval.format_table(res))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=1), encoding="utf-8")
    return 0


def _cmd_vlm_dataset(args) -> int:
    from findjax.robot import vlm_eval

    man = vlm_eval.make_labelled_set(args.out, scenes=args.scenes, pairs_per_task=args.pairs_per_task,
                                     seed=args.seed, size=(args.size, args.size), overwrite=args.overwrite)
    pos = sum(p["success"] for p in man["pairs"])
    print(f"{args.out}: {len(man['scenes'])} scenes, {len(man['pairs'])} pairs ({pos} successes)")
    return 0


# ---------------------------------------------------------------------------------------------------------------
# the parser
# ---------------------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="findjax", description="FIND in MJX: agentic reset-free residual RL, batched.")
    sub = p.add_subparsers(dest="cmd", required=True)
    sim = argparse.ArgumentParser(add_help=False)  # options of every command that compiles simulator programs
    sim.add_argument("--no-compile-cache", action="store_true",
                     help="do not use JAX's persistent compilation cache ($FINDJAX_CACHE_DIR/jax, default "
                          "~/.cache/findjax/jax), which lets a second run of the same shapes start in seconds")
    sim.add_argument("--show-xla-log", action="store_true",
                     help="show XLA's compile messages on the terminal (default there: written to a log file "
                          "under $FINDJAX_CACHE_DIR/logs)")

    t = sub.add_parser("train", parents=[sim], help="FIND training (fused jitted loop); the default is a small CPU run")
    _train_args(t, "runs/train")
    t.set_defaults(fn=_cmd_train)

    sw = sub.add_parser("sweep", parents=[sim], help="several variants x seeds of traced values in one vmapped training program")
    _train_args(sw, "runs/sweep")
    sw.add_argument("--variant", action="append", required=True, metavar="NAME[:SECTION.FIELD=VALUE,...]",
                    help="e.g. --variant full --variant no_curriculum:loop.use_curriculum=0 "
                         "--variant no_gate:hparams.gate_on=0 (only hparams.* and loop.* may differ)")
    sw.set_defaults(fn=_cmd_train)

    ev = sub.add_parser("eval", parents=[sim], help="independent evaluation of a run's checkpoint (oracle judge, fresh layouts)")
    ev.add_argument("run", help="a run folder")
    ev.add_argument("--step", type=int, default=None, help="checkpoint (chunk) to load; default the latest")
    ev.add_argument("--rollouts", type=int, default=None, help="episodes per task (default: the run's)")
    ev.add_argument("--seed", type=int, default=12345, help="seed of the evaluation layouts")
    ev.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                    help="evaluate with this traced value instead of the run's, e.g. hparams.gate_on=0 (the same "
                         "parameters without the critic gate) or hparams.residual_scale=0 (the base policy); "
                         "hparams.* and loop.* only (repeatable)")
    ev.set_defaults(fn=_cmd_eval)

    r = sub.add_parser("rollout", parents=[sim], help="short batched rollout of the workspace: throughput + a rendered clip")
    r.add_argument("--workspaces", type=int, default=8, help="workspaces stepped at once")
    r.add_argument("--steps", type=int, default=150, help="control steps per timed call (20 ms each)")
    r.add_argument("--seed", type=int, default=0, help="seed of the layouts")
    r.add_argument("--out", default="runs/rollout", help="folder for the clip and frames")
    r.add_argument("--no-render", action="store_true", help="skip the clip (no OpenGL needed)")
    r.set_defaults(fn=_cmd_rollout)

    from findjax.tasks import TIME_LIMIT

    d = sub.add_parser("demos", parents=[sim], help="record scripted-expert demonstrations as a LeRobot v3.0 dataset")
    d.add_argument("--episodes-per-task", type=int, default=50, help="episodes per task (paper: 50)")
    d.add_argument("--out", required=True, help="dataset root directory")
    d.add_argument("--seed", type=int, default=0, help="seed of the layouts")
    d.add_argument("--num-workspaces", type=int, default=64, help="workspaces simulated at once")
    d.add_argument("--horizon", type=int, default=max(TIME_LIMIT), help="control steps per round (50 Hz)")
    d.add_argument("--keep-failed", action="store_true", help="keep episodes the oracle judged failures")
    d.add_argument("--max-rounds", type=int, default=None, help="recording rounds at most")
    d.add_argument("--tasks", default=None, help="comma-separated task names (default: all eight)")
    d.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    d.set_defaults(fn=_cmd_demos)

    s = sub.add_parser("stats", help="autonomy statistics (the paper's Table 1) of a run")
    s.add_argument("run", help="a run folder, or an .npz of per-episode arrays (intervention, category, workspace, "
                               "episode_index, steps, start_time, end_time)")
    s.add_argument("--member", type=int, default=0, help="run folder: which member (variant x seed)")
    s.add_argument("--seconds-per-step", type=float, default=None, help="control period, for time without timestamps")
    s.add_argument("--no-paper", action="store_true", help="leave out the paper's column")
    s.set_defaults(fn=_cmd_stats)

    pl = sub.add_parser("plot", help="the paper's figures (learning curves, task sampling, per task) of a run")
    pl.add_argument("run", help="a run folder")
    pl.add_argument("--out", default=None, help="figure folder (default: RUN/figures)")
    pl.add_argument("--member", type=int, default=0, help="member for the per-member figures")
    pl.set_defaults(fn=_cmd_plot)

    rb = sub.add_parser("robot", parents=[sim], help="FIND on a robot: pi0.5 + VLM agent + residual learner (async)",
                        description="FIND's loop on a robot (a real Franka, or --sim for one simulated "
                                    "workspace): pi0.5 over openpi's protocol, a VLM agent over an "
                                    "OpenAI-compatible API, the residual learner in its own thread.")
    _robot_args(rb)
    rb.set_defaults(fn=_cmd_robot)

    e = sub.add_parser("vlm-eval", help="score a VLM endpoint on a labelled set (the paper's Table 2)")
    e.add_argument("--set", required=True, help="folder with manifest.json (see `findjax vlm-dataset`)")
    e.add_argument("--vlm-model", required=True, help="the VLM's model name at that endpoint")
    e.add_argument("--vlm-base-url", default=None, help="OpenAI-compatible endpoint (default: the SDK's)")
    e.add_argument("--vlm-api-key-env", default="OPENAI_API_KEY", help="env var with the endpoint's key")
    e.add_argument("--timeout", type=float, default=30.0, help="seconds per request")
    e.add_argument("--max-retries", type=int, default=2, help="retries of a failed or invalid answer")
    e.add_argument("--what", choices=("both", "selection", "judge"), default="both", help="which protocol to score")
    e.add_argument("--limit", type=int, default=None, help="first N items of each kind")
    e.add_argument("--out", default=None, help="write the full results (per item) as JSON")
    e.set_defaults(fn=_cmd_vlm_eval)

    vd = sub.add_parser("vlm-dataset", parents=[sim], help="render a labelled VLM set from simulation (oracle labels)")
    vd.add_argument("--out", default="runs/vlm_set", help="output folder")
    vd.add_argument("--scenes", type=int, default=64, help="scenes for the selection protocol")
    vd.add_argument("--pairs-per-task", type=int, default=8, help="(pre, post) pairs per task for the judge protocol")
    vd.add_argument("--size", type=int, default=224, help="image side in pixels")
    vd.add_argument("--seed", type=int, default=0, help="seed of the layouts")
    vd.add_argument("--overwrite", action="store_true", help="replace an existing set at --out")
    vd.set_defaults(fn=_cmd_vlm_dataset)

    nb = sub.add_parser("notebook", help="open the analysis notebook (figures, final table, Table 1) on a run")
    nb.add_argument("run", nargs="?", default="runs/train", help="a run folder (default runs/train)")
    nb.add_argument("--app", choices=("lab", "notebook"), default="lab", help="JupyterLab or the classic notebook")
    nb.add_argument("--dry-run", action="store_true", help="print the command instead of starting it")
    nb.set_defaults(fn=_cmd_notebook)
    return p


# ---------------------------------------------------------------------------------------------------------------
# notebook
# ---------------------------------------------------------------------------------------------------------------
def notebook_path():
    """The analysis notebook of the source checkout (it is not in the wheel), or None."""
    from pathlib import Path

    p = Path(__file__).resolve().parents[1] / "notebooks" / "analysis.ipynb"
    return p if p.is_file() else None


def _cmd_notebook(args) -> int:
    import importlib.util
    import shlex
    import subprocess

    from findjax.io.runs import require_run

    run = require_run(args.run).resolve()
    nb = notebook_path()
    if nb is None:
        raise _UsageError("the analysis notebook ships with the source checkout (notebooks/analysis.ipynb), not "
                          "the wheel: clone the repository and install it with pip install -e .")
    cmd = [sys.executable, "-m", "jupyter", args.app, str(nb)]
    if args.dry_run:
        print(f"FINDJAX_RUN={shlex.quote(str(run))} {shlex.join(cmd)}")
        return 0
    if importlib.util.find_spec("jupyterlab" if args.app == "lab" else "notebook") is None:
        raise _UsageError(f"jupyter {args.app} is not installed: pip install "
                          f"{'jupyterlab' if args.app == 'lab' else 'notebook'} (or pass --app)")
    return subprocess.call(cmd, env={**os.environ, "FINDJAX_RUN": str(run)})


# ---------------------------------------------------------------------------------------------------------------
# errors, the compilation cache, XLA's messages
# ---------------------------------------------------------------------------------------------------------------
class _UsageError(Exception):
    """A mistake on the command line: one line, exit status 2."""


def _user_errors() -> tuple:
    """Errors that name a file or field a user gave: reported as one line, exit status 2."""
    from findjax.io.checkpoint import CheckpointError
    from findjax.io.lerobot import LeRobotFormatError
    from findjax.io.runs import RunFolderError
    from findjax.train.config import ConfigError

    return (_UsageError, ConfigError, RunFolderError, CheckpointError, LeRobotFormatError)


_SIM_COMMANDS = {"train", "sweep", "eval", "rollout", "demos", "robot", "vlm-dataset"}


@contextlib.contextmanager
def native_stderr_to(path):
    """Send what native code (XLA's compile alarms, C++ logs) writes to file descriptor 2 into ``path``, while
    Python's ``sys.stderr`` (findjax's errors, warnings, tracebacks) stays where it was."""
    sys.stderr.flush()
    saved = os.dup(2)
    log = open(path, "a", encoding="utf-8")
    py_stderr = sys.stderr
    sys.stderr = io.TextIOWrapper(os.fdopen(os.dup(saved), "wb", buffering=0), encoding="utf-8",
                                  line_buffering=True, errors="backslashreplace")
    os.dup2(log.fileno(), 2)
    try:
        yield log
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)
        sys.stderr.close()
        sys.stderr = py_stderr
        log.close()


def _quiet_mjx_import(log) -> None:
    """Import MJX with its "Failed to import warp" lines written to ``log`` (findjax runs MJX's jax backend)."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        from mujoco import mjx  # noqa: F401
    if buf.getvalue():
        log.write(buf.getvalue())
        log.flush()


def _log_path(cmd: str):
    from findjax import _compile

    d = _compile.root_dir() / "logs"
    try:
        d.mkdir(parents=True, exist_ok=True)
        old = sorted(d.glob("*.log"), key=lambda p: p.stat().st_mtime)[:-19]  # keep the newest 20
        for p in old:
            p.unlink(missing_ok=True)
    except OSError:
        return None
    return d / f"{time.strftime('%Y%m%d-%H%M%S')}-{cmd}-{os.getpid()}.log"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    with contextlib.ExitStack() as stack:
        if args.cmd in _SIM_COMMANDS:
            if not args.no_compile_cache:
                from findjax import _compile

                _compile.enable_cache()
            # on a terminal, XLA's "Very slow compile?" alarms and MJX's warp notice go to a log file instead
            log_path = _log_path(args.cmd) if sys.stderr.isatty() and not args.show_xla_log else None
            if log_path is not None:
                log = stack.enter_context(native_stderr_to(log_path))
                _quiet_mjx_import(log)
                print(f"(XLA's compile messages: {log_path})", flush=True)
        errors = _user_errors()  # imports the simulator: after MJX's notice is diverted
        try:
            return int(args.fn(args) or 0)
        except errors as e:
            print(f"findjax {args.cmd}: {e}", file=sys.stderr)
            return 2
        except FileNotFoundError as e:  # a path the user gave that is not there
            print(f"findjax {args.cmd}: {e.filename or e}: no such file or folder", file=sys.stderr)
            return 2


if __name__ == "__main__":
    sys.exit(main())
