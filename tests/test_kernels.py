"""Kernel normalisation, gradient = autodiff of W, finite gradients at r = 0."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsph_jax.kernels import CubicSpline, WendlandC2, safe_norm

KERNELS = [CubicSpline, WendlandC2]


def _radial_integral(kernel, h):
    """Integral of W over R^d by Gauss-Legendre on [0,h] and [h,2h] (exact for the polynomial pieces)."""
    x, w = np.polynomial.legendre.leggauss(20)
    total = 0.0
    for a, b in ((0.0, h), (h, 2 * h)):
        r = 0.5 * (b - a) * x + 0.5 * (a + b)
        wr = np.asarray(kernel(jnp.asarray(r), jnp.asarray(h)))
        shell = {1: 2.0, 2: 2 * math.pi * r, 3: 4 * math.pi * r**2}[kernel.dim]
        total += 0.5 * (b - a) * np.sum(w * wr * shell)
    return total


@pytest.mark.parametrize("kernel_cls", KERNELS)
@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("h", [0.013, 1.0, 7.5])
def test_normalisation(kernel_cls, dim, h):
    assert abs(_radial_integral(kernel_cls(dim=dim), h) - 1.0) < 1e-6


@pytest.mark.parametrize("kernel_cls", KERNELS)
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_compact_support_and_positivity(kernel_cls, dim):
    k = kernel_cls(dim=dim)
    h = jnp.asarray(0.7)
    r = jnp.linspace(0.0, 3.0, 301) * h
    w = k(r, h)
    assert jnp.all(w[r >= 2 * h] == 0.0)
    assert jnp.all(w[r < 1.99 * h] > 0.0)


@pytest.mark.parametrize("kernel_cls", KERNELS)
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_gradient_equals_autodiff(kernel_cls, dim):
    k = kernel_cls(dim=dim)
    h = jnp.asarray(0.3)
    x = jax.random.uniform(jax.random.PRNGKey(dim), (200, dim), minval=-0.7, maxval=0.7)
    auto = jax.vmap(jax.grad(lambda v: k.of_displacement(v, h)))(x)
    np.testing.assert_allclose(k.gradient(x, h), auto, rtol=1e-10, atol=1e-12)
    # radial derivative against a central difference
    r = jnp.linspace(0.05, 0.59, 50)
    eps = 1e-6
    fd = (k(r + eps, h) - k(r - eps, h)) / (2 * eps)
    np.testing.assert_allclose(k.dw_dr(r, h), fd, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("kernel_cls", KERNELS)
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_finite_at_zero(kernel_cls, dim):
    k = kernel_cls(dim=dim)
    h = jnp.asarray(0.5)
    zero = jnp.zeros((dim,))
    g = jax.grad(lambda v: k.of_displacement(v, h))(zero)
    assert jnp.all(jnp.isfinite(g)) and jnp.all(g == 0.0)
    assert jnp.all(k.gradient(zero, h) == 0.0)
    # gradient with respect to h is finite at r = 0 too
    gh = jax.grad(lambda hh: k.of_displacement(zero, hh))(h)
    assert jnp.isfinite(gh)
    np.testing.assert_allclose(gh, -dim * k(0.0, h) / h, rtol=1e-12)
    # second derivatives (used by forward-over-reverse gradients) are finite
    hess = jax.hessian(lambda v: k.of_displacement(v, h))(zero)
    assert jnp.all(jnp.isfinite(hess))
    assert jnp.all(jnp.isfinite(jax.grad(lambda v: safe_norm(v))(zero)))


def test_rejects_bad_dimension():
    with pytest.raises(ValueError, match="dim"):
        CubicSpline(dim=4)
