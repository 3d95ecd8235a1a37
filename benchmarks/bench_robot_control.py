"""The robot loop's control period with the residual learner off and on: ``findjax robot --sim --local-servers``'s
loop (SimRobot paced to its 20 ms control period, the base-policy stand-in over openpi's protocol on loopback, the
oracle stand-in behind the OpenAI-compatible API, the residual policy acting every step), driven through
``run_robot`` once per setting, in one process:

- ``off``: ``min_replay`` above anything collected (the learner thread only takes transitions in);
- ``thread``: ``min_replay`` = 64, the learner in a thread of the collector's process (updates from the second
  episode on);
- ``process``: ``min_replay`` = 64, the learner in its own process (``findjax.robot.learner_process``; on CPU
  single-threaded XLA, pinned to the last core unless ``--process-cores none``, niceness ``--process-nice``).

Every control period of every episode but the first (the residual policy's compile) is pooled per setting;
reports median / p99 / max, the share over the nominal period by more than 10 %, and the learner's updates and
its lag (transitions queued ahead of it at episode starts, the paper's bound 2000).

    python benchmarks/bench_robot_control.py --episodes 8 --max-steps 100 --settings off,thread,process \
        --out benchmarks/results/robot_control_process_cpu.json
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile

import findjax  # noqa: F401
from findjax.sim import render as RENDER  # noqa: F401,I001  (first: headless GL default)

import numpy as np

from findjax.adapters.openpi import DROID_KEY_MAP, OpenPIClient
from findjax.adapters.vlm import VLMAgent, VLMConfig
from findjax.robot import loop as RL
from findjax.robot.learner import AsyncConfig
from findjax.robot.local_servers import start_local_servers
from findjax.robot.sim_robot import SimRobot


def run(setting: str, episodes: int, max_steps: int, seed: int, process_kw: dict, render: bool = True) -> dict:
    robot = SimRobot(convention="ee_pose", image_size=(64, 64), seed=seed, render=render)
    pol, vlm = start_local_servers(robot, seed=seed)
    os.environ.setdefault("FINDJAX_BENCH_VLM_KEY", "local")
    try:
        client = OpenPIClient(pol.uri, port=None, action_convention="ee_pose", timeout=120.0,
                              key_map=dict(DROID_KEY_MAP, **{"observation/cartesian_position": "ee_pose"}))
        agent = VLMAgent(VLMConfig(model=vlm.model, base_url=vlm.base_url, api_key_env="FINDJAX_BENCH_VLM_KEY",
                                   timeout_s=120.0))
        cfg = RL.RobotLoopConfig(max_steps=max_steps, obs_mode="proprio", record_images=False, seed=seed,
                                 auto_recover=True)
        load0 = os.getloadavg()
        with tempfile.TemporaryDirectory() as out:
            s = RL.run_robot(robot, agent, client, out, episodes, config=cfg, async_config=AsyncConfig(),
                             min_replay=10 ** 9 if setting == "off" else 64, seed=seed,
                             learner_mode="process" if setting == "process" else "thread",
                             learner_process=process_kw if setting == "process" else None)
            eps = [json.loads(x) for x in open(os.path.join(out, "audit.jsonl")) if '"type": "episode"' in x]
    finally:
        pol.close()
        vlm.close()
    periods = np.concatenate([np.asarray(e["control"].get("periods_s", []), float) for e in eps[1:]] or [[]])
    nominal = eps[0]["control"]["nominal_s"]
    return {"learner": setting, "episodes": len(eps), "steps_pooled": int(periods.size), "nominal_s": nominal,
            "median_s": float(np.median(periods)) if periods.size else None,
            "p99_s": float(np.quantile(periods, 0.99)) if periods.size else None,
            "max_s": float(periods.max()) if periods.size else None,
            "over_10pct_share": float((periods > 1.1 * nominal).mean()) if periods.size else None,
            "updates": s["updates"], "max_ahead_at_episode_start": s["max_ahead_at_episode_start"],
            "wall_s": s.get("wall_s"), "error": s["error"], "load_average_start": [round(x, 2) for x in load0],
            "load_average_end": [round(x, 2) for x in os.getloadavg()],
            "process": process_kw if setting == "process" else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--max-steps", type=int, default=150)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--settings", default="off,on", help="comma list of off, thread (= on), process")
    ap.add_argument("--process-cores", default="auto", help="process: the learner's cores (auto, none, or 0,1,..)")
    ap.add_argument("--process-nice", type=int, default=0, help="process: niceness added to the learner's")
    ap.add_argument("--process-xla-flags", default="default",
                    help="process: XLA_FLAGS appended on CPU (default: single-threaded XLA; none: nothing)")
    ap.add_argument("--no-render", action="store_true", help="black camera views (no OpenGL needed)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    from findjax.robot import learner_process as LP

    named = {"auto": "auto", "none": None}
    cores = named[a.process_cores] if a.process_cores in named else [int(c) for c in a.process_cores.split(",")]
    flags = {"default": LP.CPU_THREAD_FLAGS, "none": None}.get(a.process_xla_flags, a.process_xla_flags)
    process_kw = {"cpu_cores": cores, "nice": a.process_nice, "cpu_threads_flags": flags}
    settings = [{"on": "thread"}.get(x, x) for x in a.settings.split(",")]
    if not set(settings) <= {"off", "thread", "process"}:
        raise SystemExit(f"--settings: off, on, thread or process, got {a.settings!r}")
    import logging

    import jax

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")

    import sys

    res = {"command": "python " + " ".join(sys.argv),
           "device": str(jax.devices()[0]), "cpu_count": os.cpu_count(), "machine": platform.machine(),
           "runs": []}
    for setting in settings:  # written after each run, so a run cut short keeps the one before
        res["runs"].append(run(setting, a.episodes, a.max_steps, a.seed, process_kw, not a.no_render))
        text = json.dumps(res, indent=1)
        print(text, flush=True)
        if a.out:
            with open(a.out, "w", encoding="utf-8") as f:
                f.write(text + "\n")


if __name__ == "__main__":
    main()
