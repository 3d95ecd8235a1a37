"""Can the residual actor represent the correction the base policy needs? A supervised check, no RL.

    python experiments/residual_regression.py --episodes 16 --rounds 3 --steps 3000

The default base policy shifts every waypoint of an episode by an offset: the task's systematic bias plus a
per-episode jitter (``policy.base``). ``residual_ceiling.py`` measures what cancelling it would give (the whole
offset, or the task's bias alone); this script asks whether the learner's actor network, from the inputs it has in
training (state features of z, proprioception, the instruction's projection, the base action), can learn that
correction when it is *told* the answer. If it cannot, no RL signal will teach it; if it can, the gap is the RL's.

Per round (DAgger: Ross, Gordon, Bagnell 2011), on fresh layouts for each of the eight tasks:

1. collect: run the base policy with the current actor's mean residual executed (no gate; round 0: the zero
   residual, i.e. the base policy's own states), recording the actor's inputs at every step of every episode and
   the oracle target ``u* = clip(-offset / (residual_scale * delta_range), -1, 1)`` on the position dimensions
   (0 on the quaternion and the gripper: the early release is out of the default residual's reach);
2. score the current actor on these steps (on-policy, never trained on): the mean squared error in actor units and
   the fraction of the target's variance it explains (R^2, position dimensions);
3. fit: aggregate with the earlier rounds' steps and regress ``tanh(mean)`` onto ``u*`` (squared error, the
   project's Adam, minibatches);
4. evaluate: the independent evaluator (``agent.evaluate``) with the fitted mean residual, the same layouts and
   keys every round and for the base row.

Prints one line per round and a JSON table with ``--out``. CPU: 8 x 16 episodes of up to 400 steps per collection;
the learner's sizes from ``--preset`` (gpu: 2 x 256).
"""
from __future__ import annotations

import argparse
import json
import time

import findjax  # noqa: F401  (CPU XLA flags before jax starts)
import jax
import jax.numpy as jnp
import numpy as np

from findjax.agent.evaluate import make_evaluator, sample_task_layouts, task_rates
from findjax.tasks import TIME_LIMIT
from findjax.policy.base import Imperfection, make_base_policy
from findjax.rl import adam as adam_lib
from findjax.rl import networks
from findjax.rl.redq import make_learner
from findjax.sim import features as SF
from findjax.sim import scene as L
from findjax.sim.workspace import Workspace
from findjax.tasks import NAMES
from findjax.train.encoding import learner_encoder
from findjax.train.run import resolve_run

INPUTS = ("actor", "actor+rel")


def make_inputs(learner, kind: str):
    """``(dim, inputs(lang_p, z, a_base, task) -> [..., dim])``. ``actor``: exactly the residual actor's input in
    training (``Learner.features`` then the base action). ``actor+rel``: also the base action's position relative to
    the gripper and to each object (linear in the actor's inputs, so a question of how easily the network finds
    them, not of what it can see)."""
    if kind not in INPUTS:
        raise ValueError(f"--inputs: one of {INPUTS}, got {kind!r}")
    cfg = learner.cfg
    base_dim = SF.STATE_FEATURE_SIZE + cfg.proprio_dim + cfg.lang_dim + cfg.action_space.dim

    def inputs(lang_p, z, a_base, task):
        x = learner.features({}, lang_p, z, SF.proprio_from_z(z), task)
        parts = [x, a_base]
        if kind == "actor+rel":
            p = a_base[..., :3]
            parts += [p - z[..., L.EE_POS], p - z[..., L.CUBE_A_POS], p - z[..., L.CUBE_B_POS], p - z[..., L.MUG_POS]]
        return jnp.concatenate(parts, -1)

    return base_dim + (12 if kind == "actor+rel" else 0), inputs


def make_actor(learner, dim: int):
    """The residual actor's network (the learner's sizes), on ``dim`` inputs: ``(init, mean_u(p, inp))``."""
    cfg = learner.cfg
    net = networks.make_residual_actor(dim, cfg.action_space.dim, cfg.hidden, layer_norm=cfg.actor_layer_norm,
                                       init_std=cfg.init_std, fixed_std=cfg.fixed_std)
    return net.init, lambda p, inp: jnp.tanh(net.apply(p, inp)[0])


def make_collector(ws: Workspace, base_reset, base_act, learner, inputs, mean_u, episodes: int, scale: float):
    """``collect(key, actor_p, lang_p) -> dict`` of [T, N, ...] step records, task-major workspaces."""
    T = max(TIME_LIMIT)
    N = 8 * episodes
    task = jnp.repeat(jnp.arange(8, dtype=jnp.int32), episodes)
    limit = jnp.asarray(TIME_LIMIT, jnp.int32)[task]
    reach = scale * jnp.asarray(learner.cfg.action_space.delta_range, jnp.float32)

    def collect(key, actor_p, lang_p):
        k_l, k_p, k_run = jax.random.split(key, 3)
        sim = jax.vmap(ws.init)(sample_task_layouts(k_l, episodes))
        z0 = jax.vmap(ws.scene_state)(sim)
        pol = jax.vmap(base_reset)(jax.random.split(k_p, N), task, z0)
        target = jnp.zeros((N, reach.shape[0]), jnp.float32)
        target = target.at[:, :3].set(jnp.clip(-pol.offset / reach[:3], -1.0, 1.0))

        def body(carry, k):
            sim, pol, ended, length = carry
            z = jax.vmap(ws.scene_state)(sim)
            a_base, pol2 = jax.vmap(base_act)(pol, z, jax.random.split(k, N))
            u = mean_u(actor_p, inputs(lang_p, z, a_base, task))
            a = learner.combine(a_base, u, scale)
            pol2 = pol2.executed(a_base, a)
            a = jnp.where(ended[:, None], sim.last_action, a)
            pol2 = jax.tree.map(lambda o, n: jnp.where(ended.reshape((-1,) + (1,) * (o.ndim - 1)), o, n), pol, pol2)
            sim = jax.vmap(ws.step)(sim, a)
            rec = dict(z=z, a_base=a_base, valid=~ended)
            length = jnp.where(ended, length, length + 1)
            ended = ended | pol2.expert.done | (length >= limit)
            return (sim, pol2, ended, length), rec

        init = (sim, pol, jnp.zeros(N, bool), jnp.zeros(N, jnp.int32))
        _, rec = jax.lax.scan(body, init, jax.random.split(k_run, T))
        rec["task"] = jnp.broadcast_to(task, (T, N))
        rec["target"] = jnp.broadcast_to(target, (T, N, target.shape[-1]))
        return rec

    return jax.jit(collect)


def flatten(rec) -> dict:
    """The valid steps of a collection as flat numpy rows."""
    rec = jax.device_get(rec)
    v = np.asarray(rec["valid"]).reshape(-1)
    return {k: np.asarray(a).reshape((v.size,) + np.asarray(a).shape[2:])[v] for k, a in rec.items() if k != "valid"}


def make_fit(inputs, mean_u, lr: float, batch: int, steps: int):
    opt = adam_lib.adam(lr=lr)

    def predict(actor_p, lang_p, z, a_base, task):
        return mean_u(actor_p, inputs(lang_p, z, a_base, task))

    def loss(actor_p, lang_p, rows):
        u = predict(actor_p, lang_p, rows["z"], rows["a_base"], rows["task"])
        return jnp.mean(jnp.sum(jnp.square(u - rows["target"]), -1))

    def fit(key, actor_p, opt_state, lang_p, data):
        n = data["task"].shape[0]

        def step(c, k):
            p, s = c
            idx = jax.random.randint(k, (batch,), 0, n)
            rows = jax.tree.map(lambda a: a[idx], data)
            val, g = jax.value_and_grad(loss)(p, lang_p, rows)
            upd, s = opt.update(g, s)
            return (adam_lib.apply_updates(p, upd), s), val

        (p, s), losses = jax.lax.scan(step, (actor_p, opt_state), jax.random.split(key, steps))
        return p, s, losses

    return jax.jit(fit), jax.jit(predict), opt.init


def score(predict, actor_p, lang_p, rows, chunk: int = 65536) -> dict:
    """The actor's error on ``rows``: MSE (actor units, summed over dimensions) and R^2 of the position dimensions,
    overall and per task."""
    preds = np.concatenate([np.asarray(predict(actor_p, lang_p, rows["z"][i:i + chunk], rows["a_base"][i:i + chunk],
                                               rows["task"][i:i + chunk])) for i in range(0, len(rows["task"]), chunk)])
    err = np.square(preds - rows["target"]).sum(-1)
    tgt = rows["target"][:, :3]

    def r2(m):
        ss = max(float(np.square(tgt[m] - tgt[m].mean(0)).sum()), 1e-12)
        return float(1.0 - np.square(preds[m, :3] - tgt[m]).sum() / ss)

    per_task = {NAMES[t]: r2(rows["task"] == t) for t in range(8) if np.any(rows["task"] == t)}
    return {"mse": float(err.mean()), "zero_mse": float(np.square(rows["target"]).sum(-1).mean()),
            "r2_pos": r2(np.ones(len(err), bool)), "r2_pos_per_task": per_task}


def per_task_mean_r2(train, test) -> float:
    """R^2 on ``test`` (position dimensions) of the best correction that knows only the task: each task's mean
    target over ``train``'s rows (the per-task bias, as well as these episodes estimate it)."""
    mean = np.stack([train["target"][train["task"] == t, :3].mean(0) if np.any(train["task"] == t)
                     else np.zeros(3, np.float32) for t in range(8)])  # a task without rows: no correction
    tgt = test["target"][:, :3]
    return float(1.0 - np.square(mean[test["task"]] - tgt).sum() / np.square(tgt - tgt.mean(0)).sum())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="gpu", help="the learner's sizes and residual scale come from this preset")
    p.add_argument("--episodes", type=int, default=16, help="episodes per task per collection (and evaluation)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--steps", type=int, default=3000, help="minibatch updates per round")
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--score-every", type=int, default=250, help="score the held-out rows every this many updates")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--imperfection", default="default", choices=("default", "jitter_dominant"),
                   help="the base policy's errors: the preset's (policy.base's default) or "
                        "Imperfection.jitter_dominant() (most of the offset drawn per episode)")
    p.add_argument("--inputs", default="actor", choices=INPUTS, help="what the network sees (see make_inputs)")
    p.add_argument("--holdout-episodes", type=int, default=16, help="base-policy episodes per task, never fitted, "
                   "scored after every round (the base's own states); 0: none")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)

    over = None
    if a.imperfection == "jitter_dominant":
        jd = Imperfection.jitter_dominant()
        over = {"train": {"imperfection": {"bias_m": list(jd.bias_m), "jitter_m": list(jd.jitter_m)}}}
    res = resolve_run(a.preset, over)
    cfg = res.train
    if cfg.learner.encoder != "state":
        p.error("--preset: this check needs the state encoder")
    ws = Workspace(cfg.sim)
    learner = make_learner(cfg.learner, encoder=learner_encoder(cfg.learner))
    scale = float(res.hparams.residual_scale)
    base_reset, base_act = make_base_policy(cfg.imperfection)
    dim, inputs = make_inputs(learner, a.inputs)
    actor_init, mean_u = make_actor(learner, dim)
    collect = make_collector(ws, base_reset, base_act, learner, inputs, mean_u, a.episodes, scale)
    if a.steps % a.score_every:
        p.error(f"--steps ({a.steps}) must be a multiple of --score-every ({a.score_every})")
    fit, predict, opt_init = make_fit(inputs, mean_u, a.lr, a.batch, a.score_every)

    def action_fn(a_base, z, task, key, actor_p, lang_p):
        del key
        return learner.combine(a_base, mean_u(actor_p, inputs(lang_p, z, a_base, jnp.maximum(task, 0))), scale)

    evaluate = jax.jit(make_evaluator(ws, base_reset, base_act, a.episodes, action_fn=action_fn))
    key = jax.random.PRNGKey(a.seed)
    k_init, k_eval, k_hold, key = jax.random.split(key, 4)
    k_a, k_l = jax.random.split(k_init)
    actor_p, lang_p = actor_init(k_a), learner.init(k_l).params.lang  # the projection stays at its init

    def ev(actor_p):
        r = evaluate(k_eval, actor_p, lang_p)
        rate, n = task_rates(r.success, r.feasible)
        return {"mean": float(rate.mean()), "per_task": dict(zip(NAMES, map(float, rate))),
                "feasible": dict(zip(NAMES, map(int, n)))}

    def show(tag, e, extra=""):
        per = " ".join(f"{v:.2f}" for v in e["per_task"].values())
        print(f"{tag:10s} eval mean {e['mean']:.3f} [{per}]{extra}", flush=True)

    t0 = time.perf_counter()
    table = {"args": vars(a), "residual_scale": scale, "hidden": list(cfg.learner.hidden), "rounds": []}
    table["base"] = e = ev(actor_p)  # the zero residual: the base policy on the evaluation layouts
    show("base", e, f" ({time.perf_counter() - t0:.0f} s)")
    hold = None
    if a.holdout_episodes:
        collect_hold = make_collector(ws, base_reset, base_act, learner, inputs, mean_u, a.holdout_episodes, scale)
        hold = flatten(collect_hold(k_hold, actor_p, lang_p))  # the zero residual: the base policy's states
    data = None
    for r in range(a.rounds):
        k_c, k_f, key = jax.random.split(jax.random.fold_in(key, r), 3)
        rows = flatten(collect(k_c, actor_p, lang_p))
        on_policy = score(predict, actor_p, lang_p, rows)
        data = rows if data is None else {k: np.concatenate([data[k], rows[k]]) for k in data}
        dev = {k: jnp.asarray(v) for k, v in data.items()}
        opt_state, curve, losses = opt_init(actor_p), [], []
        for i in range(a.steps // a.score_every):  # the held-out error along the fit: where memorising starts
            actor_p, opt_state, l_i = fit(jax.random.fold_in(k_f, i), actor_p, opt_state, lang_p, dev)
            losses.append(np.asarray(l_i))
            if hold is not None:
                curve.append(((i + 1) * a.score_every, score(predict, actor_p, lang_p, hold)["r2_pos"]))
        losses = np.concatenate(losses)
        fitted = score(predict, actor_p, lang_p, rows)
        e = ev(actor_p)
        rec = {"round": r, "rows": int(len(data["task"])), "on_policy_before_fit": on_policy,
               "after_fit_same_rows": fitted, "final_loss": float(np.asarray(losses)[-100:].mean()), "eval": e,
               "holdout_r2_along_fit": curve}
        held = ""
        if hold is not None:
            rec["holdout"] = score(predict, actor_p, lang_p, hold)
            rec["holdout_per_task_mean_r2"] = per_task_mean_r2(data, hold)
            best = max(curve, key=lambda c: c[1])
            held = (f", held-out base states R2 {rec['holdout']['r2_pos']:.2f} (best {best[1]:.2f} after "
                    f"{best[0]} steps; the task's mean alone: {rec['holdout_per_task_mean_r2']:.2f})")
        table["rounds"].append(rec)
        show(f"round {r}", e, f"; on-policy R2 {on_policy['r2_pos']:.2f} (mse {on_policy['mse']:.3f} vs zero "
             f"{on_policy['zero_mse']:.3f}), after fit R2 {fitted['r2_pos']:.2f}{held}; {rec['rows']} rows; "
             f"{time.perf_counter() - t0:.0f} s")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(table, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
