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
_T0_PERF = time.perf_counter()  # the records' wall_s_process count from here too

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
    from findjax.train.config import parse_variants

    return parse_variants(items)


def _cmd_train(args) -> int:
    from findjax.train import run

    if args.fresh and not args.resume:
        raise _UsageError("--fresh goes with --resume (a new run starts fresh anyway)")
    res = run.run(preset=args.preset, overrides=_train_overrides(args), out=args.out,
                  variants=_parse_variants(getattr(args, "variant", None)), resume=args.resume,
                  deadline=None if args.time_budget is None else _T0 + args.time_budget,
                  final_reserve_s=args.final_reserve, fresh=args.fresh, t_origin=_T0_PERF)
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
    last = summary.get("last_eval") or []
    n_last = min(last[0]["episodes"].values()) if last and last[0].get("episodes") else None
    after, how = ((_mean_success(fe["members"]), f"final evaluation, {fe['rollouts_per_task']} episodes per task")
                  if fe else (_mean_success(last), "last evaluation"
                              + (f", {n_last} episode(s) per task: a rough figure" if n_last is not None else "")))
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
                      render=not args.no_render, impl=args.impl)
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
    from findjax.analysis.members import SelectionError
    from findjax.io.runs import RunFolderError

    try:
        if os.path.isdir(args.run):
            rows = table1.study_stats(args.run, variant=args.variant, member=args.member, per_seed=args.per_seed)
            print(table1.format_study(rows, paper=not args.no_paper))
            return 0
        if args.variant is not None or args.member is not None or args.per_seed:
            raise SelectionError(f"{args.run}: --variant, --member and --per-seed select members of a run "
                                 f"folder, not of an .npz of episodes")
        if not os.path.exists(args.run):
            raise RunFolderError(f"{args.run}: no such run folder or .npz file")
        st = table1.stats_from_npz(args.run, args.seconds_per_step)
    except (SelectionError, RunFolderError) as e:
        print(f"findjax stats: {e}", file=sys.stderr)
        return 2
    print(table1.format_table(st, paper=not args.no_paper))
    return 0


def _cmd_plot(args) -> int:
    from findjax.analysis import figures
    from findjax.analysis.members import SelectionError
    from findjax.io.runs import RunFolderError, jsonable, load_run

    try:
        run = load_run(args.run)
        paths = figures.plot_run(run, args.out, member=args.member, variant=args.variant)
    except (SelectionError, RunFolderError) as e:
        print(f"findjax plot: {e}", file=sys.stderr)
        return 2
    for p in paths:
        print(p)
    print(json.dumps(jsonable(figures.final_table(run, args.variant)), indent=1, allow_nan=False))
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
    local = None
    if args.local_servers and not args.sim:
        raise SystemExit("findjax robot: --local-servers needs --sim (the stand-ins read the simulator)")
    if args.local_servers:
        args.convention = "ee_pose"  # the base-policy stand-in commands end-effector poses
    elif not args.vlm_model:
        raise SystemExit("findjax robot: --vlm-model is required (or --sim --local-servers)")
    if args.sim:
        from findjax.robot.sim_robot import SimRobot

        robot = SimRobot(convention=args.convention, seed=args.seed, image_size=(args.image_size, args.image_size))
        if args.local_servers:
            from findjax.robot.local_servers import start_local_servers

            local = start_local_servers(robot, seed=args.seed)
            args.policy_url, args.vlm_base_url = local[0].uri, local[1].base_url
            args.vlm_model = args.vlm_model or local[1].model
            os.environ.setdefault(args.vlm_api_key_env, "local")  # the stand-in takes any key
            print(f"local stand-ins: pi0.5 = the base policy at {args.policy_url}, VLM = the oracle at "
                  f"{args.vlm_base_url}", flush=True)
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
                                     auto_recover=args.auto_recover, record_images=not args.no_images,
                                     checkpoint_every=args.checkpoint_every, policy_outage_s=args.policy_outage,
                                     wait_for_person_s=args.wait_for_person)
    try:
        summary = robot_loop.run_robot(robot, agent, client, args.out, args.episodes, config=cfg, channel=channel,
                                       seed=args.seed, async_config=AsyncConfig(max_ahead=args.max_ahead),
                                       min_replay=args.min_replay, resume=args.resume, learner_mode=args.learner)
    except FileExistsError as err:
        raise SystemExit(f"findjax robot: {err}") from None
    except (robot_loop.NeedsPerson, robot_loop.PolicyServerLost) as err:
        step = robot_loop.NEXT_STEP[type(err).__name__]
        raise SystemExit(f"findjax robot: {type(err).__name__}: {err}\n{step}") from None
    finally:
        for srv in local or ():
            srv.close()
    summary.pop("records", None)
    print(json.dumps(robot_loop._jsonable(summary), indent=1))
    return 130 if summary.get("interrupted") else 0


def _robot_args(p) -> None:
    p.add_argument("--policy-url", default="ws://127.0.0.1:8000", help="openpi policy server (ws://host:port)")
    p.add_argument("--policy-api-key-env", default="OPENPI_API_KEY", help="env var with the server's key, if any")
    p.add_argument("--vlm-base-url", default=None, help="OpenAI-compatible endpoint (default: the SDK's)")
    p.add_argument("--vlm-model", default=None, help="the VLM's model name at that endpoint (required unless "
                                                     "--local-servers)")
    p.add_argument("--vlm-api-key-env", default="OPENAI_API_KEY", help="env var with the VLM endpoint's key")
    p.add_argument("--local-servers", action="store_true",
                   help="--sim: start local stand-ins on 127.0.0.1 (pi0.5 = findjax's base policy over openpi's "
                        "protocol, VLM = the oracle judge behind an OpenAI-compatible API) instead of "
                        "--policy-url / --vlm-base-url; implies --convention ee_pose")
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
    p.add_argument("--learner", choices=("process", "thread"), default="process",
                   help="where the residual learner runs: its own process (the collector keeps its control "
                        "rate; BENCHMARKS.md, the robot loop) or a thread of this process")
    p.add_argument("--auto-recover", action="store_true", help="--sim: re-lay out the scene when nothing is feasible")
    p.add_argument("--commands", default=None, help="also read commands appended to this file")
    p.add_argument("--no-stdin", action="store_true", help="do not read commands from stdin")
    p.add_argument("--seed", type=int, default=0, help="seed of the learner and the SimRobot")
    p.add_argument("--out", default="runs/robot", help="run folder")
    p.add_argument("--resume", action="store_true",
                   help="go on with the run in --out from its checkpoints (--episodes counts the episodes in all)")
    p.add_argument("--checkpoint-every", type=int, default=10,
                   help="episodes between learner checkpoints (parameters, optimizer, the whole replay); every "
                        "episode's own state and transitions are saved after it, so a kill loses no episode")
    p.add_argument("--policy-outage", type=float, default=300.0,
                   help="seconds without an answer from the policy server before the run stops (checkpointed)")
    p.add_argument("--wait-for-person", type=float, default=1800.0,
                   help="seconds to wait for a person (resume after an intervention, pause, nothing feasible) "
                        "before the run stops (checkpointed)")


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
                          "~/.cache/findjax/jax), which spares a second run of the same shapes XLA's compile")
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
                         "--variant no_gate:hparams.gate_on=0 (only hparams.* and loop.* may differ; names are "
                         "unique, letters, digits and _ . + -; list values keep their commas: x=[0,1])")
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
    r.add_argument("--impl", choices=("jax", "warp"), default="jax", help="MJX implementation (warp: needs warp-lang)")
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

    s = sub.add_parser("stats", help="autonomy statistics (the paper's Table 1) of a run, per variant and seed",
                       description="Table 1 of a run folder: one line per variant, its seeds pooled (every "
                                   "seed's workspaces; the ratio's spread over seeds beside it), or per seed "
                                   "with --per-seed or --member; the paper's line last. Or of an .npz of "
                                   "per-episode arrays.")
    s.add_argument("run", help="a run folder, or an .npz of per-episode arrays (intervention, category, workspace, "
                               "episode_index, steps, start_time, end_time)")
    s.add_argument("--variant", action="append", default=None, metavar="NAME",
                   help="run folder: only this variant (repeatable)")
    s.add_argument("--member", type=int, action="append", default=None, metavar="N",
                   help="run folder: only member N (a line per member; repeatable)")
    s.add_argument("--per-seed", action="store_true", help="run folder: a line per seed instead of pooling them")
    s.add_argument("--seconds-per-step", type=float, default=None,
                   help=".npz: control period, for time without timestamps (a run folder has its own)")
    s.add_argument("--no-paper", action="store_true", help="leave out the paper's numbers")
    s.set_defaults(fn=_cmd_stats)

    pl = sub.add_parser("plot", help="the paper's figures (learning curves, task sampling, per task) of a run",
                        description="Learning curves per variant (mean over seeds, 95 % interval, each seed "
                                    "thin); task sampling and per-task curves per variant (seeds pooled) or for "
                                    "one --member; every panel named by variant and seed.")
    pl.add_argument("run", help="a run folder")
    pl.add_argument("--out", default=None, help="figure folder (default: RUN/figures)")
    pl.add_argument("--member", type=int, default=None, metavar="N",
                    help="task sampling and per-task figures of member N alone (default: per variant)")
    pl.add_argument("--variant", action="append", default=None, metavar="NAME",
                    help="only this variant in every figure (repeatable)")
    pl.set_defaults(fn=_cmd_plot)

    rb = sub.add_parser("robot", parents=[sim], help="FIND on a robot: pi0.5 + VLM agent + residual learner (async)",
                        description="FIND's loop on a robot (a real Franka, or --sim for one simulated "
                                    "workspace): pi0.5 over openpi's protocol, a VLM agent over an "
                                    "OpenAI-compatible API, the residual learner in its own process.")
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
    from findjax.sim.workspace import WarpUnavailable
    from findjax.train.config import ConfigError

    return (_UsageError, ConfigError, RunFolderError, CheckpointError, LeRobotFormatError, WarpUnavailable)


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
