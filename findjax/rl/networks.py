"""Pure-JAX networks as ``(init, apply)`` pairs over plain pytrees (dicts and tuples of arrays).

- :func:`make_mlp`: dense layers with optional LayerNorm after each hidden layer, ReLU (or a given activation).
- :func:`make_ensemble`: ``num`` independent copies of a network as one stacked parameter pytree, applied with
  ``jax.vmap`` (the same shape as flax's ``nn.vmap`` ensembles in RLPD, without flax).
- :func:`make_critic`: the ``num_q``-head Q ensemble ``Q_i(x, a)``, output ``[num_q, ...]``.
- :func:`make_residual_actor`: tanh-squashed Gaussian over a unit-box residual ``u in (-1, 1)^A``. Its mean head's
  weights and bias start at exactly zero, so the mean correction ``tanh(0) = 0`` is exactly zero at init; the
  log-std head starts at ``log(init_std)`` with zero weights, so exploration starts small and equal everywhere.

Every ``apply`` works on any leading batch shape ``[..., in]``. Parameters are float32; ``compute_dtype``
(``make_mlp`` / ``make_critic``) runs the matmuls and stores the activations in another dtype (bfloat16: half
the activation memory traffic), with LayerNorm's statistics in float32 and the output returned as float32.
"""
from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp

Params = Any
LN_EPS = 1e-6  # flax.linen.LayerNorm's default, so the benchmark compares like with like


class Network(NamedTuple):
    init: Callable[[jax.Array], Params]
    apply: Callable[..., jax.Array]


def dense_init(key: jax.Array, n_in: int, n_out: int, scale: float = 1.0) -> dict:
    """LeCun-normal weights (variance ``scale / n_in``), zero bias."""
    w = jax.random.normal(key, (n_in, n_out), jnp.float32) * jnp.sqrt(scale / n_in)
    return {"w": w, "b": jnp.zeros((n_out,), jnp.float32)}


def dense(p: dict, x: jax.Array) -> jax.Array:
    """``x @ w + b`` in ``x``'s dtype (float32 parameters are cast to it; their gradients come back float32)."""
    if x.dtype == p["w"].dtype:
        return x @ p["w"] + p["b"]
    return x @ p["w"].astype(x.dtype) + p["b"].astype(x.dtype)


def layer_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, eps: float = LN_EPS) -> jax.Array:
    # one pass over x for both moments (as flax does), clamped against cancellation
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.maximum(jnp.mean(jnp.square(x), axis=-1, keepdims=True) - jnp.square(mean), 0.0)
    return (x - mean) * jax.lax.rsqrt(var + eps) * scale + bias


_layer_norm = layer_norm  # make_mlp's keyword argument shadows the function's name


def make_mlp(
    in_dim: int,
    hidden: Sequence[int],
    out_dim: int | None,
    *,
    layer_norm: bool = False,
    activation: Callable[[jax.Array], jax.Array] = jax.nn.relu,
    final_scale: float = 1.0,
    compute_dtype: Any = None,
) -> Network:
    """MLP ``in_dim -> hidden... -> out_dim``; ``out_dim=None`` returns the last hidden activation (a trunk).

    Each hidden layer is ``activation(LayerNorm(dense(x)))`` when ``layer_norm`` else ``activation(dense(x))``.
    ``final_scale=0`` zero-initialises the output layer's weights (its bias is always zero). ``compute_dtype``
    (e.g. ``jnp.bfloat16``; None: the input's): the dtype of the matmuls and the hidden activations; LayerNorm's
    moments are taken in float32 and the result is returned as float32. The input is cast too, so in bfloat16
    its values keep 8 significant bits (a position of 0.5 m to ~2 mm).
    """
    hidden = tuple(int(h) for h in hidden)
    cdt = None if compute_dtype is None else jnp.dtype(compute_dtype)
    if cdt is not None and not jnp.issubdtype(cdt, jnp.floating):
        raise ValueError(f"make_mlp: compute_dtype must be a floating dtype, got {cdt}")
    if in_dim <= 0 or any(h <= 0 for h in hidden):
        raise ValueError(f"make_mlp: in_dim and hidden sizes must be positive, got in_dim={in_dim}, hidden={hidden}")
    dims = (int(in_dim),) + hidden

    def init(key):
        keys = jax.random.split(key, len(hidden) + 1)
        layers = []
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
            layer = dense_init(keys[i], a, b)
            if layer_norm:
                layer["ln_scale"] = jnp.ones((b,), jnp.float32)
                layer["ln_bias"] = jnp.zeros((b,), jnp.float32)
            layers.append(layer)
        params = {"hidden": tuple(layers)}
        if out_dim is not None:
            out = dense_init(keys[-1], dims[-1], out_dim)
            out["w"] = out["w"] * final_scale
            params["out"] = out
        return params

    def apply(params, x):
        if cdt is not None:
            x = x.astype(cdt)
        for layer in params["hidden"]:
            x = dense(layer, x)
            if layer_norm:
                x = _layer_norm(x.astype(jnp.float32), layer["ln_scale"], layer["ln_bias"]).astype(x.dtype)
            x = activation(x)
        if out_dim is not None:
            x = dense(params["out"], x)
        return x if cdt is None else x.astype(jnp.float32)

    return Network(init, apply)


def make_ensemble(net: Network, num: int) -> Network:
    """``num`` independently initialised copies of ``net`` as one stacked pytree (leading axis ``num``).

    ``apply(params, *args)`` broadcasts the same inputs to every member and returns ``[num, ...]``.
    """
    if num <= 0:
        raise ValueError(f"make_ensemble: num must be positive, got {num}")

    def init(key):
        return jax.vmap(net.init)(jax.random.split(key, num))

    def apply(params, *args):
        return jax.vmap(lambda p: net.apply(p, *args))(params)

    return Network(init, apply)


def make_critic(x_dim: int, act_dim: int, hidden: Sequence[int], num_q: int, *, layer_norm: bool = True,
                compute_dtype: Any = None) -> Network:
    """Ensemble critic: ``apply(params, x, a) -> [num_q, ...]`` (Q of each head for input ``concat(x, a)``;
    float32 whatever ``compute_dtype`` the heads run in)."""
    head = make_mlp(x_dim + act_dim, hidden, 1, layer_norm=layer_norm, compute_dtype=compute_dtype)
    ens = make_ensemble(Network(head.init, lambda p, xa: head.apply(p, xa)[..., 0]), num_q)

    def apply(params, x, a):
        return ens.apply(params, jnp.concatenate([x, a], axis=-1))

    return Network(ens.init, apply)


def subset_heads(params: Params, idx: jax.Array) -> Params:
    """The ensemble members ``idx`` of a stacked parameter pytree (for REDQ's random target subset)."""
    return jax.tree.map(lambda p: p[idx], params)


class ResidualActor(NamedTuple):
    init: Callable[[jax.Array], Params]
    apply: Callable[[Params, jax.Array], tuple[jax.Array, jax.Array]]  # -> (mean, log_std), pre-tanh
    sample: Callable[[jax.Array, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]  # -> (u, log_prob)
    mode: Callable[[jax.Array], jax.Array]  # mean -> tanh(mean)


def tanh_log_det(pre: jax.Array) -> jax.Array:
    """``log(1 - tanh(pre)^2)`` computed stably, ``= 2 (log 2 - pre - softplus(-2 pre))``."""
    return 2.0 * (math.log(2.0) - pre - jax.nn.softplus(-2.0 * pre))


def tanh_gaussian_sample(mean: jax.Array, log_std: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Reparameterised sample ``u = tanh(mean + std * eps)`` and its log-density (summed over the last axis)."""
    eps = jax.random.normal(key, mean.shape, mean.dtype)
    pre = mean + jnp.exp(log_std) * eps
    log_prob = -0.5 * jnp.square(eps) - log_std - 0.5 * math.log(2.0 * math.pi) - tanh_log_det(pre)
    return jnp.tanh(pre), jnp.sum(log_prob, axis=-1)


def make_residual_actor(
    in_dim: int,
    act_dim: int,
    hidden: Sequence[int],
    *,
    layer_norm: bool = False,
    init_std: float = 0.05,
    log_std_min: float = -10.0,
    log_std_max: float = 2.0,
    fixed_std: float | None = None,
) -> ResidualActor:
    """Tanh-Gaussian residual actor; ``apply(params, x) -> (mean, log_std)`` of the pre-tanh Gaussian.

    The mean head is zero-initialised (mean residual exactly 0 at init). With ``fixed_std`` the std is a constant
    (ResFiT's fixed exploration noise) and there is no log-std head; otherwise a learned head starts at
    ``log(init_std)`` and is clipped to ``[log_std_min, log_std_max]``.
    """
    if not (init_std > 0 and (fixed_std is None or fixed_std > 0)):
        raise ValueError(f"make_residual_actor: init_std/fixed_std must be > 0, got {init_std}, {fixed_std}")
    init_log_std = math.log(fixed_std if fixed_std is not None else init_std)
    if not log_std_min <= init_log_std <= log_std_max:
        raise ValueError(f"make_residual_actor: log(init_std)={init_log_std:.3f} outside "
                         f"[{log_std_min}, {log_std_max}]")
    trunk = make_mlp(in_dim, hidden, None, layer_norm=layer_norm)
    h = int(hidden[-1])

    def init(key):
        params = {
            "trunk": trunk.init(key),
            "mean": {"w": jnp.zeros((h, act_dim), jnp.float32), "b": jnp.zeros((act_dim,), jnp.float32)},
        }
        if fixed_std is None:
            params["log_std"] = {"w": jnp.zeros((h, act_dim), jnp.float32),
                                 "b": jnp.full((act_dim,), init_log_std, jnp.float32)}
        return params

    def apply(params, x):
        feat = trunk.apply(params["trunk"], x)
        mean = dense(params["mean"], feat)
        if fixed_std is None:
            log_std = jnp.clip(dense(params["log_std"], feat), log_std_min, log_std_max)
        else:
            log_std = jnp.full_like(mean, init_log_std)
        return mean, log_std

    return ResidualActor(init, apply, tanh_gaussian_sample, jnp.tanh)
