"""Learner throughput: findjax's pure-JAX residual REDQ update vs an equivalent flax + optax one (RLPD style).

Both sides do the same work per call, on the same random minibatches drawn inside the jitted call:
UTD = 20 critic updates (N = 10 heads, two hidden layers of 256 with LayerNorm, batch 256, target = min over
M = 2 heads drawn without replacement, only those M target heads evaluated, entropy backup), then one actor +
temperature update (tanh-Gaussian residual actor, loss on the ensemble mean, residual combined with the base action
and clipped), Polyak targets, Adam everywhere. The flax side follows RLPD's layout: an ``nn.vmap`` ensemble over
stacked parameters, a target module of ``num_min_qs`` members applied to a subsample of the target parameters,
optax Adam per network. Timed for one seed and for 8 seeds under ``jax.vmap``, each side with its UTD loop as a
``lax.scan`` unrolled 1, ... times (``--unrolls``; RLPD itself writes that loop in Python, i.e. fully unrolled, the
same program as an unroll of UTD). Ratios: findjax over flax at the same unroll, and best over best.

    python benchmarks/bench_learner.py            # GPU: full sizes, writes $OUT/bench_learner.json
    python benchmarks/bench_learner.py --quick    # CPU smoke run, tiny sizes and reps
    python benchmarks/bench_learner.py --batches 256,1024,4096,16384,65536 --seeds 1   # samples/s per batch

``--batches``: for each batch size, one seed, unroll 1, both sides; the figure is learner samples per second
(batch x critic updates per second), written to ``bench_learner_batches.json``.

Needs only jax, numpy, flax, optax and findjax (findjax.rl imports no MuJoCo).
"""
from __future__ import annotations

import argparse
import json
import os
import time

import findjax  # noqa: F401  (CPU XLA flag before jax starts)
import jax
import jax.numpy as jnp
import numpy as np

from findjax.rl import config as rl_config
from findjax.rl import redq, replay


def parse():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes and reps (CPU smoke test)")
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--reps", type=int, default=None, help="timed update calls per measurement (default 100)")
    ap.add_argument("--out", default=os.environ.get("OUT", "/tmp"))
    ap.add_argument("--skip-flax", action="store_true")
    ap.add_argument("--batches", default=None,
                    help="comma list of batch sizes: one seed, unroll 1, both sides, samples/s per batch")
    ap.add_argument("--min-time", type=float, default=1.0,
                    help="--batches: seconds each of the 5 timed runs should last (sets the calls per run)")
    ap.add_argument("--critic-dtypes", default="float32",
                    help="--batches: comma list of the critic's compute dtypes timed on both sides (float32, "
                         "bfloat16): findjax's LearnerConfig.critic_dtype, flax's nn.Dense / nn.LayerNorm dtype")
    ap.add_argument("--unrolls", default=None,
                    help="comma list of UTD-scan unrolls timed on both sides (default 1,4,UTD; --quick: 1,2)")
    return ap.parse_args()


ARGS = parse()
if ARGS.quick:
    N, M, B, H, UTD, OBS, ACT, REPS = 10, 2, 32, 32, 4, 16, 8, ARGS.reps or 5
else:
    N, M, B, H, UTD, OBS, ACT, REPS = 10, 2, 256, 256, 20, 64, 8, ARGS.reps or 100
GAMMA, TAU, LR, INIT_TEMP, RES_SCALE = 0.99, 0.005, 3e-4, 0.01, 0.1
TARGET_ENTROPY = -ACT / 2
SPACE = rl_config.box_space((-1.0,) * ACT, (1.0,) * ACT)


def random_batch(key):
    """(obs, base, action, reward, done, next_obs, next_base), fresh every minibatch (as the anchor does)."""
    k = jax.random.split(key, 6)
    obs = jax.random.normal(k[0], (B, OBS))
    base = jax.random.uniform(k[1], (B, ACT), minval=-0.9, maxval=0.9)
    act = jnp.clip(base + 0.1 * jax.random.normal(k[2], (B, ACT)), -1, 1)
    rew = (jax.random.uniform(k[3], (B,)) < 0.1).astype(jnp.float32)
    done = (jax.random.uniform(k[4], (B,)) < 0.05).astype(jnp.float32)
    return obs, base, act, rew, done, jax.random.normal(k[5], (B, OBS)), jnp.roll(base, 1, axis=0)


# ----------------------------------------------------------------------------------------------------------------
# findjax
# ----------------------------------------------------------------------------------------------------------------
UNROLLS = [int(u) for u in (ARGS.unrolls or ("1,2" if ARGS.quick else f"1,4,{UTD}")).split(",")]


def learner_config(unroll, critic_dtype="float32"):
    return rl_config.LearnerConfig(action_space=SPACE, encoder="identity", obs_dim=OBS, proprio_dim=0, lang_dim=0,
                                   hidden=(H, H), critic_layer_norm=True, num_q=N, num_min_q=M, batch_size=B,
                                   utd=UTD, actor_every=UTD, scan_unroll=unroll, critic_dtype=critic_dtype)


CFG = learner_config(1)
HP = rl_config.default_hparams(CFG, critic_lr=LR, actor_lr=LR, temp_lr=LR, gamma=GAMMA, tau=TAU,
                               residual_scale=RES_SCALE, target_entropy=TARGET_ENTROPY, init_temperature=INIT_TEMP)


def ours_batch_fn(key):
    obs, base, act, rew, done, nobs, nbase = random_batch(key)
    z = jnp.zeros((B, 0))
    return replay.Transition(obs, z, jnp.zeros((B,), jnp.int32), base, act, rew, done, nobs, z, nbase)


def ours_update_fn(unroll, critic_dtype="float32"):
    learner = redq.make_learner(learner_config(unroll, critic_dtype))
    return learner, lambda state, key, hp: learner.update(state, ours_batch_fn, key, hp)


# ----------------------------------------------------------------------------------------------------------------
# flax + optax, RLPD style
# ----------------------------------------------------------------------------------------------------------------
def build_flax(unroll=1, critic_dtype="float32"):
    import flax.linen as nn
    import optax

    cdt = jnp.dtype(critic_dtype)

    class Critic(nn.Module):
        @nn.compact
        def __call__(self, x, a):
            h = jnp.concatenate([x, a], -1)
            for _ in range(2):
                h = nn.relu(nn.LayerNorm(dtype=cdt)(nn.Dense(H, dtype=cdt)(h)))
            return nn.Dense(1, dtype=cdt)(h)[..., 0].astype(jnp.float32)

    def ensemble(num):
        return nn.vmap(Critic, variable_axes={"params": 0}, split_rngs={"params": True}, in_axes=None, out_axes=0,
                       axis_size=num)()

    class Actor(nn.Module):
        @nn.compact
        def __call__(self, x, a_base):
            h = jnp.concatenate([x, a_base], -1)
            for _ in range(2):
                h = nn.relu(nn.Dense(H)(h))
            mean = nn.Dense(ACT, kernel_init=nn.initializers.zeros)(h)
            log_std = nn.Dense(ACT, kernel_init=nn.initializers.zeros,
                               bias_init=nn.initializers.constant(float(np.log(0.05))))(h)
            return mean, jnp.clip(log_std, -10.0, 2.0)

    class Temperature(nn.Module):
        @nn.compact
        def __call__(self):
            return jnp.exp(self.param("log_temp", lambda _: jnp.full((), np.log(INIT_TEMP), jnp.float32)))

    critic, target_critic, actor, temp = ensemble(N), ensemble(M), Actor(), Temperature()
    tx = optax.adam(LR)
    dr = jnp.asarray(SPACE.delta_range)

    def sample(mean, log_std, key):
        eps = jax.random.normal(key, mean.shape)
        pre = mean + jnp.exp(log_std) * eps
        logp = (-0.5 * eps ** 2 - log_std - 0.5 * np.log(2 * np.pi)
                - 2.0 * (np.log(2.0) - pre - jax.nn.softplus(-2.0 * pre))).sum(-1)
        return jnp.tanh(pre), logp

    def combine(base, u):
        return jnp.clip(base + RES_SCALE * dr * u, -1.0, 1.0)

    def init(key):
        k1, k2, k3 = jax.random.split(key, 3)
        x, a = jnp.zeros((1, OBS)), jnp.zeros((1, ACT))
        cp = critic.init(k1, x, a)
        ap = actor.init(k2, x, a)
        tp = temp.init(k3)
        return dict(critic=cp, target=jax.tree.map(jnp.copy, cp), actor=ap, temp=tp, copt=tx.init(cp), aopt=tx.init(ap), topt=tx.init(tp))

    def critic_step(st, key):
        kb, kp, ks = jax.random.split(key, 3)
        obs, base, act, rew, done, nobs, nbase = random_batch(kb)
        mean, log_std = actor.apply(st["actor"], nobs, nbase)
        u, logp = sample(mean, log_std, kp)
        a2 = combine(nbase, u)
        idx = jax.random.choice(ks, N, (M,), replace=False)
        sub = jax.tree.map(lambda p: p[idx], st["target"])  # RLPD's subsample_ensemble
        tq = target_critic.apply(sub, nobs, a2).min(0) - temp.apply(st["temp"]) * logp
        y = rew + GAMMA * (1 - done) * tq

        def loss(p):
            return ((critic.apply(p, obs, act) - y) ** 2).mean()

        l, g = jax.value_and_grad(loss)(st["critic"])
        up, copt = tx.update(g, st["copt"], st["critic"])
        cp = optax.apply_updates(st["critic"], up)
        tgt = optax.incremental_update(cp, st["target"], TAU)
        return {**st, "critic": cp, "target": tgt, "copt": copt}, l

    def actor_step(st, key):
        kb, kp = jax.random.split(key)
        obs, base = random_batch(kb)[:2]
        t = temp.apply(st["temp"])

        def loss(ap):
            mean, log_std = actor.apply(ap, obs, base)
            u, logp = sample(mean, log_std, kp)
            q = critic.apply(st["critic"], obs, combine(base, u)).mean(0)
            return (t * logp - q).mean(), -logp.mean()

        (l, ent), g = jax.value_and_grad(loss, has_aux=True)(st["actor"])
        up, aopt = tx.update(g, st["aopt"], st["actor"])
        ap = optax.apply_updates(st["actor"], up)

        def tloss(tp):
            return temp.apply(tp) * (ent - TARGET_ENTROPY)

        tg = jax.grad(tloss)(st["temp"])
        tup, topt = tx.update(tg, st["topt"], st["temp"])
        return {**st, "actor": ap, "aopt": aopt, "temp": optax.apply_updates(st["temp"], tup), "topt": topt}, l

    def update(st, key, hp=None):
        kc, ka = jax.random.split(key)
        st, ls = jax.lax.scan(critic_step, st, jax.random.split(kc, UTD), unroll=unroll)
        st, al = actor_step(st, ka)
        return st, {"critic_loss": ls.mean(), "actor_loss": al}

    return init, update


# ----------------------------------------------------------------------------------------------------------------
# timing
# ----------------------------------------------------------------------------------------------------------------
def n_params(tree):
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))


def bench(name, fn, state, keys_of, seeds, res, per=None):
    t0 = time.perf_counter()
    state, m = fn(state, keys_of(1))
    jax.block_until_ready(state)
    compile_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    state, m = fn(state, keys_of(2))
    jax.block_until_ready(state)
    if per is None:
        per = max(REPS // 5, 1)
    elif per <= 0:  # calls per timed run from the second call's time: each run lasts about ARGS.min_time
        per = int(min(max(ARGS.min_time / max(time.perf_counter() - t1, 1e-6), 1), 1000))
    runs = []
    for i in range(5):
        t = time.perf_counter()
        for j in range(per):
            state, m = fn(state, keys_of(10 + 100 * i + j))
        jax.block_until_ready(state)
        runs.append(time.perf_counter() - t)
    med = float(np.median(runs))
    ups = seeds * per * UTD / med
    loss = np.asarray(m["critic_loss"])
    res[name] = {"critic_updates_per_s": ups, "samples_per_s": ups * B, "batch": B,
                 "update_calls_per_s": per / med, "seeds": seeds, "calls_per_run": per,
                 "first_call_s": compile_s, "runs_s": runs, "critic_loss_last": loss.tolist(),
                 "finite": bool(np.all(np.isfinite(loss)))}
    print(f"{name:>24}: {ups:12.0f} critic updates/s  ({per / med:8.1f} calls/s, {seeds} seed(s), "
          f"first call {compile_s:.1f} s)", flush=True)
    return state


def batch_sweep(batches):
    """Samples/s (batch x critic updates/s) of both sides at each batch size, one seed, unroll 1."""
    global B
    dev = jax.devices()[0]
    res = {"device": str(dev), "device_kind": getattr(dev, "device_kind", ""), "jax": jax.__version__,
           "sizes": dict(num_q=N, num_min_q=M, hidden=[H, H], utd=UTD, obs=OBS, act=ACT),
           "work_per_call": f"{UTD} critic updates + 1 actor/temperature update, minibatches drawn in the call",
           "batches": {}}
    path = os.path.join(ARGS.out, "bench_learner_batches.json")
    os.makedirs(ARGS.out, exist_ok=True)
    dtypes = [d.strip() for d in ARGS.critic_dtypes.split(",") if d.strip()]
    bad = [d for d in dtypes if d not in rl_config.CRITIC_DTYPES]
    if bad or not dtypes:
        raise SystemExit(f"--critic-dtypes: each one of {rl_config.CRITIC_DTYPES}, got {ARGS.critic_dtypes!r}")
    res["critic_dtypes"] = dtypes
    for b in batches:
        B = b
        row = {}
        for dt in dtypes:
            tag = "" if dt == "float32" else "_bf16"  # float32 keeps the earlier files' names
            learner, ours_update = ours_update_fn(1, dt)
            ours = jax.jit(ours_update, donate_argnums=0)
            st = jax.jit(learner.init)(jax.random.PRNGKey(0), HP)
            bench(f"findjax{tag}_b{b}", lambda s, k: ours(s, k, HP), st, jax.random.PRNGKey, 1, row, per=0)
            if ARGS.skip_flax:
                continue
            f_init, f_update = build_flax(1, dt)
            flax_j = jax.jit(f_update, donate_argnums=0)
            bench(f"flax_optax{tag}_b{b}", flax_j, jax.jit(f_init)(jax.random.PRNGKey(0)), jax.random.PRNGKey, 1,
                  row, per=0)
            row[f"ratio_findjax{tag}_over_flax{tag}"] = (row[f"findjax{tag}_b{b}"]["samples_per_s"]
                                                         / row[f"flax_optax{tag}_b{b}"]["samples_per_s"])
            print(f"batch {b}, {dt}: findjax / flax samples/s = {row[f'ratio_findjax{tag}_over_flax{tag}']:.3f}",
                  flush=True)
        if f"findjax_bf16_b{b}" in row and f"flax_optax_b{b}" in row:
            row["ratio_findjax_bf16_over_flax"] = (row[f"findjax_bf16_b{b}"]["samples_per_s"]
                                                   / row[f"flax_optax_b{b}"]["samples_per_s"])
            print(f"batch {b}: findjax bfloat16 / flax float32 samples/s = {row['ratio_findjax_bf16_over_flax']:.3f}",
                  flush=True)
        res["batches"][str(b)] = row
        with open(path, "w") as f:  # after every size: a cut run keeps what it measured
            json.dump(res, f, indent=1)
    print("wrote", path)


def main():
    if ARGS.batches:
        return batch_sweep([int(b) for b in ARGS.batches.split(",")])
    dev = jax.devices()[0]
    res = {"device": str(dev), "device_kind": getattr(dev, "device_kind", ""), "jax": jax.__version__,
           "quick": ARGS.quick,
           "sizes": dict(num_q=N, num_min_q=M, batch=B, hidden=[H, H], utd=UTD, obs=OBS, act=ACT, reps=REPS),
           "work_per_call": f"{UTD} critic updates + 1 actor/temperature update"}
    S = ARGS.seeds
    one = lambda i: jax.random.PRNGKey(i)  # noqa: E731
    many = lambda i: jax.random.split(jax.random.PRNGKey(i), S)  # noqa: E731

    hps = jax.tree.map(lambda x: jnp.broadcast_to(x, (S,) + x.shape), HP)
    for u in UNROLLS:
        sfx = "" if u == 1 else f"_u{u}"
        learner, ours_update = ours_update_fn(u)
        ours = jax.jit(ours_update, donate_argnums=0)
        st = jax.jit(learner.init)(jax.random.PRNGKey(0), HP)
        res["findjax_params"] = {"critic": n_params(st.params.critic), "actor": n_params(st.params.actor)}
        bench("findjax" + sfx, lambda s, k: ours(s, k, HP), st, one, 1, res)
        ours_v = jax.jit(jax.vmap(ours_update), donate_argnums=0)
        sts = jax.jit(jax.vmap(learner.init))(jax.random.split(jax.random.PRNGKey(0), S), hps)
        bench(f"findjax_{S}seeds" + sfx, lambda s, k: ours_v(s, k, hps), sts, many, S, res)

    if not ARGS.skip_flax:
        for u in UNROLLS:
            sfx = "" if u == 1 else f"_u{u}"
            f_init, f_update = build_flax(u)
            fst = jax.jit(f_init)(jax.random.PRNGKey(0))
            res["flax_params"] = {"critic": n_params(fst["critic"]), "actor": n_params(fst["actor"])}
            flax_j = jax.jit(f_update, donate_argnums=0)
            bench("flax_optax" + sfx, flax_j, fst, one, 1, res)
            flax_v = jax.jit(jax.vmap(f_update), donate_argnums=0)
            fsts = jax.jit(jax.vmap(f_init))(jax.random.split(jax.random.PRNGKey(0), S))
            bench(f"flax_optax_{S}seeds" + sfx, flax_v, fsts, many, S, res)
        ratios = {}
        for seeds in ("", f"_{S}seeds"):
            ups = lambda side, u: res[side + seeds + ("" if u == 1 else f"_u{u}")]["critic_updates_per_s"]  # noqa: E731
            for u in UNROLLS:
                ratios[f"unroll{u}{seeds}"] = ups("findjax", u) / ups("flax_optax", u)
            ratios[f"best_over_best{seeds}"] = (max(ups("findjax", u) for u in UNROLLS)
                                                / max(ups("flax_optax", u) for u in UNROLLS))
        res["ratios_findjax_over_flax"] = ratios
        res["ratio_findjax_over_flax"] = ratios["unroll1" if 1 in UNROLLS else "best_over_best"]
        res[f"ratio_findjax_over_flax_{S}seeds"] = ratios[f"unroll1_{S}seeds" if 1 in UNROLLS
                                                          else f"best_over_best_{S}seeds"]
        for k, v in ratios.items():
            print(f"ratio findjax / flax, {k}: {v:.3f}")
    os.makedirs(ARGS.out, exist_ok=True)
    path = os.path.join(ARGS.out, "bench_learner.json")
    with open(path, "w") as f:
        json.dump(res, f, indent=1)
    print("wrote", path)


if __name__ == "__main__":
    main()
