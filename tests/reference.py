"""Independent NumPy references: brute-force pair sums and the hand-derived SPH formulas.

Nothing here calls vsph_jax's kernels or autodiff; these are the cross-checks.
"""
import math

import numpy as np


def cubic_spline(r, h, dim):
    c = {1: 2.0 / 3.0, 2: 10.0 / (7.0 * math.pi), 3: 1.0 / math.pi}[dim] / h**dim
    q = r / h
    return c * np.where(q <= 1, 1 - 1.5 * q**2 + 0.75 * q**3, np.where(q <= 2, 0.25 * (2 - q) ** 3, 0.0))


def cubic_spline_dwdr(r, h, dim):
    c = {1: 2.0 / 3.0, 2: 10.0 / (7.0 * math.pi), 3: 1.0 / math.pi}[dim] / h**dim
    q = r / h
    return c / h * np.where(q <= 1, -3 * q + 2.25 * q**2, np.where(q <= 2, -0.75 * (2 - q) ** 2, 0.0))


def displacements(pos, lengths):
    """x_a - x_b for all pairs, minimum image along axes with a finite length (None = bounded)."""
    d = pos[:, None, :] - pos[None, :, :]
    for ax, L in enumerate(lengths):
        if L is not None:
            d[..., ax] -= L * np.round(d[..., ax] / L)
    return d


def grad_w(d, h, dim):
    r = np.linalg.norm(d, axis=-1)
    safe = np.where(r > 0, r, 1.0)
    return (np.where(r > 0, cubic_spline_dwdr(r, h, dim) / safe, 0.0))[..., None] * d


def density(pos, mass, h, lengths, offset=None):
    dim = pos.shape[1]
    r = np.linalg.norm(displacements(pos, lengths), axis=-1)
    rho = cubic_spline(r, h, dim) @ mass
    return rho if offset is None else rho + offset


def tait_pressure(rho, rho0, stiffness, gamma, tension_ok):
    p = stiffness * ((rho / rho0) ** gamma - 1.0)
    return np.where(tension_ok | (p >= 0), p, 0.0)


def pressure_force(pos, mass, rho, p, h, lengths):
    """Eq. (31) with finite-k pressure: f_a = -m_a sum_b m_b (P_a/rho_a^2 + P_b/rho_b^2) grad_a W_ab."""
    dim = pos.shape[1]
    g = grad_w(displacements(pos, lengths), h, dim)
    coef = mass[:, None] * mass[None, :] * (p / rho**2)[:, None] + mass[:, None] * mass[None, :] * (p / rho**2)[None, :]
    return -np.einsum("ab,abk->ak", coef, g)


def morris_force(pos, vel, mass, rho, h, nu, lengths, active_pairs, weight=1.0):
    dim = pos.shape[1]
    d = displacements(pos, lengths)
    r = np.linalg.norm(d, axis=-1)
    dwdr = cubic_spline_dwdr(r, h, dim)
    c = mass[:, None] * mass[None, :] * nu * (rho[:, None] + rho[None, :]) / (rho[:, None] * rho[None, :]) * (
        -r * dwdr) / (r**2 + 0.01 * h**2)
    c = np.where(active_pairs, c * weight, 0.0)
    v_ab = vel[:, None, :] - vel[None, :, :]
    return -np.einsum("ab,abk->ak", c, v_ab)


def monaghan_force(pos, vel, mass, rho, h, alpha, c0, lengths, active_pairs):
    dim = pos.shape[1]
    d = displacements(pos, lengths)
    r2 = np.sum(d * d, axis=-1)
    v_ab = vel[:, None, :] - vel[None, :, :]
    vx = np.sum(v_ab * d, axis=-1)
    mu = h * vx / (r2 + 0.01 * h**2)
    rho_bar = 0.5 * (rho[:, None] + rho[None, :])
    pi_ab = np.where(vx < 0, -alpha * c0 * mu / rho_bar, 0.0)
    pi_ab = np.where(active_pairs, pi_ab, 0.0)
    g = grad_w(d, h, dim)
    return -np.einsum("ab,abk->ak", mass[:, None] * mass[None, :] * pi_ab, g)


def hyperviscous_force(pos, vel, mass, rho, h, nu4, lengths, fluid):
    """-nu_4 L^T M L v per component: L the matrix of Morris's Laplacian over fluid-fluid pairs,
    L_ab = (m_b/rho_b) F_ab (a != b), L_aa = -sum_b L_ab, F_ab = -2 r W'(r) / (r^2 + 0.01 h^2); M the fluid masses."""
    dim = pos.shape[1]
    d = displacements(pos, lengths)
    r = np.linalg.norm(d, axis=-1)
    f = -2.0 * r * cubic_spline_dwdr(r, h, dim) / (r**2 + 0.01 * h**2)
    both = fluid[:, None] & fluid[None, :] & ~np.eye(len(pos), dtype=bool)
    lap = np.where(both, f * (mass / rho)[None, :], 0.0)
    lap -= np.diag(lap.sum(axis=1))
    m = np.where(fluid, mass, 0.0)
    return -nu4 * lap.T @ (m[:, None] * (lap @ vel))
