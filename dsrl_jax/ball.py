"""The ambiguity ball ``B = {w : ||w - c|| <= rho}`` (paper eq. proj).

Geometry only: projection, uniform sampling and the normalised projected step.
The worst-case disturbance that lives in the ball is ``dsrl_jax.dro``'s; the
robust rows (``dsrl_jax.rows``) minimise over it too, so both use this module.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dsrl_jax.envs.base import components_mask


def check_rho(rho) -> None:
    """A concrete radius must be finite and >= 0 (a traced one is the caller's)."""
    try:
        value = float(rho)
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError,
            TypeError):
        return
    if not (value >= 0 and value < float("inf")):
        raise ValueError(f"rho (ball radius) must be finite and >= 0, got {rho!r}")


def project_ball(omega: jax.Array, center: jax.Array, rho) -> jax.Array:
    """Paper eq. proj: ``c + rho (w - c) / max(rho, ||w - c||)``.

    Written out rather than with ``optax.projections.projection_l2_ball``, whose
    factor ``rho / sqrt(max(|d|^2, rho^2))`` is 0 / 0 at ``rho = 0`` and rounds
    differently from ``rho / |d|`` (the committed runs use this one).

    ``rho == 0`` is the point ``center``. Finite gradient at ``omega == center``.
    """
    check_rho(rho)
    d = omega - center
    sq = jnp.sum(d**2)
    # sqrt of the sum of squares, finite-gradient at 0; linalg.norm (and so
    # optax.safe_norm) rounds differently, and the committed runs use this.
    norm = jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)
    scale = jnp.where(norm > rho, rho / jnp.where(norm > 0, norm, 1.0), 1.0)
    return center + scale * d


def sample_in_ball(key: jax.Array, center: jax.Array, rho, dims=None) -> jax.Array:
    """A uniformly random point of the ball (restricted to ``dims`` if given)."""
    check_rho(rho)
    n = center.shape[0]
    mask = components_mask(n, dims)
    k_dir, k_rad = jax.random.split(key)
    direction = jax.random.normal(k_dir, (n,)) * mask
    direction = direction / jnp.maximum(jnp.linalg.norm(direction), 1e-12)
    dim = jnp.sum(mask)
    r = rho * jax.random.uniform(k_rad) ** (1.0 / dim)
    return center + r * direction


def normalized(grad: jax.Array) -> jax.Array:
    """``g / ||g||``; zero for a zero gradient, non-finite for a non-finite one
    (so a divergence check downstream sees it instead of a silent zero step)."""
    gnorm = optax.safe_norm(grad, 0.0)
    return jnp.where(gnorm == 0, 0.0, grad / jnp.where(gnorm == 0, 1.0, gnorm))


def projected_step(omega, direction, center, rho, step):
    """``Proj_B(w + step * direction)`` (paper eq. GAupdate's update)."""
    return project_ball(omega + step * direction, center, rho)


def sphere_directions(state_size: int, dims: tuple[int, ...], count: int = 16) -> jax.Array:
    """``count`` unit vectors (count, n) spanning the components ``dims``: a
    ring for two components, a Fibonacci sphere (near-uniform, deterministic)
    for three, fixed random unit vectors beyond; +-1 for one (two vectors)."""
    if count < 1:
        raise ValueError(f"need at least one direction, got {count}")
    d = len(dims)
    if d == 1:
        local = np.array([[1.0], [-1.0]])
    elif d == 2:
        ang = 2 * np.pi * np.arange(count) / count
        local = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    elif d == 3:
        i = np.arange(count) + 0.5
        z = 1 - 2 * i / count
        phi = np.pi * (1 + 5**0.5) * i
        r = np.sqrt(1 - z**2)
        local = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    else:
        local = np.random.default_rng(0).normal(size=(count, d))
        local /= np.linalg.norm(local, axis=1, keepdims=True)
    out = np.zeros((local.shape[0], state_size))
    out[:, list(dims)] = local
    return jnp.asarray(out, jnp.float32)


def random_rotation(key: jax.Array, d: int) -> jax.Array:
    """A uniformly random (Haar) rotation or reflection of R^d: the QR factor of
    a Gaussian matrix, its columns' signs fixed by R's diagonal."""
    q, r = jnp.linalg.qr(jax.random.normal(key, (d, d)))
    return q * jnp.sign(jnp.diagonal(r))[None, :]


def rotated_directions(key: jax.Array, state_size: int, dims: tuple[int, ...],
                       count: int) -> jax.Array:
    """``sphere_directions`` turned by one random rotation of the ``dims``
    components: spread over the sphere like the fixed set (no cap of it left
    empty, as independent draws can leave one), and every direction reachable."""
    base = sphere_directions(state_size, dims, count)
    base = jnp.resize(base, (count, state_size))  # one component's +-1, cycled to count
    idx = jnp.asarray(dims)
    local = base[:, idx] @ random_rotation(key, len(dims)).T
    return jnp.zeros_like(base).at[:, idx].set(local)
