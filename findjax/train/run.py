"""``findjax train`` / ``findjax sweep``: the host loop around the fused, jitted training chunk.

The run folder it writes is described (and read back) by ``findjax.io.runs``.

Members: every variant (a named set of traced values: hparams and loop params) times every seed runs in ONE vmapped
program, so a 3-variant x 5-seed study is one compiled chunk. Seed i of every variant uses the same key
(``fold_in(PRNGKey(run.seed), i)``): variants are compared on paired seeds. Chunk c's key is
``fold_in(fold_in(seed key, 1), c)`` (init: stream 0, evaluations: stream 2), so a resumed run
(``resume=True``) continues bit-identically on the same machine.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import math
import pathlib
import time
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from findjax import _compile
from findjax.agent import curriculum as C
from findjax.agent.evaluate import make_evaluator, task_rates
from findjax.tasks import CATEGORIES
from findjax.io import runs
from findjax.io.checkpoint import CheckpointManager
from findjax.io.metrics import MetricLogger
from findjax.policy.base import make_base_policy
from findjax.policy.residual import make_residual_policy
from findjax.rl.config import Hparams
from findjax.rl.redq import make_learner
from findjax.sim.features import proprio_from_z
from findjax.sim.workspace import Workspace
from findjax.tasks import NAMES, TIME_LIMIT
from findjax.train.config import ConfigError, Resolved, merge, parse_overrides, resolve, to_jsonable
from findjax.train.encoding import learner_encoder
from findjax.train.fused import check_replay_fits, curriculum_window, make_train, schedule

# key streams of a member, apart from one another: fold_in(seed key, stream), then fold_in(., index)
INIT_STREAM, CHUNK_STREAM, EVAL_STREAM, DEMO_STREAM = 0, 1, 2, 3
EVAL_SEED = 12345  # keys of the final and checkpoint evaluations (seed index j: fold_in(PRNGKey(EVAL_SEED), j))


def _stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def members_of(res: Resolved, variants: Mapping[str, Mapping] | None) -> tuple[list[dict], Hparams, object]:
    """Expand variants x seeds into members and stacked (Hparams, LoopParams) with one row per member.

    A variant is ``{"hparams": {...}, "loop": {...}}`` of traced values only (shapes cannot vary within a program).
    """
    variants = dict(variants or {"default": {}})
    rows, hps, lps = [], [], []
    for name, over in variants.items():
        over = dict(over or {})
        bad = sorted(set(over) - {"hparams", "loop"})
        if bad:
            raise ConfigError(f"variant {name!r}: only hparams.* and loop.* values can differ between members of "
                              f"one run (one compiled program); got {bad}")
        vr = resolve_variant(res, over, name)
        for i in range(res.run.seeds):
            rows.append({"member": len(rows), "variant": name, "seed_index": i, "overrides": over})
            hps.append(vr.hparams)
            lps.append(vr.loop)
    return rows, _stack(hps), _stack(lps)


def resolve_variant(res: Resolved, over: Mapping, name: str) -> Resolved:
    try:
        return resolve(res.preset, merge(res.overrides, over))
    except ConfigError as e:
        raise ConfigError(f"variant {name!r}: {e}") from None


def resolve_run(preset: str = "cpu", overrides: Mapping | Sequence[str] | None = None) -> Resolved:
    """``resolve`` that also accepts ``["section.field=value", ...]`` strings."""
    if overrides is not None and not isinstance(overrides, Mapping):
        overrides = parse_overrides(overrides)
    return resolve(preset, overrides)


def _over_members(f):
    """``f`` over a leading member axis of size one: ``f`` on every argument's only member, its outputs given the
    axis back. The same computation as ``jax.vmap(f)`` on one member, traced without vmap's batching pass, which
    re-traces every equation of the program: tracing tests/tiny_run.py's evaluator went 50.6 -> 23.9 s and its
    chunk 30.4 -> 15.6 s on 2 CPU cores (their XLA compiles, 53-62 s and 72 s, unchanged)."""

    @functools.wraps(f)
    def one(*args):
        out = f(*jax.tree.map(lambda x: x[0], args))
        return jax.tree.map(lambda x: x[None], out)

    return one


class Trainer:
    """The compiled programs of one run (shared by runs of the same static configuration, e.g. in tests)."""

    def __init__(self, res: Resolved, num_members: int, eval_horizon: int | None = None):
        """``eval_horizon`` cuts every independent-evaluation episode at that many steps instead of its task's time
        limit (``findjax.tasks.TIME_LIMIT``, up to 400): for tests of the run's plumbing, where an evaluation
        of full length is most of a tiny run's time. Results of such a trainer are not the policy's success.
        Its evaluator is compiled for the longest time limit with the step count traced, so
        ``evaluate(keys, params, hp, horizon=H)`` runs the same program to another cut (``max(TIME_LIMIT)``: full
        length); without ``eval_horizon`` the evaluation always runs to the time limits."""
        cfg = res.train
        self.cfg, self.run_cfg, self.S, self.eval_horizon = cfg, res.run, num_members, eval_horizon
        self.footprint = check_replay_fits(cfg, num_members)  # before anything is allocated or compiled
        self.ws = ws = Workspace(cfg.sim)
        init, chunk = make_train(cfg, ws)
        over = _over_members if num_members == 1 else jax.vmap
        self.init = jax.jit(over(init))
        self.chunk = jax.jit(over(chunk), donate_argnums=0)
        learner = make_learner(cfg.learner, encoder=learner_encoder(cfg.learner))
        policy = make_residual_policy(learner)
        self.base_policy = base_reset, base_act = make_base_policy(cfg.imperfection)

        def action_fn(a_base, z, task, key, params, hp):  # the deterministic residual policy, gate included
            a, _ = policy.act(params, z, proprio_from_z(z), jnp.maximum(task, 0), a_base, key, hp, False)
            return a

        self.evaluate = None  # run.eval_rollouts = 0: no independent evaluation (nothing traced or compiled)
        if res.run.eval_rollouts > 0:
            evaluate = make_evaluator(ws, base_reset, base_act, res.run.eval_rollouts, action_fn=action_fn)
            if eval_horizon is None:
                full = jax.jit(over(evaluate))

                def run_eval(keys, params, hp, horizon=None):
                    if horizon is not None:
                        raise ValueError("trainer: built without eval_horizon, its evaluation runs to the time "
                                         "limits; horizon cannot be set")
                    return full(keys, params, hp)
            else:
                def evaluate_cut(key, params, hp, steps):
                    return evaluate(key, params, hp, steps=steps)

                cut = jax.jit(over(evaluate_cut))

                def run_eval(keys, params, hp, horizon=None):
                    h = int(eval_horizon if horizon is None else horizon)
                    if not 1 <= h <= max(TIME_LIMIT):
                        raise ValueError(f"trainer: evaluation horizon {h} outside 1..{max(TIME_LIMIT)} steps")
                    return cut(keys, params, hp, jnp.full((num_members,), h, jnp.int32))
            self.evaluate = run_eval
        window = curriculum_window(cfg)
        self.curriculum_from = jax.jit(jax.vmap(
            lambda s, f: C.init_from_outcomes(s, f, num_scopes=cfg.num_workspaces if cfg.per_workspace_history
                                              else 1, window=window)))


def _run_evaluator(tr: Trainer, res: Resolved, num_members: int):
    """The independent evaluator a run uses: none when ``run.eval_rollouts`` is 0, whatever the trainer holds; a
    shared trainer (tests) must have been built for the run's train configuration, members and evaluation size."""
    if tr.cfg != res.train:
        raise ValueError("trainer: built for another train configuration than the run's")
    if tr.S != num_members:
        raise ValueError(f"trainer: built for {tr.S} members, the run has {num_members}")
    if res.run.eval_rollouts == 0:
        return None
    if tr.evaluate is None or tr.run_cfg.eval_rollouts != res.run.eval_rollouts:
        have = 0 if tr.evaluate is None else tr.run_cfg.eval_rollouts
        raise ValueError(f"trainer: its evaluator runs {have} rollouts per task, the run asks "
                         f"run.eval_rollouts={res.run.eval_rollouts}")
    return tr.evaluate


def _flat(rec: Mapping, prefix: str = "") -> dict:
    """Nested dicts -> ``a/b`` keys (the metrics files hold scalars); lists stay (spread by the logger)."""
    out = {}
    for k, v in rec.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flat(v, key + "/"))
        elif v is not None:  # a missing value (no update yet, no episode) is left out
            out[key] = v
    return out




def chunk_episodes(ended: np.ndarray, task: np.ndarray, judged: np.ndarray, oracle: np.ndarray,
                   window: list[int], k: int) -> tuple[dict, list[int]]:
    """One member's episodes that ended in a chunk (arrays [T, W]), for its metrics record.

    An episode without a task (id -1: no task was marked feasible in its start scene, so it only ran out its time
    and led to a recovery) is counted in ``untasked_episodes_this_chunk`` and nowhere else: it is no attempt of a
    task, so, as in the jitted curriculum update and the replay, it enters neither the rolling window (the last
    ``k`` judged outcomes, time-major then workspace order) nor the per-task counts and success.
    Returns (the record's fields, the new window)."""
    t_idx, w_idx = np.nonzero(ended)  # time-major, then workspace index: the curriculum's order
    tasks = task[t_idx, w_idx]
    real = tasks >= 0
    t_idx, w_idx, tasks = t_idx[real], w_idx[real], tasks[real]
    window = (window + [int(judged[t, w] > 0.5) for t, w in zip(t_idx, w_idx)])[-k:]
    n = len(tasks)
    rec = {"episodes_this_chunk": int(n), "untasked_episodes_this_chunk": int((~real).sum()),
           "oracle_success_this_chunk": float(oracle[t_idx, w_idx].mean()) if n else None,
           "tasks_sampled": np.bincount(tasks, minlength=len(NAMES)).tolist()}
    return rec, window


def member_keys(seed: int, rows: list[dict]) -> jax.Array:
    """One key per member row (``members_of``): the run's seed folded with the row's seed index, so a seed's
    random streams are the same whichever variant or position it has in a sweep."""
    base = jax.random.PRNGKey(seed)
    return jnp.stack([jax.random.fold_in(base, r["seed_index"]) for r in rows])


def fold_keys(keys, i: int):
    """Every member's key folded with ``i``: a stream (``INIT_STREAM``, ``CHUNK_STREAM``, ...) or a chunk index."""
    return jax.vmap(lambda k: jax.random.fold_in(k, i))(keys)


def _canon(x) -> str:
    """A configuration value as the run folder stores it, for comparing a resumed run's with the stored one."""
    return json.dumps(runs.jsonable(x), sort_keys=True)


def uses_demos(rc) -> bool:
    return bool(rc.demos) or rc.demos_per_task > 0


def prepare_demos(res: Resolved, tr: Trainer, quiet: bool = True) -> tuple[Resolved, object, dict]:
    """The run's demonstrations as one offline replay buffer: read from ``run.demos`` (LeRobot v3.0) or recorded
    by the scripted expert (``run.demos_per_task`` per task, keys from ``run.seed``), base actions relabelled by
    the run's frozen base policy. Returns ``res`` with ``train.offline_capacity`` set (the transitions' count,
    unless the config asks for a buffer larger than 1 itself: then a ring of that size keeping the newest), the
    buffer, and a summary (written to the run folder as demos.json)."""
    from findjax.policy import record as REC
    from findjax.io import demos as DS
    from findjax.policy import relabel as REL
    from findjax.rl import replay as R

    rc, cfg = res.run, res.train
    key = jax.random.fold_in(jax.random.PRNGKey(rc.seed), DEMO_STREAM)
    t0 = time.perf_counter()
    if rc.demos:
        path = pathlib.Path(rc.demos)
        if not (path / "meta" / "info.json").exists():
            raise ConfigError(f"run.demos: {path} is not a LeRobot v3.0 dataset (no meta/info.json)")
        episodes, stats = DS.load_demos(path), None
        source = str(path)
    else:
        n = rc.demos_per_task
        N = 8 * max(1, math.ceil(1.15 * n))  # one round at the expert's ~97 % success, a second if needed
        episodes, stats = REC.record_demos(tr.ws, jax.random.fold_in(key, 0), n, num_workspaces=N,
                                         return_stats=True)
        source = f"scripted expert, {n} per task"
    if not episodes:
        raise ConfigError(f"run.demos: no episodes in {source}")
    count = sum(len(ep["next.done"]) for ep in episodes)
    capacity = cfg.offline_capacity if cfg.offline_capacity > 1 else count
    if tr.cfg.imperfection != cfg.imperfection:
        raise ValueError("prepare_demos: the trainer was built for another base policy (train.imperfection)")
    # the trainer's base policy: its relabelling program compiles once for every run that shares the trainer
    buf = REL.relabel_and_fill(episodes, tr.base_policy, R.init(_transition_spec(cfg), capacity),
                             jax.random.fold_in(key, 1))
    info = {"source": source, "episodes": len(episodes), "transitions": count, "capacity": capacity,
            "per_task": REC.summarize(episodes, stats), "prepare_s": round(time.perf_counter() - t0, 1)}
    if not quiet:
        print(f"demonstrations: {len(episodes)} episodes, {count} transitions ({source}, "
              f"{info['prepare_s']} s)", flush=True)
    return res._replace(train=dataclasses.replace(cfg, offline_capacity=capacity)), buf, info


def _broadcast(tree, n: int):
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), tree)


def _transition_spec(cfg):
    from findjax.rl import replay as R
    from findjax.sim import scene as L

    return R.transition_spec((L.Z_SIZE,), cfg.learner.proprio_dim, cfg.learner.act_dim)


def empty_offline(cfg, n: int):
    """``n`` members' empty offline buffers of ``cfg.offline_capacity`` rows (the shape a checkpoint restores)."""
    from findjax.rl import replay as R

    return _broadcast(R.init(_transition_spec(cfg), cfg.offline_capacity), n)


def compile_notice(preset: str) -> str:
    """The line printed before a run's programs compile: what compiles and about how long it takes."""
    dev = jax.devices()[0]
    if dev.platform == "cpu":
        took = ("about 3-4 minutes for the cpu preset on a 2-core CPU" if preset == "cpu"
                else "many minutes on a CPU")
    else:
        took = f"about 3 minutes on one {getattr(dev, 'device_kind', dev.platform)}"
    return (f"compiling the training programs (init, chunk, evaluation): {took} the first time; a later run of "
            f"the same shapes skips XLA's compile through the compilation cache (tracing still runs)")


def run(
    preset: str = "cpu",
    overrides: Mapping | Sequence[str] | None = None,
    out: str = "runs/train",
    variants: Mapping[str, Mapping] | None = None,
    resume: bool = False,
    quiet: bool = False,
    trainer: Trainer | None = None,
    stop_after_chunks: int | None = None,
    deadline: float | None = None,
    final_reserve_s: float = 0.0,
    t_origin: float | None = None,
    fresh: bool = False,
) -> dict:
    """Run (or resume) a training run into the folder ``out``; returns the summary.

    ``trainer``: compiled programs to reuse (tests share one between runs); it must have been built for this
    run's train configuration, members and ``run.eval_rollouts``, else ValueError before anything is written.
    ``stop_after_chunks`` stops early after that many chunks of this call (tests); the run stays resumable.
    ``deadline``: a ``time.monotonic()`` value (the command line sets it from ``--time-budget`` when it starts);
    no chunk starts that would end, with its evaluation if one is due, later than ``deadline - final_reserve_s``,
    judged by the last chunk's and evaluation's durations (host work included; so at least two chunks run, the
    first one's time being mostly its compile). A run stopped so is checkpointed
    and resumable, and its final evaluation (``run.final_eval_rollouts``) still runs, labelled with the online
    steps reached (``summary["stopped_by_budget"]``).
    ``t_origin``: a ``time.perf_counter()`` value the records' ``wall_s_process`` count from (default: this call's
    start; the study passes its process's start, so imports and compiles count).
    ``resume``: continue from the newest readable checkpoint (unreadable newer ones are skipped and named); a
    finished run is left as it was and its summary returned. Without a usable checkpoint it stops with
    ConfigError, unless ``fresh`` (then the run starts again from step 0).
    """
    t_process = time.perf_counter() if t_origin is None else t_origin  # wall-clock: compiles included
    res = resolve_run(preset, overrides)
    rows, hp, lp = members_of(res, variants)
    tr = trainer or Trainer(res, len(rows))
    evaluate = _run_evaluator(tr, res, len(rows))  # before anything is written
    outdir = pathlib.Path(out)
    cfg_path = outdir / runs.CONFIG
    ckpts = CheckpointManager(outdir / runs.CHECKPOINTS, keep=res.run.keep_checkpoints)
    latest = ckpts.latest()
    if not resume and (ckpts.steps() or (outdir / runs.METRICS).exists()):
        raise ConfigError(f"{outdir} already holds a run; pass resume=True (--resume) or a new --out")
    if resume and not cfg_path.exists():
        raise ConfigError(f"resume: {cfg_path} not found (nothing to resume)")
    if resume and latest is None and not fresh:
        found = ckpts.steps()
        what = (f"none of its {len(found)} checkpoint file(s) can be read" if found else "it holds no checkpoint")
        raise ConfigError(f"resume: {ckpts.directory}: {what}; pass --fresh (fresh=True) to start the run "
                          f"again from step 0")
    offline, demo_info = None, None
    if uses_demos(res.run):
        if resume and latest is not None and cfg_path.exists():
            # the buffer comes back from the checkpoint; only its size is needed
            old_train = runs.read_config(outdir)["train"]
            res = res._replace(train=dataclasses.replace(res.train, offline_capacity=old_train["offline_capacity"]))
        else:  # a new run, or one killed before its first checkpoint: (again) the same, deterministic buffer
            res, offline, demo_info = prepare_demos(res, tr, quiet)
            offline = _broadcast(offline, len(rows))
    rc, cfg, S, W = res.run, res.train, len(rows), res.train.num_workspaces
    conventions = {
        "online_step": "one transition of one workspace (the paper's unit on one robot)",
        "online_steps_per_vectorised_step": W,
        "online_steps_per_chunk": W * cfg.chunk_steps,
        "critic_updates_per_vectorised_step": cfg.learner.utd / cfg.update_every,
        "critic_updates_per_transition": cfg.learner.utd / (cfg.update_every * W),
        "schedule": schedule(cfg),
        "replay_footprint": check_replay_fits(cfg, S),  # the offline buffer sized by the demonstrations
        "members": "variants x seeds, vmapped in one program; metrics and evals are per member",
    }
    dev = jax.devices()[0]
    config = {"device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}", "preset": preset,
              "overrides": to_jsonable(res.overrides), "run": to_jsonable(rc), "train": to_jsonable(cfg),
              "members": rows,
              "hparams": [{k: float(v[i]) for k, v in hp._asdict().items()} for i in range(S)],
              "loop_params": [{k: float(v[i]) for k, v in lp._asdict().items()} for i in range(S)],
              "conventions": conventions}
    if resume:
        old = runs.read_config(outdir)
        diff = sorted(k for k in config if k != "device"
                      and _canon(old.get(k)) != _canon(config[k]))
        if diff:
            raise ConfigError(f"resume: the configuration differs from the run's config.json in {diff}")
    outdir.mkdir(parents=True, exist_ok=True)
    if not resume:
        runs.write_json(outdir, runs.CONFIG, config)
    if demo_info is not None:
        runs.write_json(outdir, runs.DEMOS, demo_info)

    keys = member_keys(rc.seed, rows)
    chunk_keys, eval_keys = fold_keys(keys, CHUNK_STREAM), fold_keys(keys, EVAL_STREAM)
    t_start = time.perf_counter()

    if offline is None:  # no demonstrations, or resuming (the restore fills it): an empty buffer of the run's size,
        offline = empty_offline(cfg, S)  # passed in either way, so runs with and without demos share one init program
    if not quiet:
        print(compile_notice(preset), flush=True)
    state = tr.init(fold_keys(keys, INIT_STREAM), hp, lp, offline)
    start_chunk, windows, evals_done = 0, [[] for _ in range(S)], 0
    if resume and latest is not None:
        restored = ckpts.restore(like={"state": state})  # the newest readable one
        if restored.skipped and not quiet:
            print(f"resume: skipped unreadable checkpoint(s) {', '.join(restored.skipped)}; continuing from "
                  f"{ckpts.path(restored.step).name}", flush=True)
        state = restored.tree["state"]
        start_chunk, windows, evals_done = restored.meta["chunk"], restored.meta["windows"], restored.meta["evals"]
        latest = restored.step
        if start_chunk >= rc.chunks and (outdir / runs.SUMMARY).is_file():
            summary = runs.read_json(outdir, runs.SUMMARY)  # a finished run: left as it was
            if not quiet:
                print(f"resume: {outdir} already finished its {rc.chunks} chunks; nothing to do (its files are "
                      f"unchanged)", flush=True)
            return {**summary, "already_finished": True, "wall_s_this_process": 0.0, "state": state}
    # resuming: drop what a killed process logged after its last checkpoint (everything, if it wrote none)
    resume_step = None if not resume else (start_chunk * W * cfg.chunk_steps if latest is not None else -1)
    metrics_log = MetricLogger(outdir / runs.METRICS, resume_step=resume_step)
    evals_log = MetricLogger(outdir / runs.EVALS, resume_step=resume_step)

    def do_eval(st, index: int, online: int):
        if evaluate is None:
            return None, []
        t0 = time.perf_counter()
        r = evaluate(fold_keys(eval_keys, index), st.learner.params, hp)
        rates, counts = task_rates(r.success, r.feasible)  # [S, 8]
        dt = time.perf_counter() - t0
        recs = []
        for i in range(S):
            rate, n = rates[i], counts[i]
            rec = {"member": i, "variant": rows[i]["variant"], "seed_index": rows[i]["seed_index"],
                   "eval_index": index, "online_steps": online, "mean_success": float(rate.mean()),
                   "success": {NAMES[t]: float(rate[t]) for t in range(8)},
                   "episodes": {NAMES[t]: int(n[t]) for t in range(8)}, "eval_s": round(dt, 2),
                   "wall_s_process": round(time.perf_counter() - t_process, 2)}
            evals_log.log(online, _flat(rec))
            recs.append(rec)
        return r, recs

    last_eval = []
    if start_chunk == 0:
        r0, last_eval = do_eval(state, 0, 0)
        evals_done = 1
        if rc.init_curriculum_from_eval and r0 is not None:
            curr = tr.curriculum_from(jnp.asarray(r0.success, jnp.float32), r0.feasible)
            state = state._replace(loop=state.loop._replace(curriculum=curr))
        if not quiet and last_eval:
            print(f"eval 0 (base policy): mean success {np.mean([e['mean_success'] for e in last_eval]):.3f}",
                  flush=True)

    rec_last, done_here, stopped_by_budget = [], 0, False
    k_roll = curriculum_window(cfg)  # the rolling success: the last K judged outcomes, the curriculum's K
    last_chunk_s = last_eval_s = 0.0
    for c in range(start_chunk, rc.chunks):
        if deadline is not None and done_here > 1:  # the first chunk's time includes its compile
            online_next = (c + 1) * W * cfg.chunk_steps
            due_next = rc.eval_every > 0 and online_next // rc.eval_every > (c * W * cfg.chunk_steps) // rc.eval_every
            need = last_chunk_s + (last_eval_s if due_next or c + 1 == rc.chunks else 0.0)
            if time.monotonic() + need > deadline - final_reserve_s:
                stopped_by_budget = True
                if not (rc.checkpoint_every and c % rc.checkpoint_every == 0):  # else just saved at chunk c
                    ckpts.save(c, {"state": state}, {"chunk": c, "windows": windows, "evals": evals_done})
                break
        tc, compile0 = time.perf_counter(), _compile.seconds()
        state, m = tr.chunk(state, fold_keys(chunk_keys, c), hp, lp)
        # one transfer per chunk: the chunk's metrics and the counters the log reads
        m, h = jax.device_get((m, dict(
            env_steps=state.env_steps, updates=state.updates, critic_steps=state.learner.step,
            inserted=state.online.inserted, episodes=state.loop.episodes.sum(-1),
            replay=state.online.size, refused=state.online.refused, interv=state.loop.interventions.sum(1),
            p_task=C.success_rate(state.loop.curriculum))))  # p_task [S, scopes, 8], interv [S, 4]
        compile_s = _compile.seconds() - compile0  # tracing / compiling this call, not running it
        dt = max(time.perf_counter() - tc - compile_s, 1e-9)
        online = (c + 1) * W * cfg.chunk_steps
        ended, judged, oracle, task = (np.asarray(m[k]) for k in ("ended", "reward", "success", "task"))
        p_task, interv = h["p_task"], h["interv"]
        rec_last = []
        for i in range(S):
            ep, windows[i] = chunk_episodes(ended[i], task[i], judged[i], oracle[i], windows[i], k_roll)
            upd = np.asarray(m["updated"][i])
            lm = {k: (float(np.asarray(v[i])[upd].mean()) if upd.any() else None) for k, v in m["learner"].items()}
            rec = {"member": i, "variant": rows[i]["variant"], "seed_index": rows[i]["seed_index"], "chunk": c,
                   "online_steps": online, "vectorised_steps": int(h["env_steps"][i]),
                   "critic_updates": int(h["updates"][i]) * cfg.learner.utd,
                   # rows sampled by the learner (offline + online) per online transition inserted, so far
                   "rows_sampled": int(h["critic_steps"][i]) * cfg.learner.batch_size,
                   "online_inserted": int(h["inserted"][i]),
                   "replay_ratio_so_far": (int(h["critic_steps"][i]) * cfg.learner.batch_size
                                           / max(int(h["inserted"][i]), 1)),
                   "wall_s_process": round(time.perf_counter() - t_process, 2),
                   "episodes": int(h["episodes"][i]),
                   **ep,
                   "rolling_success": float(np.mean(windows[i])) if windows[i] else None,
                   "curriculum_p": {NAMES[t]: float(p_task[i, 0, t]) for t in range(8)},
                   "interventions": {CATEGORIES[k]: int(interv[i, k]) for k in range(4)},
                   "online_replay": int(h["replay"][i]), "refused_transitions": int(h["refused"][i]),
                   "residual_norm": float(np.asarray(m["residual_norm"][i]).mean()),
                   "gate_open": float(np.asarray(m["gate_open"][i]).mean()), "learner": lm,
                   "chunk_s": round(dt, 3), "compile_s": round(compile_s, 3),
                   "env_steps_per_s": round(S * cfg.chunk_steps * W / dt, 1)}
            metrics_log.log(online, _flat(rec))
            rec_last.append(rec)
        runs.save_episodes(outdir, c, m, c * cfg.chunk_steps)
        prev = c * W * cfg.chunk_steps
        due = rc.eval_every > 0 and online // rc.eval_every > prev // rc.eval_every
        if due or c + 1 == rc.chunks:
            te = time.perf_counter()
            _, last_eval = do_eval(state, evals_done, online)
            evals_done += 1
            last_eval_s = time.perf_counter() - te
        last_chunk_s = time.perf_counter() - tc - compile_s - (last_eval_s if due or c + 1 == rc.chunks else 0.0)
        if not quiet:
            rs = [r["rolling_success"] for r in rec_last if r["rolling_success"] is not None]
            ev = (f"  eval {np.mean([e['mean_success'] for e in last_eval]):.3f}"
                  if (due or c + 1 == rc.chunks) and last_eval else "")
            print(f"chunk {c + 1}/{rc.chunks}  online steps {online}  episodes {rec_last[0]['episodes']}  "
                  f"rolling success {np.mean(rs) if rs else float('nan'):.3f}{ev}  "
                  f"{rec_last[0]['env_steps_per_s']:.0f} env-steps/s ({dt:.1f} s"
                  f"{f', + {compile_s:.0f} s compiling' if compile_s >= 1 else ''})", flush=True)
        if (rc.checkpoint_every and (c + 1) % rc.checkpoint_every == 0) or c + 1 == rc.chunks:
            ckpts.save(c + 1, {"state": state}, {"chunk": c + 1, "windows": windows, "evals": evals_done})
        done_here += 1
        if stop_after_chunks is not None and done_here >= stop_after_chunks:
            break
    metrics_log.close()
    evals_log.close()
    final_eval = None
    chunks_done = start_chunk + done_here
    if (chunks_done == rc.chunks or stopped_by_budget) and rc.final_eval_rollouts > 0 and done_here > 0:
        t0 = time.perf_counter()
        same = tr if rc.final_eval_rollouts == rc.eval_rollouts else None  # the run's evaluator has that size
        members = evaluate_members(res, rows, hp, state.learner.params, rc.final_eval_rollouts, trainer=same)
        final_eval = {"rollouts_per_task": rc.final_eval_rollouts, "seed": EVAL_SEED,
                      "online_steps": chunks_done * W * cfg.chunk_steps, "chunks_done": chunks_done,
                      "chunks_planned": rc.chunks, "eval_s": round(time.perf_counter() - t0, 1),
                      "members": members}
        runs.write_json(outdir, runs.FINAL_EVAL, final_eval)
        if not quiet:
            print(f"final evaluation ({rc.final_eval_rollouts} per task, {final_eval['eval_s']} s): mean success "
                  f"{np.mean([m['mean_success'] for m in members]):.3f}", flush=True)
    summary = {"run": str(outdir), "chunks_done": chunks_done, "stopped_by_budget": stopped_by_budget,
               "members": rows, "last_metrics": rec_last, "last_eval": last_eval, "final_eval": final_eval,
               "wall_s_this_process": round(time.perf_counter() - t_start, 1), "conventions": conventions}
    runs.write_json(outdir, runs.SUMMARY, summary)
    summary["state"] = state
    return summary


def evaluate_members(res: Resolved, rows: list[dict], hp: Hparams, params, rollouts: int, seed: int = EVAL_SEED,
                     trainer: Trainer | None = None) -> list[dict]:
    """Independent evaluation of every member's policy ``params`` (stacked over members): per-task and mean oracle
    success over ``rollouts`` fresh-layout episodes per task, keys from ``seed`` (a member of seed index j:
    ``fold_in(seed, j)``, so variants are evaluated on the same layouts, as during training).
    Compiles its own evaluator unless ``trainer`` (built with that many rollouts) is given."""
    if trainer is None:
        res = res._replace(run=dataclasses.replace(res.run, eval_rollouts=int(rollouts)))
        trainer = Trainer(res, len(rows))
    r = trainer.evaluate(member_keys(seed, rows), params, hp)
    rates, counts = task_rates(r.success, r.feasible)  # [S, 8]
    return [{**row, "mean_success": float(rates[i].mean()),
             "success": {NAMES[t]: float(rates[i][t]) for t in range(8)},
             "episodes": {NAMES[t]: int(counts[i][t]) for t in range(8)}} for i, row in enumerate(rows)]


def evaluate_checkpoint(run_dir: str, step: int | None = None, rollouts: int | None = None, seed: int = EVAL_SEED,
                        trainer: Trainer | None = None, overrides: Mapping | Sequence[str] | None = None) -> dict:
    """Independent evaluation of a run folder's checkpoint: per member, per-task and mean oracle success over
    ``rollouts`` fresh-layout episodes per task (default: the run's ``eval_rollouts``), keys from ``seed``.

    ``overrides``: traced values to evaluate with instead of the run's, for every member (``{"hparams": {...},
    "loop": {...}}`` or ``["hparams.gate_on=0", ...]``), e.g. the same parameters without the critic gate; checked
    as a run's ``--set`` is."""
    p = runs.require_run(run_dir)
    config = runs.read_config(p)
    over = dict(config["overrides"])
    if rollouts is not None:
        over = {**over, "run": {**over.get("run", {}), "eval_rollouts": int(rollouts)}}
    res = resolve(config["preset"], over)
    extra = {} if overrides is None else dict(overrides) if isinstance(overrides, Mapping) else \
        parse_overrides(overrides)
    bad = sorted(set(extra) - {"hparams", "loop"})
    if bad:
        raise ConfigError(f"evaluate_checkpoint: only hparams.* and loop.* values can be overridden on a "
                          f"checkpoint (the rest set the trained program's shapes); got {bad}")
    variants = {}
    for row in config["members"]:
        variants.setdefault(row["variant"], merge(row["overrides"], extra))
    rows, hp, lp = members_of(res, variants)
    res = res._replace(train=dataclasses.replace(res.train, offline_capacity=config["train"]["offline_capacity"]))
    tr = trainer or Trainer(res, len(rows))
    keys = member_keys(res.run.seed, rows)
    offline = empty_offline(res.train, len(rows))
    like = {"state": jax.eval_shape(tr.init, fold_keys(keys, INIT_STREAM), hp, lp, offline)}
    restored = CheckpointManager(p / runs.CHECKPOINTS, keep=None).restore(step, like=like)
    members = evaluate_members(res, rows, hp, restored.tree["state"].learner.params, res.run.eval_rollouts, seed,
                               trainer=tr)
    out = {"run": str(p), "checkpoint_chunk": restored.step, "rollouts_per_task": res.run.eval_rollouts,
           "seed": seed, "overrides": extra, "members": [{k: m[k] for k in m if k != "episodes"} for m in members]}
    if restored.skipped:
        out["skipped_unreadable_checkpoints"] = list(restored.skipped)
    return out
