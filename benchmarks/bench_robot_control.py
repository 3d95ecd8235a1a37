"""The robot loop's control period with the residual learner off and on: ``findjax robot --sim --local-servers``'s
loop (SimRobot paced to its 20 ms control period, the base-policy stand-in over openpi's protocol on loopback, the
oracle stand-in behind the OpenAI-compatible API, the residual policy acting every step), driven through
``run_robot`` twice in one process:

- learner off: ``min_replay`` above anything collected (the learner thread only takes transitions in);
- learner on: ``min_replay`` = 64 (updates run in the learner thread from the second episode on).

Every control period of every episode but the first (the residual policy's compile) is pooled per setting;
reports median / p99 / max, the share over the nominal period by more than 10 %, and the learner's updates and
its lag (transitions queued ahead of it at episode starts, the paper's bound 2000).

    python benchmarks/bench_robot_control.py --episodes 3 --max-steps 100 --out benchmarks/results/robot_control_cpu.json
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


def run(setting: str, episodes: int, max_steps: int, seed: int) -> dict:
    robot = SimRobot(convention="ee_pose", image_size=(64, 64), seed=seed)
    pol, vlm = start_local_servers(robot, seed=seed)
    os.environ.setdefault("FINDJAX_BENCH_VLM_KEY", "local")
    try:
        client = OpenPIClient(pol.uri, port=None, action_convention="ee_pose", timeout=120.0,
                              key_map=dict(DROID_KEY_MAP, **{"observation/cartesian_position": "ee_pose"}))
        agent = VLMAgent(VLMConfig(model=vlm.model, base_url=vlm.base_url, api_key_env="FINDJAX_BENCH_VLM_KEY",
                                   timeout_s=120.0))
        cfg = RL.RobotLoopConfig(max_steps=max_steps, obs_mode="proprio", record_images=False, seed=seed,
                                 auto_recover=True)
        with tempfile.TemporaryDirectory() as out:
            s = RL.run_robot(robot, agent, client, out, episodes, config=cfg, async_config=AsyncConfig(),
                             min_replay=10 ** 9 if setting == "off" else 64, seed=seed)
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
            "error": s["error"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--max-steps", type=int, default=150)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    import logging

    import jax

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")

    res = {"command": "python benchmarks/bench_robot_control.py --episodes %d --max-steps %d" % (a.episodes,
                                                                                              a.max_steps),
           "device": str(jax.devices()[0]), "cpu_count": os.cpu_count(), "machine": platform.machine(),
           "runs": []}
    for setting in ("off", "on"):  # written after each run, so a run cut short keeps the one before
        res["runs"].append(run(setting, a.episodes, a.max_steps, a.seed))
        text = json.dumps(res, indent=1)
        print(text, flush=True)
        if a.out:
            with open(a.out, "w", encoding="utf-8") as f:
                f.write(text + "\n")


if __name__ == "__main__":
    main()
