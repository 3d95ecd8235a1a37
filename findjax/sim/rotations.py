"""Quaternion helpers (w, x, y, z), pure jax.numpy, safe at zero norm."""
from __future__ import annotations

import jax.numpy as jnp

EPS = 1e-9


def normalize(q: jnp.ndarray) -> jnp.ndarray:
    n = jnp.linalg.norm(q, axis=-1, keepdims=True)
    return q / jnp.maximum(n, EPS)


def mul(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def conj(q: jnp.ndarray) -> jnp.ndarray:
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def to_mat(q: jnp.ndarray) -> jnp.ndarray:
    w, x, y, z = jnp.moveaxis(normalize(q), -1, 0)
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def from_axis_angle(axis: jnp.ndarray, angle: jnp.ndarray) -> jnp.ndarray:
    axis = axis / jnp.maximum(jnp.linalg.norm(axis, axis=-1, keepdims=True), EPS)
    half = 0.5 * jnp.asarray(angle)[..., None]
    return jnp.concatenate([jnp.cos(half), jnp.sin(half) * axis], axis=-1)


def to_rotvec(q: jnp.ndarray) -> jnp.ndarray:
    """Rotation vector (axis * angle, angle in [0, pi]) of a unit quaternion; the shorter way round."""
    q = normalize(q)
    q = jnp.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = jnp.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * jnp.arctan2(s, q[..., :1])
    scale = jnp.where(s > 1e-7, angle / jnp.maximum(s, 1e-12), 2.0)
    return v * scale


def angle_between(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Angle (radians) of the rotation taking orientation b to orientation a."""
    d = jnp.abs(jnp.sum(normalize(a) * normalize(b), axis=-1))
    return 2.0 * jnp.arccos(jnp.clip(d, 0.0, 1.0))


def tilt(q: jnp.ndarray) -> jnp.ndarray:
    """Angle (radians) between the body's z axis and the world's vertical, for [..., 4] quaternions."""
    q = normalize(q)
    return jnp.arccos(jnp.clip(1.0 - 2.0 * (q[..., 1] ** 2 + q[..., 2] ** 2), -1.0, 1.0))


def yaw(angle: jnp.ndarray) -> jnp.ndarray:
    """Quaternion of a rotation by ``angle`` about world z."""
    half = 0.5 * jnp.asarray(angle)
    z = jnp.zeros_like(half)
    return jnp.stack([jnp.cos(half), z, z, jnp.sin(half)], axis=-1)
