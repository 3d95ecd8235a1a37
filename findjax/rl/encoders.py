"""Observation encoders behind one interface: ``Encoder(init, apply, obs_shape, obs_dtype, feature_dim)``.

``apply(params, obs, key=None) -> features [..., feature_dim]``; ``key`` turns on training-time augmentation
(the image encoder's DrQ random shift); ``None`` is the deterministic path used to act and for targets' inputs.

- ``"state"``: the simulation's default, a fixed function of the scene vector z with no parameters. The learner
  does not know z's layout: the caller passes that encoder in (``learner_encoder(cfg)`` in ``train/encoding.py``
  builds it with :func:`make_feature_encoder` over ``state_features`` of ``sim/features.py``).
- ``"image"``: a small CNN in pure JAX over the two camera views, ``obs`` uint8 ``[..., V, H, W, C]``; one conv
  tower per view (DrQ's: 3x3 convs, 32 channels, strides 2-1-1-1, ReLU), the flattened towers concatenated, then
  linear -> LayerNorm -> tanh. Trained through the critic loss (the learner stops its gradient in the actor loss).
- ``"identity"``: ``obs`` already is a feature vector (benchmarks, robot-side precomputed features).
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp

from findjax.rl import networks

Params = Any

# ---------------------------------------------------------------------------------------------------------------
# the interface
# ---------------------------------------------------------------------------------------------------------------
class Encoder(NamedTuple):
    init: Callable[[jax.Array], Params]
    apply: Callable[..., jax.Array]   # (params, obs, key=None) -> [..., feature_dim]
    obs_shape: tuple[int, ...]        # per-sample shape of obs
    obs_dtype: Any
    feature_dim: int


def _no_params(key):
    del key
    return {}


def make_feature_encoder(obs_shape: Sequence[int], fn: Callable[[jax.Array], jax.Array], feature_dim: int,
                         obs_dtype=jnp.float32) -> Encoder:
    """A parameter-free encoder: ``fn(obs [..., *obs_shape]) -> [..., feature_dim]``."""
    obs_shape = tuple(int(s) for s in obs_shape)

    def apply(params, obs, key=None):
        del params, key
        return fn(obs)

    return Encoder(_no_params, apply, obs_shape, obs_dtype, int(feature_dim))


def make_identity_encoder(obs_dim: int) -> Encoder:
    def apply(params, obs, key=None):
        del params, key
        if obs.shape[-1] != obs_dim:
            raise ValueError(f"identity encoder: obs last dimension must be {obs_dim}, got shape {obs.shape}")
        return obs.astype(jnp.float32)

    return Encoder(_no_params, apply, (int(obs_dim),), jnp.float32, int(obs_dim))


def random_shift(images: jax.Array, key: jax.Array, pad: int) -> jax.Array:
    """DrQ augmentation: replicate-pad each image by ``pad`` pixels and crop back at a random integer offset.

    ``images [N, V, H, W, C]``; one offset per sample (shared by its views, as DrQ shifts a stacked observation).
    """
    n, v, h, w, c = images.shape
    padded = jnp.pad(images, ((0, 0), (0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    offsets = jax.random.randint(key, (n, 2), 0, 2 * pad + 1)

    def crop(img, off):
        return jax.lax.dynamic_slice(img, (0, off[0], off[1], 0), (v, h, w, c))

    return jax.vmap(crop)(padded, offsets)


def make_image_encoder(
    image_shape: Sequence[int] = (2, 64, 64, 3),
    channels: Sequence[int] = (32, 32, 32, 32),
    strides: Sequence[int] = (2, 1, 1, 1),
    feature_dim: int = 50,
    shift: int = 4,
) -> Encoder:
    """Small per-view CNN (pure ``lax.conv``) -> linear -> LayerNorm -> tanh, with DrQ random shift when keyed."""
    v, h, w, c = (int(s) for s in image_shape)
    channels, strides = tuple(int(x) for x in channels), tuple(int(s) for s in strides)
    hh, ww = h, w
    for s in strides:
        hh, ww = (hh - 3) // s + 1, (ww - 3) // s + 1
    if hh <= 0 or ww <= 0:
        raise ValueError(f"make_image_encoder: image {h}x{w} too small for strides {strides}")
    flat = v * hh * ww * channels[-1]
    dn = ("NHWC", "HWIO", "NHWC")

    def init_tower(key):
        keys = jax.random.split(key, len(channels))
        layers, cin = [], c
        for k, cout in zip(keys, channels):
            wgt = jax.random.normal(k, (3, 3, cin, cout), jnp.float32) * jnp.sqrt(2.0 / (9 * cin))
            layers.append({"w": wgt, "b": jnp.zeros((cout,), jnp.float32)})
            cin = cout
        return tuple(layers)

    def init(key):
        k_conv, k_out = jax.random.split(key)
        return {
            "towers": jax.vmap(init_tower)(jax.random.split(k_conv, v)),  # stacked over views
            "out": networks.dense_init(k_out, flat, feature_dim),
            "ln_scale": jnp.ones((feature_dim,), jnp.float32),
            "ln_bias": jnp.zeros((feature_dim,), jnp.float32),
        }

    def tower(layers, x):  # x [N, H, W, C] float
        for layer, s in zip(layers, strides):
            x = jax.lax.conv_general_dilated(x, layer["w"], (s, s), "VALID", dimension_numbers=dn) + layer["b"]
            x = jax.nn.relu(x)
        return x.reshape(x.shape[0], -1)

    def apply(params, obs, key=None):
        if tuple(obs.shape[-4:]) != (v, h, w, c):
            raise ValueError(f"image encoder: obs must end in (views, H, W, C)={(v, h, w, c)}, got {obs.shape}")
        lead = obs.shape[:-4]
        x = obs.reshape((-1, v, h, w, c))
        if key is not None and shift > 0:
            x = random_shift(x, key, shift)
        x = x.astype(jnp.float32) / 255.0
        per_view = jax.vmap(tower, in_axes=(0, 1))(params["towers"], x)  # [V, N, flat/V]
        feat = jnp.moveaxis(per_view, 0, 1).reshape(x.shape[0], flat)
        feat = networks.dense(params["out"], feat)
        feat = jnp.tanh(networks.layer_norm(feat, params["ln_scale"], params["ln_bias"]))
        return feat.reshape(lead + (feature_dim,))

    return Encoder(init, apply, (v, h, w, c), jnp.uint8, int(feature_dim))


_STATE_NEEDS_ENCODER = ("the 'state' encoder reads the simulator's scene vector, which the learner does not know: "
                       "pass encoder=learner_encoder(cfg) (train/encoding.py)")


def make_encoder(kind: str, **kwargs) -> Encoder:
    """``"image"`` (kwargs of :func:`make_image_encoder`) | ``"identity"`` (``obs_dim=``)."""
    if kind == "state":
        raise ValueError(f"make_encoder: {_STATE_NEEDS_ENCODER}")
    if kind == "image":
        return make_image_encoder(**kwargs)
    if kind == "identity":
        if "obs_dim" not in kwargs:
            raise ValueError("make_encoder('identity') needs obs_dim")
        return make_identity_encoder(kwargs["obs_dim"])
    raise ValueError(f"make_encoder: unknown kind {kind!r}; known: image, identity (state: passed in)")


def encoder_from_config(cfg, state: Encoder | None = None) -> Encoder:
    """The encoder a :class:`findjax.rl.config.LearnerConfig` names; ``state``: the one to use for ``"state"``."""
    if cfg.encoder == "image":
        return make_image_encoder(cfg.image_shape, cfg.image_channels, cfg.image_strides, cfg.image_feature_dim,
                                  cfg.image_shift)
    if cfg.encoder == "identity":
        return make_identity_encoder(cfg.obs_dim)
    if cfg.encoder == "state":
        if state is None:
            raise ValueError(f"LearnerConfig.encoder='state': {_STATE_NEEDS_ENCODER}")
        return state
    raise ValueError(f"LearnerConfig.encoder={cfg.encoder!r} unknown; known: state, image, identity")
