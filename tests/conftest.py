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


# ----------------------------------------------------------------------------- scheduling
# The suite runs in 2 processes (pytest-xdist, --dist loadfile: a file's tests stay in one process and share its
# compiled programs). With --no-loadscope-reorder (pyproject.toml; by default xdist 3.9 hands out the files by
# their number of tests, most first, which sent test_train_resume.py, 2 tests and the slowest file, last to run
# alone at the end), files go out in the order below: two to each process at the start, then one at a time as they
# finish. So the slowest go first (cold cache, 2 cores: ~360, 260, 200, 170 s, then under 120 s each) and the
# quick ones fill in behind them.
_HEAVY_FIRST = ("test_train_resume.py", "test_sharding.py", "test_train.py", "test_agent_loop.py", "test_workspace.py",
                "test_brax_env.py", "test_demos.py", "test_redq.py", "test_robot_loop.py", "test_vlm_eval.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_HEAVY_FIRST)}
    items.sort(key=lambda it: rank.get(it.path.name, len(rank)))  # stable: keeps the order within a file
