"""The tiny training run the tests of findjax.train share (test_train.py, test_train_resume.py), and helpers."""
import json
import os

# small enough to compile once and run in seconds: 4 workspaces, chunks of 50 steps, a tiny learner
TINY = [
    "run.chunks=3", "run.eval_rollouts=1", "run.eval_every=400", "run.checkpoint_every=1",
    "train.num_workspaces=4", "train.chunk_steps=50", "train.min_online=64",
    "train.learner.hidden=[32,32]", "train.learner.batch_size=32", "train.learner.utd=2",
    "train.learner.actor_every=2", "train.offline_capacity=4096",
]
# (an offline buffer of one size for every run here, with demonstrations or without: one chunk program)

# the resume test's killed process runs without the independent evaluation: it traces only the chunk
NO_EVAL = TINY + ["run.eval_rollouts=0", "run.eval_every=0"]

# These tests check a run's plumbing (schedules, files, resume, budgets), not the policy: their evaluations stop
# every episode after EVAL_HORIZON steps, an eighth of the longest time limit (on 2 cores a full-length evaluation
# of 8 episodes took 27 s, most of a tiny run). Full-length episodes of the scripted expert are checked on
# conftest.py's recording (test_demos.py). The evaluator's step count is traced (run.Trainer's eval_horizon), so
# the same compiled program also runs to full length (``trainer.evaluate(..., horizon=max(TIME_LIMIT))``:
# test_train.py's residual-off checkpoints).
EVAL_HORIZON = 50


def make_trainer():
    from findjax.train import run

    return run.Trainer(run.resolve_run("cpu", TINY), 1, eval_horizon=EVAL_HORIZON)


def records(path):
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


# a metrics record's fields that measure time, not the run: left out when two runs' records are compared
CLOCK_FIELDS = ("time", "chunk_s", "compile_s", "env_steps_per_s", "eval_s", "wall_s_process")


def without_clock(recs):
    return [{k: v for k, v in r.items() if k not in CLOCK_FIELDS} for r in recs]


def subprocess_env():
    env = dict(os.environ)  # the parent's XLA flags and compilation cache (conftest.py)
    env["PYTHONUNBUFFERED"] = "1"
    return env


SWEEP_MEMBERS = 4  # the tiny sweeps of test_sweep.py and test_study.py: 2 variants x 2 seeds, one compiled program


def make_sweep_trainer():
    """The tiny run's programs vmapped over SWEEP_MEMBERS members (the same shapes as ``make_trainer``)."""
    from findjax.train import run

    return run.Trainer(run.resolve_run("cpu", TINY), SWEEP_MEMBERS, eval_horizon=EVAL_HORIZON)
