"""The REDQ critic on a sparse, long-horizon chain: how far its values sit from the truth.

    python experiments/critic_horizon.py --horizon 100 --min-heads 2 --updates 10000
    python experiments/critic_horizon.py --horizon 100 --min-heads 1 --updates 10000

A chain of ``--horizon`` steps (state: the step's one-hot), the action irrelevant, reward 1 with probability 0.5
at the last step and done there: the shape of FIND's task episodes in simulation (the judge's verdict at the end of
~100-200 control steps). The true value at step t is 0.5 * gamma^(horizon - 1 - t). The learner is findjax's
(10 heads, LayerNorm critics, the presets' residual settings: fixed std, no entropy term, the actor frozen), fed
20,000 uniformly drawn transitions; printed: the ensemble's mean Q at the first, the middle and the last step
beside the truth, five times over the run. CPU, about a minute.
"""
from __future__ import annotations

import argparse
import time

import findjax  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np

from findjax.rl import config, redq, replay


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--horizon", type=int, default=100)
    p.add_argument("--min-heads", type=int, default=2, help="heads in the target's minimum (REDQ: 2 of 10)")
    p.add_argument("--updates", type=int, default=10_000, help="critic updates (a multiple of 10)")
    p.add_argument("--transitions", type=int, default=20_000)
    p.add_argument("--tau", type=float, default=0.005, help="Polyak rate of the target critic (REDQ / RLPD: 0.005)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    T, N = a.horizon, a.transitions
    cfg = config.LearnerConfig(action_space=config.box_space((-1.0,) * 2, (1.0,) * 2), encoder="identity",
                               obs_dim=T, proprio_dim=0, lang_dim=0, hidden=(64, 64), num_q=10,
                               num_min_q=a.min_heads, utd=10, actor_every=10, batch_size=256, fixed_std=0.05,
                               learn_temperature=False, backup_entropy=False)
    hp = config.default_hparams(cfg, init_temperature=1e-6, actor_lr=1e-9, tau=a.tau)
    learner = redq.make_learner(cfg)

    k = jax.random.split(jax.random.PRNGKey(a.seed), 4)
    t = jax.random.randint(k[0], (N,), 0, T)
    last = t == T - 1
    success = jax.random.uniform(k[1], (N,)) < 0.5
    none = jnp.zeros((N, 0))
    data = replay.Transition(
        obs=jax.nn.one_hot(t, T), proprio=none, task=jnp.zeros(N, jnp.int32), base_action=jnp.zeros((N, 2)),
        action=jax.random.uniform(k[2], (N, 2), minval=-0.05, maxval=0.05),
        reward=(last & success).astype(jnp.float32), done=last.astype(jnp.float32),
        next_obs=jax.nn.one_hot(jnp.minimum(t + 1, T - 1), T), next_proprio=none,
        next_base_action=jnp.zeros((N, 2)))
    buf = replay.insert(replay.init(replay.spec_from_config(cfg), N), data)
    update = jax.jit(lambda s, key: learner.update(s, replay.make_batch_fn(buf, buf, cfg.batch_size, 0.0), key, hp))
    q_at = jax.jit(lambda s, x: jnp.mean(learner.q_values(s.params.critic, x, jnp.zeros((x.shape[0], 2))), 0))

    steps = np.array([0, T // 2, T - 1])
    probe = jax.nn.one_hot(jnp.asarray(steps), T)
    truth = 0.5 * float(hp.gamma) ** (T - 1 - steps)
    state = learner.init(jax.random.PRNGKey(a.seed + 1), hp)
    calls = a.updates // cfg.utd
    t0 = time.perf_counter()
    for i, key in enumerate(jax.random.split(jax.random.PRNGKey(a.seed + 2), calls)):
        state, _ = update(state, key)
        if (i + 1) % max(1, calls // 5) == 0:
            q = np.asarray(q_at(state, probe))
            print(f"min over {a.min_heads} of 10, horizon {T}, {(i + 1) * cfg.utd} updates: mean Q at steps "
                  f"{steps.tolist()} = {', '.join(f'{x:.3f}' for x in q)}, truth "
                  f"{', '.join(f'{x:.3f}' for x in truth)} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
