"""The residual learner online on a reach-and-grasp probe shaped like the simulator's tasks, on CPU in minutes.

    python experiments/residual_probe.py --gain 0.03 --t-max 300 --variants "preset:actor_lr=1e-6;a1e5:actor_lr=1e-5"
    python experiments/residual_probe.py --gain 0.03 --t-max 300 --demos 256 --variants "bc:actor_lr=1e-5,bc_weight=1"

Why: on the H100 (experiments/RESULTS.md, "Training") every actor faster than ResFiT's 1e-6 drove the executed
correction to the edge of its box and the base policy's success fell from ~0.58 to ~0.2. This probe keeps the
parts of that setting the learner sees and drops the physics, so a variant can be tried in minutes:

- the hand: a point in 3-D that moves ``--gain`` of the way to its commanded target per step (at most 2 cm) plus
  1 mm of noise (0.15: episodes of 25-40 steps; 0.03: ~150, the simulator's length); the object: a point drawn
  uniformly in a 20 cm cube each episode; the hand starts 10-15 cm from it;
- the base policy commands ``object + bias + jitter`` (bias fixed, jitter drawn per episode: the simulated base's
  systematic offset and per-episode jitter, ``findjax.policy.base.Imperfection``); the residual adds at most
  ``residual_scale * delta_range`` = 3 cm per axis, as in the simulator's action space. With ``--approach`` it
  first commands a point 6 cm above that (a second waypoint, told apart from the grasp only by the command);
- a waypoint is reached when the hand is within 3 mm of the *executed* command and moving < 1 mm per step (the
  scripted policies' rule for a still waypoint, reached against the executed command); at the grasp waypoint it
  succeeds if the hand is then within ``--tol`` of the object; the episode then ends with reward 1 or 0, or at
  ``--t-max`` steps with 0;
- ``--obs-base`` puts the base's command in the observation, so the critic sees it too (the actor always does);
  ``--demos N`` records N episodes of the unbiased command into an offline buffer, their base actions those of
  the base at the same states, for ``hparams.offline_fraction`` of every batch and the BC term (``hparams.bc_weight``);
- the learner: findjax's REDQ residual (10 heads, LayerNorm critics, the presets' fixed std 0.05, no entropy
  term) on the identity encoder of ``[object - hand, hand]``, the critic gate, ``--utd`` critic updates per
  vectorised step of ``--envs`` episodes in parallel; episodes reset on the spot (the loop's next task).

Each variant (``name:field=value,...`` over ``findjax.rl.config.Hparams``) is trained from the same seed and state
(so variants split over several commands compare as if run in one) and evaluated every ``--eval-every`` steps on
``--eval-episodes`` fresh episodes with the mean residual behind the gate (as the training runs' independent
evaluation), beside the base policy on the same episodes. Printed per point: success, the training episodes'
success since the last point, the executed correction's mean norm (cm), the share of steps the gate let the
correction through, the ensemble's mean Q on the batch, and the actor's unit residual |u| (1 = the box's edge).
"""
from __future__ import annotations

import argparse
import json
import time

import findjax  # noqa: F401  (sets XLA_FLAGS for CPU before jax starts)
import jax
import jax.numpy as jnp
import numpy as np

from findjax.policy import residual
from findjax.rl import config, redq, replay

BIAS = (0.008, -0.006, 0.004)   # metres: the base's fixed offset (|b| = 1.08 cm)
JITTER = 0.004                   # metres per axis, drawn per episode
GAIN, MAX_MOVE, NOISE = 0.15, 0.02, 0.001
GRASP_DIST, STILL = 0.003, 0.001
T_MAX = 100
BOX = 0.3                        # action box half-width per position axis (delta_range = BOX)
APPROACH_HEIGHT = 0.06           # --approach: the base first goes 6 cm above the object (a waypoint the critic
                                 # can tell apart from the grasp only by the command itself)


def parse_variants(text: str) -> list[tuple[str, dict]]:
    out = []
    for item in filter(None, (s.strip() for s in text.split(";"))):
        name, _, rest = item.partition(":")
        kv = {}
        for pair in filter(None, rest.split(",")):
            k, _, v = pair.partition("=")
            if k not in config.Hparams._fields:
                raise SystemExit(f"variant {name!r}: unknown hparam {k!r}; known: {list(config.Hparams._fields)}")
            kv[k] = float(v)
        out.append((name, kv))
    return out


DEFAULT_VARIANTS = ("preset:actor_lr=1e-6;"
                    "a1e5:actor_lr=1e-5;"
                    "a1e4:actor_lr=1e-4;"
                    "x6_a1e5:actor_lr=1e-5,explore_scale=6;"
                    "x6_a1e4:actor_lr=1e-4,explore_scale=6")


def make_probe(tol: float, approach: bool, obs_base: bool, gain: float = GAIN, t_max: int = T_MAX):
    """The problem's pure functions: ``(space, new_episode(key), base_action(ep), expert_action(ep, key),
    obs(ep), step(ep, a, key) -> (ep, reward, done))``, one episode each (vmap them)."""
    bias = jnp.asarray(BIAS, jnp.float32)
    above = jnp.asarray((0.0, 0.0, APPROACH_HEIGHT if approach else 0.0), jnp.float32)

    def new_episode(key):
        k_o, k_j, k_p = jax.random.split(key, 3)
        o = jax.random.uniform(k_o, (3,), minval=-0.1, maxval=0.1)
        j = JITTER * jax.random.normal(k_j, (3,))
        d = jax.random.normal(k_p, (3,))
        p = o + d / jnp.linalg.norm(d) * jax.random.uniform(k_p, (), minval=0.10, maxval=0.15)
        # phase 0: above the object (skipped without --approach), phase 1: at it
        return dict(o=o, w=o + bias + j, p=p, t=jnp.int32(0), phase=jnp.int32(0 if approach else 1))

    def base_action(ep):
        return ep["w"] + jnp.where(ep["phase"] == 0, above, 0.0)

    def expert_action(ep, key):  # the base without its bias and jitter, 1 mm of command noise
        return ep["o"] + jnp.where(ep["phase"] == 0, above, 0.0) + 0.001 * jax.random.normal(key, (3,))

    def obs(ep):
        parts = [ep["o"] - ep["p"], ep["p"]]
        if obs_base:  # the base's command in the observation: the critic then sees it too
            parts.append(base_action(ep) - ep["p"])
        return jnp.concatenate(parts)

    def step(ep, a, key):
        move = jnp.clip(gain * (a - ep["p"]), -MAX_MOVE, MAX_MOVE)
        p = ep["p"] + move + NOISE * jax.random.normal(key, (3,))
        speed = jnp.linalg.norm(p - ep["p"])
        t = ep["t"] + 1
        reached = (jnp.linalg.norm(p - a) < GRASP_DIST) & (speed < STILL)
        grasp = reached & (ep["phase"] == 1)
        success = grasp & (jnp.linalg.norm(p - ep["o"]) < tol)
        done = grasp | (t >= t_max)
        phase = jnp.where(reached, 1, ep["phase"])
        return dict(ep, p=p, t=t, phase=phase), success.astype(jnp.float32), done

    space = config.box_space((-BOX,) * 3, (BOX,) * 3)  # delta_range: half the box, BOX per axis
    return space, new_episode, base_action, expert_action, obs, step


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variants", default=DEFAULT_VARIANTS,
                   help="'name:hparam=value,...;name2:...' (findjax.rl.config.Hparams fields)")
    p.add_argument("--steps", type=int, default=8000, help="vectorised steps per variant")
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--utd", type=int, default=4, help="critic updates per vectorised step")
    p.add_argument("--actor-every", type=int, default=4)
    p.add_argument("--hidden", type=int, default=128)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--warmup", type=float, default=2000, help="critic updates before the actor moves "
                   "(hparams.actor_warmup unless a variant sets it)")
    p.add_argument("--approach", action="store_true", help="two waypoints: above the object, then at it")
    p.add_argument("--obs-base", action="store_true", help="append the base's command (relative to the hand) to "
                   "the observation, so the critic sees it too (the actor always does)")
    p.add_argument("--gain", type=float, default=GAIN, help="share of the way to the command moved per step "
                   "(0.15: episodes of ~25-40 steps; 0.03: ~130-200, the simulator's task lengths)")
    p.add_argument("--t-max", type=int, default=T_MAX, help="steps before an episode times out")
    p.add_argument("--demos", type=int, default=0, help="expert episodes in an offline buffer (each batch's "
                   "hparams.offline_fraction, 0.5 by default, comes from it; the paper: 50 per task)")
    p.add_argument("--tol", type=float, default=0.012, help="metres: grasp success radius")
    p.add_argument("--eval-every", type=int, default=1000)
    p.add_argument("--eval-episodes", type=int, default=512)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="JSON of every variant's curve")
    a = p.parse_args(argv)

    space, new_episode, base_action, expert_fn, obs_fn, step_fn = make_probe(
        a.tol, a.approach, a.obs_base, a.gain, a.t_max)
    cfg = config.LearnerConfig(action_space=space, encoder="identity", obs_dim=9 if a.obs_base else 6,
                               proprio_dim=0, lang_dim=0,
                               hidden=(a.hidden, a.hidden), num_q=10, num_min_q=2, utd=a.utd,
                               actor_every=a.actor_every, batch_size=a.batch, fixed_std=0.05,
                               learn_temperature=False, backup_entropy=False)
    learner = redq.make_learner(cfg)
    policy = residual.make_residual_policy(learner)
    spec = replay.spec_from_config(cfg)
    zeros0 = jnp.zeros((a.envs, 0))
    task0 = jnp.zeros((a.envs,), jnp.int32)

    def env_step(carry, key, hp):
        ls, buf, demos, eps = carry
        k_act, k_step, k_new, k_upd = jax.random.split(key, 4)
        o = jax.vmap(obs_fn)(eps)
        ab = jax.vmap(base_action)(eps)
        a_exec, info = policy.act(ls.params, o, None, None, ab, k_act, hp, True)
        nxt, r, d = jax.vmap(step_fn)(eps, a_exec, jax.random.split(k_step, a.envs))
        tr = replay.Transition(o, zeros0, task0, ab, a_exec, r, d.astype(jnp.float32), jax.vmap(obs_fn)(nxt),
                               zeros0, jax.vmap(base_action)(nxt))
        buf = replay.insert(buf, tr)
        fresh = jax.vmap(new_episode)(jax.random.split(k_new, a.envs))
        eps = jax.tree.map(lambda f, n: jnp.where(d.reshape(d.shape + (1,) * (f.ndim - 1)), f, n), fresh, nxt)
        ready = buf.size >= 4 * a.batch

        def upd(s):
            frac = jnp.where(demos.size > 0, hp.offline_fraction, 0.0)
            s, m = learner.update(s, replay.make_batch_fn(demos, buf, a.batch, frac),
                                  k_upd, hp._replace(offline_fraction=frac))
            return s, m["q_mean"]

        ls, q = jax.lax.cond(ready, upd, lambda s: (s, jnp.float32(0.0)), ls)
        return (ls, buf, demos, eps), (q, jnp.linalg.norm(a_exec - ab, axis=-1).mean(),
                                        jnp.mean(info.accepted), jnp.mean(jnp.abs(info.u)), jnp.sum(r), jnp.sum(d))

    @jax.jit
    def train_chunk(carry, key, hp):
        return jax.lax.scan(lambda c, k: env_step(c, k, hp), carry, jax.random.split(key, a.eval_every))

    @jax.jit
    def evaluate(params, key, hp, use_residual):
        eps = jax.vmap(new_episode)(jax.random.split(key, a.eval_episodes))

        def body(c, k):
            eps, alive, succ, corr, acc = c
            o, ab = jax.vmap(obs_fn)(eps), jax.vmap(base_action)(eps)
            a_exec, info = policy.act(params, o, None, None, ab, k, hp, False)
            a_exec = jnp.where(use_residual, a_exec, ab)
            nxt, r, d = jax.vmap(step_fn)(eps, a_exec, jax.random.split(k, a.eval_episodes))
            corr = corr + jnp.sum(alive * jnp.linalg.norm(a_exec - ab, axis=-1))
            acc = acc + jnp.sum(alive * (info.accepted & use_residual))
            succ = succ + alive * r
            eps = jax.tree.map(lambda x, y: jnp.where(alive.reshape(alive.shape + (1,) * (x.ndim - 1)) > 0, y, x),
                               eps, nxt)
            return (eps, alive * (1.0 - d), succ, corr, acc), jnp.sum(alive)

        n = a.eval_episodes
        init = (eps, jnp.ones(n), jnp.zeros(n), jnp.float32(0), jnp.float32(0))
        (_, _, succ, corr, acc), alive = jax.lax.scan(body, init, jax.random.split(key, a.t_max))
        steps = jnp.sum(alive)
        return jnp.mean(succ), corr / steps, acc / steps

    @jax.jit
    def record_demos(key):
        """``--demos`` episodes of the unbiased command, every step a transition as online, their base actions
        those of the base at the same state and phase (the simulator's relabelling at the demonstrator's phase).
        -> (buffer, the demonstrations' success rate)."""
        buf = replay.init(spec, max(1, a.demos * a.t_max))
        if a.demos == 0:
            return buf, jnp.float32(0.0)
        k0, k1 = jax.random.split(key)
        n = a.demos
        eps = jax.vmap(new_episode)(jax.random.split(k0, n))

        def body(c, k):
            buf, eps, alive, succ = c
            o, ab = jax.vmap(obs_fn)(eps), jax.vmap(base_action)(eps)
            ax = jax.vmap(expert_fn)(eps, jax.random.split(k, n))
            nxt, r, d = jax.vmap(step_fn)(eps, ax, jax.random.split(jax.random.fold_in(k, 1), n))
            tr = replay.Transition(o, jnp.zeros((n, 0)), jnp.zeros((n,), jnp.int32), ab, ax, r,
                                   d.astype(jnp.float32), jax.vmap(obs_fn)(nxt), jnp.zeros((n, 0)),
                                   jax.vmap(base_action)(nxt))
            buf = replay.insert(buf, tr, alive > 0)
            eps = jax.tree.map(lambda x, y: jnp.where(alive.reshape(alive.shape + (1,) * (x.ndim - 1)) > 0, y, x),
                               eps, nxt)
            return (buf, eps, alive * (1.0 - d), succ + alive * r), None

        (buf, _, _, succ), _ = jax.lax.scan(body, (buf, eps, jnp.ones(n), jnp.zeros(n)),
                                            jax.random.split(k1, a.t_max))
        return buf, jnp.mean(succ)

    demos, demo_success = record_demos(jax.random.PRNGKey(a.seed + 1000))
    if a.demos:
        print(f"demonstrations: {a.demos} expert episodes, {int(demos.size)} transitions, success "
              f"{float(demo_success):.3f}", flush=True)
    results = {}
    print(f"probe: bias {np.linalg.norm(BIAS) * 100:.2f} cm, jitter {JITTER * 100:.1f} cm/axis, tol "
          f"{a.tol * 100:.1f} cm, gain {a.gain}, time limit {a.t_max}, approach "
          f"{a.approach}, base in obs {a.obs_base}; "
          f"{a.envs} envs, UTD {a.utd}, actor every "
          f"{a.actor_every}, batch {a.batch}, hidden {a.hidden}x2, {a.steps} steps per variant", flush=True)
    for name, kv in parse_variants(a.variants):
        kv = dict(dict(actor_warmup=a.warmup, init_temperature=1e-6, critic_lr=3e-4), **kv)
        hp = config.default_hparams(cfg, **kv)
        key = jax.random.PRNGKey(a.seed)
        k_init, k_eps, k_train, k_eval = jax.random.split(key, 4)
        ls = learner.init(k_init, hp)
        carry = (ls, replay.init(spec, 200_000), demos, jax.vmap(new_episode)(jax.random.split(k_eps, a.envs)))
        base_succ = float(evaluate(ls.params, k_eval, hp, False)[0])
        curve = []
        t0 = time.perf_counter()
        for i in range(a.steps // a.eval_every):
            carry, (q, corr, acc, u, r, d) = train_chunk(carry, jax.random.fold_in(k_train, i), hp)
            s, ecorr, eacc = (float(x) for x in evaluate(carry[0].params, k_eval, hp, True))
            row = dict(step=(i + 1) * a.eval_every, transitions=(i + 1) * a.eval_every * a.envs,
                       updates=int(carry[0].step), success=s, base=base_succ, eval_correction_cm=100 * ecorr,
                       eval_accepted=eacc, train_success=float(jnp.sum(r) / jnp.maximum(jnp.sum(d), 1)),
                       q_mean=float(q[-1]), u_abs=float(u[-100:].mean()))
            curve.append(row)
            print(f"{name:>10} step {row['step']:>6} ({row['updates']:>6} updates): success {s:.3f} (base "
                  f"{base_succ:.3f}), train {row['train_success']:.3f}, correction {row['eval_correction_cm']:.2f} "
                  f"cm, gate open {eacc:.2f}, Q {row['q_mean']:.3f}, |u| {row['u_abs']:.2f} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
        results[name] = dict(hparams=kv, curve=curve)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(dict(args=vars(a), results=results), f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
