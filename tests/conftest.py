"""Test-session setup: CPU flags and JAX's persistent compilation cache, shared by every process the tests start."""
import os
import pathlib

_CACHE = os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", str(pathlib.Path(__file__).resolve().parent.parent / ".cache" / "jax")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# The suite's time is mostly XLA:CPU compiling MJX programs, and these tests run each program for a few hundred
# steps: LLVM's optimisation passes cost more than they save. Level 0 keeps the program's semantics; float results
# can differ in the last bits, and contact dynamics amplify that as they do any change to a compiled program (the
# test of the stack or unhang expert, then marked xfail, passed on 3 layouts at level 0 and failed at the default level,
# in one run each). Measured on 2 cores, cold cache: the whole suite 1245 s -> 1042 s; the programs ran ~3x
# slower, an MJX scene's compile went 38 s -> 26 s. Set FINDJAX_TEST_XLA_OPT=1 to test at XLA's default level.
_flags = os.environ.get("XLA_FLAGS", "")
if os.environ.get("FINDJAX_TEST_XLA_OPT") != "1" and "xla_backend_optimization_level" not in _flags:
    os.environ["XLA_FLAGS"] = (_flags + " --xla_backend_optimization_level=0").strip()

import findjax  # noqa: E402,F401  (applies the CPU XLA flag before jax starts)
import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)


# ----------------------------------------------------------------------------- shared simulator programs
import pytest  # noqa: E402

SIM_BATCH = 4  # every simulator test uses this batch size, so the jitted programs below compile once
SIM_CHUNK = 25  # control steps per rollout call (0.5 s); longer rollouts call it repeatedly


class SimPrograms:
    """One Workspace and its jitted batched programs, shared by every test in the session."""

    def __init__(self):
        import jax.numpy as jnp

        from findjax.sim.workspace import Workspace

        self.ws = ws = Workspace()
        self.jnp = jnp
        self.init = jax.jit(jax.vmap(ws.init))
        self.scene_state = jax.jit(jax.vmap(ws.scene_state))

        self.rollout_traces = 0

        def rollout(states, actions):  # actions [T, N, 8]
            self.rollout_traces += 1

            def body(s, a):
                s = jax.vmap(ws.step)(s, a)
                return s, (jax.vmap(ws.scene_state)(s), jax.vmap(ws.ee_pose)(s))

            return jax.lax.scan(body, states, actions)

        self.rollout = jax.jit(rollout)

    def hold(self, states, steps: int):
        """Hold each workspace's last action for ``steps`` control steps (a multiple of SIM_CHUNK)."""
        assert steps % SIM_CHUNK == 0
        for _ in range(steps // SIM_CHUNK):
            acts = self.jnp.broadcast_to(states.last_action, (SIM_CHUNK,) + states.last_action.shape)
            states, (z, ee) = self.rollout(states, acts)
        return states, z

    def drive(self, states, action, steps: int):
        """Send one fixed action per workspace ([N, 8]) for ``steps`` control steps."""
        assert steps % SIM_CHUNK == 0
        acts = self.jnp.broadcast_to(action, (SIM_CHUNK,) + action.shape)
        for _ in range(steps // SIM_CHUNK):
            states, (z, ee) = self.rollout(states, acts)
        return states, z, ee


@pytest.fixture(scope="session")
def sim():
    return SimPrograms()


EXPERT_EPISODES = 3  # per task in the expert recording: 24 workspaces, one round of the longest time limit


@pytest.fixture(scope="session")
def expert_rollouts(sim):
    """The scripted expert on fresh layouts, EXPERT_EPISODES per task (24 workspaces, one jitted program of the
    longest time limit, 400 steps, failures kept), recorded: the episodes (task-major), the recorder's per-task
    stats (attempts, successes, ...) and how many times the recorder was traced for it. test_demos.py checks the
    expert's success on them and the recording; one episode per task (``expert_recording``) are the demonstrations
    of test_demos.py and of the tiny run's test in test_train_resume.py (one recording for all: they run in one
    process, see the scheduling below). The one program of the suite that runs long enough to be compiled at
    XLA's default optimisation level rather than level 0 (2 cores, alone, as an evaluator of the same size:
    compile 24.6 -> 44.3 s, run 42.5 -> 11.3 s)."""
    import warnings

    from findjax.policy import record as REC

    traces0 = REC._TRACES["record"]
    with warnings.catch_warnings():  # one round only: a task whose start went unstable is left short (warned)
        warnings.simplefilter("ignore", RuntimeWarning)
        eps, stats = REC.record_demos(sim.ws, jax.random.PRNGKey(0), EXPERT_EPISODES, num_workspaces=8 * EXPERT_EPISODES,
                                    keep_failed=True, return_stats=True, max_rounds=1,
                                    compiler_options={"xla_backend_optimization_level": 2})
    return eps, stats, REC._TRACES["record"] - traces0


@pytest.fixture(scope="session")
def expert_recording(expert_rollouts):
    """The first recorded episode of each task (``expert_rollouts``), the stats and the trace count."""
    eps, stats, traces = expert_rollouts
    first = {}
    for e in eps:
        first.setdefault(e["task"], e)
    return [e for e in eps if first[e["task"]] is e], stats, traces


@pytest.fixture(scope="session")
def tiny_trainer():
    """The tiny training run's compiled programs (tests/tiny_run.py), one per process: test_train.py,
    test_train_resume.py and test_demos.py run in the same process (see the scheduling below), so its chunk, init,
    evaluator and relabelling program are traced and compiled once for them."""
    from tiny_run import make_trainer

    return make_trainer()


@pytest.fixture(scope="session")
def tiny_sweep_trainer():
    """The tiny run's programs over a sweep of tiny_run.SWEEP_MEMBERS members (tests/tiny_run.py), one per process:
    test_sweep.py and test_study.py run in the same process (see the scheduling below), so its chunk and init are
    traced and compiled once for both."""
    from tiny_run import make_sweep_trainer

    return make_sweep_trainer()


LOOP_WORKSPACES, LOOP_STEPS = 4, 250  # the persistent loop's tests: 4 workspaces for 5 s


class LoopProgram:
    """The persistent loop of LOOP_WORKSPACES workspaces with the perfect scripted base: its jitted init and step,
    shared by test_agent_loop.py and test_loop_switches.py (one process, see the scheduling below). The LoopParams
    and the curriculum are arguments, so every switch's setting runs on the same two compiled programs;
    ``per_workspace_history`` (static: the curriculum's shape) is the one switch that needs programs of its own."""

    def __init__(self, ws, per_workspace_history=False):
        from findjax.agent.loop import make_loop
        from findjax.policy.base import Imperfection, make_base_policy

        reset, act = make_base_policy(Imperfection.perfect())
        self.W = LOOP_WORKSPACES
        self.scopes = self.W if per_workspace_history else 1
        init, step = make_loop(ws, self.W, reset, act, per_workspace_history=per_workspace_history)
        self.init = jax.jit(init)
        self.step = jax.jit(step)

    def run(self, key, params=None, steps=LOOP_STEPS, state=None):
        """``steps`` loop steps from ``init`` (empty histories) or from ``state``: the final state, then
        stacked [steps, W]: the events, the scene after each step, and the state's task and z_pre after it (the
        task a workspace works on and the scene its episode started on)."""
        import numpy as np

        from findjax.agent import curriculum as C
        from findjax.agent.loop import LoopParams

        params = LoopParams() if params is None else params
        k0, k1 = jax.random.split(key)
        st = self.init(k0, params, C.init(self.scopes)) if state is None else state
        evs, posts, tasks, pres = [], [], [], []
        for k in jax.random.split(k1, steps):
            st, ev, (z, a_base, a, z_post) = self.step(st, k, params)
            evs.append(ev), posts.append(z_post), tasks.append(st.task), pres.append(st.z_pre)
        evs, posts, tasks, pres = jax.device_get((evs, posts, tasks, pres))
        ev = jax.tree.map(lambda *a: np.stack(a), *evs)
        return st, ev, np.stack(posts), np.stack(tasks), np.stack(pres)


@pytest.fixture(scope="session")
def loop_program(sim):
    return LoopProgram(sim.ws)


@pytest.fixture(scope="session")
def loop_program_per_workspace(sim):
    """The same loop with one curriculum history per workspace (``per_workspace_history=True``): only its step is
    compiled by the tests (their states come from ``loop_program``'s init, given a history of W scopes)."""
    return LoopProgram(sim.ws, per_workspace_history=True)


# ----------------------------------------------------------------------------- scheduling
# The suite runs in 2 processes (pytest-xdist, --dist loadgroup, pyproject.toml). Every test gets an xdist_group
# mark: its file's name, or for the files below one shared group, so that a group's tests run in one process and
# share its session fixtures' programs and data: test_train_resume.py, test_train.py, test_wiring.py and
# test_demos.py share the tiny run's chunk, init and evaluator (tiny_trainer), the expert recording
# (expert_recording) and the default base policy's relabelling program; test_sweep.py and test_study.py the tiny
# run's 4-member chunk and init (tiny_sweep_trainer); test_agent_loop.py and test_loop_switches.py the loop's init
# and step (loop_program, loop_program_per_workspace). With --no-loadscope-reorder (by default xdist 3.9 hands out
# the groups by their number of tests, most first, which sent the slowest group, with few tests, last to run alone
# at the end), groups go out in the order below: two to each process at the start, then one at a time as they
# finish. So the slowest go first and the quick ones fill in behind them.
_GROUPS = {"test_train_resume.py": "tiny_run", "test_train.py": "tiny_run", "test_demos.py": "tiny_run",
           "test_wiring.py": "tiny_run", "test_sweep.py": "sweep", "test_study.py": "sweep",
           "test_agent_loop.py": "loop", "test_loop_switches.py": "loop"}
_HEAVY_FIRST = ("test_train_resume.py", "test_sharding.py", "test_train.py", "test_sweep.py", "test_study.py",
                "test_wiring.py", "test_demos.py", "test_agent_loop.py", "test_loop_switches.py", "test_expert_eval.py",
                "test_robot_resume.py", "test_rollout_cli.py",
                "test_workspace.py", "test_brax_env.py", "test_redq.py", "test_robot_loop.py", "test_vlm_eval.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_HEAVY_FIRST)}
    items.sort(key=lambda it: rank.get(it.path.name, len(rank)))  # stable: keeps the order within a file
    for it in items:
        it.add_marker(pytest.mark.xdist_group(_GROUPS.get(it.path.name, it.path.name)))


# ----------------------------------------------------------------------------- where the suite's time goes
# FINDJAX_COMPILE_LOG=DIR: every test process writes DIR/<worker>.tsv, one row per jax tracing / lowering /
# compilation message (jax_log_compiles) with the test it happened in, for finding the programs the suite pays for
# (summed per file and listed by scripts/compile_log_summary.py DIR).
_COMPILE_LOG = os.environ.get("FINDJAX_COMPILE_LOG")
_current_test = ["(collection)"]

if _COMPILE_LOG:
    import logging
    import time as _time

    class _CompileLog(logging.Handler):
        def __init__(self, path):
            super().__init__()
            self.f = open(path, "a", buffering=1)

        def emit(self, record):
            msg = record.getMessage().replace("\t", " ").replace("\n", " ")
            if not msg.startswith("Compiling "):
                msg = msg[:400]
            self.f.write(f"{_time.time():.2f}\t{_current_test[0]}\t{msg}\n")

    pathlib.Path(_COMPILE_LOG).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_log_compiles", True)
    _h = _CompileLog(pathlib.Path(_COMPILE_LOG) / f"{os.environ.get('PYTEST_XDIST_WORKER', 'main')}.tsv")
    _h.setLevel(logging.WARNING)
    logging.getLogger("jax").addHandler(_h)

    @pytest.hookimpl(tryfirst=True)
    def pytest_runtest_setup(item):
        _current_test[0] = item.nodeid
