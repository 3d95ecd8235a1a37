"""The curriculum's estimate at scale: how far its task distribution is from the one the true success rates give.

The curriculum samples task i with P_i = w_i / sum_j w_j, w_i = max(eps, 1 - p_i), p_i estimated from a window of
judged outcomes. This drives findjax.agent.curriculum itself (``update`` and ``sample`` in one jitted scan) with
W workspaces whose episodes end at rate 1 / L per vectorised step and succeed with known per-task rates p_i(t) that
climb linearly (a learning agent), and measures the total-variation distance between the curriculum's P (as
estimated) and P* (from the true p(t)) over the run: noise where the window is short, lag where it is long.

Windows compared (the ``train.*`` settings that give them):
- ``fixed20``: one shared window of K = 20 outcomes per task (``train.window=20``, the paper's K);
- ``episodes<e>``: one shared window of ~e episodes of every workspace, K = max(20, ceil(e W / 8))
  (``train.window_episodes=e``);
- ``per_ws20``: one window of K = 20 per workspace and task (``train.per_workspace_history=true``).

    python experiments/curriculum_scale.py --out experiments/results/curriculum_scale.json
"""
from __future__ import annotations

import argparse
import json
import math
import time

import findjax  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np

from findjax.agent import curriculum as C

T = 8
P_START = np.array([0.75, 0.65, 0.45, 0.70, 0.80, 0.90, 0.40, 0.30], np.float32)  # a base policy's spread
P_END = np.minimum(P_START + 0.35, 0.97).astype(np.float32)


def window_of(name: str, W: int) -> tuple[int, int]:
    """(scopes, K) of a named window."""
    if name == "fixed20":
        return 1, 20
    if name == "per_ws20":
        return W, 20
    e = float(name[len("episodes"):])
    return 1, max(20, math.ceil(e * W / T))


def simulate(name: str, W: int, steps: int, ep_len: float, eps: float, seed: int) -> dict:
    scopes, K = window_of(name, W)
    p_start, p_end = jnp.asarray(P_START), jnp.asarray(P_END)
    feas = jnp.ones((W, T), bool)

    def ideal(p):
        w = jnp.maximum(eps, 1.0 - p)
        return w / jnp.sum(w)

    def step(carry, xs):
        curr, task = carry
        t, key = xs
        k_end, k_out, k_task = jax.random.split(key, 3)
        p = p_start + (p_end - p_start) * (t / steps)
        ended = jax.random.uniform(k_end, (W,)) < 1.0 / ep_len
        success = jax.random.uniform(k_out, (W,)) < p[task]
        curr = C.update(curr, task, success, ended)
        probs = C.probabilities(curr, feas, eps, True)  # [W, T]
        tv = 0.5 * jnp.sum(jnp.abs(probs - ideal(p)[None]), axis=-1)  # [W]
        new = C.sample(curr, feas, k_task, eps, True)
        task = jnp.where(ended, new, task)
        return (curr, task), (jnp.mean(tv), jnp.sum(ended))

    @jax.jit
    def go(key):
        k0, k1 = jax.random.split(key)
        curr = C.init(scopes, K)
        task = jax.random.randint(k0, (W,), 0, T)
        xs = (jnp.arange(steps, dtype=jnp.float32), jax.random.split(k1, steps))
        return jax.lax.scan(step, (curr, task), xs)[1]

    t0 = time.perf_counter()
    tv, ended = jax.device_get(go(jax.random.PRNGKey(seed)))
    skip = steps // 10  # the first tenth: windows filling
    return {"window": name, "workspaces": W, "scopes": scopes, "K": K, "tv_mean": float(np.mean(tv[skip:])),
            "tv_p90": float(np.quantile(tv[skip:], 0.9)), "episodes": int(np.sum(ended)),
            "outcomes_per_task_per_step": float(np.mean(ended)) / T, "s": round(time.perf_counter() - t0, 1)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workspaces", default="32,256,4096")
    ap.add_argument("--windows", default="fixed20,episodes1,episodes2,episodes5,episodes20,per_ws20")
    ap.add_argument("--episodes", type=float, default=20.0, help="run length in episodes of each workspace")
    ap.add_argument("--ep-len", type=float, default=150.0, help="mean episode length, vectorised steps")
    ap.add_argument("--eps", type=float, default=C.DEFAULT_EPS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="experiments/results/curriculum_scale.json")
    a = ap.parse_args(argv)
    steps = int(a.episodes * a.ep_len)
    rows = []
    for W in (int(x) for x in a.workspaces.split(",")):
        for name in a.windows.split(","):
            r = simulate(name, W, steps, a.ep_len, a.eps, a.seed)
            rows.append(r)
            print(f"W={W:5d} {name:>11} K={r['K']:5d} scopes={r['scopes']:5d}  TV mean {r['tv_mean']:.4f}  "
                  f"p90 {r['tv_p90']:.4f}  ({r['s']} s)", flush=True)
    res = {"what": "total variation between the curriculum's task distribution and the one from the true rates",
           "steps": steps, "ep_len": a.ep_len, "eps": a.eps, "p_start": P_START.tolist(), "p_end": P_END.tolist(),
           "device": str(jax.devices()[0]), "rows": rows}
    with open(a.out, "w") as f:
        json.dump(res, f, indent=1)
    print("wrote", a.out)


if __name__ == "__main__":
    main()
