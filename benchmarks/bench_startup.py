"""Start-up with and without JAX's persistent compilation cache: each command run twice, in fresh processes, the
first time on an empty cache folder ($FINDJAX_CACHE_DIR, one per command), the second time on what the first left there.

    python benchmarks/bench_startup.py --out benchmarks/results/startup_cpu.json

Commands (CPU-sized): ``findjax rollout --no-render --workspaces 2 --steps 25``; a tiny ``findjax train``
(tests/tiny_run.py's settings) into two fresh run folders; ``findjax eval`` of the first run folder. Reports each
process's wall time, the host's CPU count and its load average before and after (a shared machine: other jobs
share the cores, so the figures say what a cached start saves, not this host's best times).
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from tiny_run import TINY  # noqa: E402


def _timed(cmd: list[str], env: dict) -> dict:
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stderr[-3000:]}")
    return {"wall_s": round(wall, 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results/startup_cpu.json")
    args = ap.parse_args(argv)
    work = pathlib.Path(tempfile.mkdtemp(prefix="findjax-startup-"))
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env.update(PYTHONUNBUFFERED="1")
    fj = [sys.executable, "-m", "findjax.cli"]
    tiny = [a for kv in TINY for a in ("--set", kv)]
    cmds = {
        "rollout": lambda i: fj + ["rollout", "--no-render", "--workspaces", "2", "--steps", "25", "--out",
                                   str(work / f"rollout{i}")],
        "train": lambda i: fj + ["train", "--out", str(work / f"train{i}")] + tiny,
        "eval": lambda i: fj + ["eval", str(work / "train1")],
    }
    load0 = os.getloadavg()
    rows = {}
    for name, cmd in cmds.items():
        env["FINDJAX_CACHE_DIR"] = str(work / f"cache_{name}")  # each command starts on an empty cache
        first = _timed(cmd(1), env)
        second = _timed(cmd(2), env)
        rows[name] = {"command": " ".join(cmd(1)[2:]), "first_s (empty cache)": first["wall_s"],
                      "second_s (cached)": second["wall_s"]}
        if name == "train":
            for i, r in ((1, first), (2, second)):
                recs = [json.loads(x) for x in (work / f"train{i}" / "metrics.jsonl").read_text().splitlines()]
                rows[name][f"compile_s_in_chunks_run{i}"] = round(sum(x["compile_s"] for x in recs), 1)
        print(name, rows[name], flush=True)
    res = {"host": f"{os.cpu_count()} CPU cores, shared with other jobs", "load_avg_before": load0,
           "load_avg_after": os.getloadavg(),
           "commands": rows, "command": "python benchmarks/bench_startup.py"}
    pathlib.Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
