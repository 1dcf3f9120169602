"""Why the Taylor-Green vortex fails without shifting: the summation density of a stretched lattice.

Two numbers, no simulation: (1) rho/rho0 - 1 of an infinite lattice stretched by s along x and 1/s
along y (same number density), per kernel and h/dx; (2) the summation density of the lattice advected
by the exact Taylor-Green flow (RK4, all pairs, minimum image), whose hyperbolic points stretch it at
the rate 2 pi U / L. The flow is incompressible, so any departure from rho0 is the summation density's
own error, and the weakly compressible scheme turns it into a pressure rho0 c^2 drho/rho.
``--small``: 12 x 12 to t = 0.1.
"""
from __future__ import annotations

import argparse
import itertools
import math
import sys

import numpy as np


def cubic(q):
    return np.where(q <= 1, 1 - 1.5 * q**2 + 0.75 * q**3, 0.25 * np.maximum(2 - q, 0) ** 3) * 10 / (7 * math.pi)


def wendland_c2(q):
    return np.maximum(1 - 0.5 * q, 0) ** 4 * (2 * q + 1) * 7 / (4 * math.pi)


def stretched_lattice(shape, h_factor, s):
    idx = np.array(list(itertools.product(range(-12, 13), repeat=2)), float)
    mass = 1.0 / np.sum(shape(np.linalg.norm(idx, axis=1) / h_factor) / h_factor**2)
    r = np.linalg.norm(idx * np.array([s, 1.0 / s]), axis=1)
    return mass * np.sum(shape(r / h_factor) / h_factor**2) - 1.0


def advected_density(n, h_factor, times):
    dx = 1.0 / n
    g = (np.arange(n) + 0.5) * dx
    x = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    k, h = 2 * math.pi, h_factor * dx

    def vel(p, t):  # U = 1, Re = 100
        f = math.exp(-8 * math.pi**2 * t / 100)
        return f * np.stack([-np.cos(k * p[:, 0]) * np.sin(k * p[:, 1]), np.sin(k * p[:, 0]) * np.cos(k * p[:, 1])], 1)

    def rho(p):
        d = p[:, None, :] - p[None, :, :]
        d -= np.round(d)
        w = cubic(np.linalg.norm(d, axis=-1) / h) / h**2
        return w.sum(1) * dx * dx  # mass = rho0 dx^2 with rho0 = 1 (the lattice sum is 1 to 1e-3)

    rho_lattice = rho(x).mean()
    dt, t, out = 0.1 * dx, 0.0, []
    for t_mark in times:
        while t < t_mark - 1e-12:
            k1 = vel(x, t)
            k2 = vel(x + 0.5 * dt * k1, t + 0.5 * dt)
            k3 = vel(x + 0.5 * dt * k2, t + 0.5 * dt)
            k4 = vel(x + dt * k3, t + dt)
            x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            t += dt
        r = rho(x) / rho_lattice - 1.0
        out.append((t, float(r.mean()), float(r.min()), float(r.max())))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--small", action="store_true")
    args = ap.parse_args(argv)
    from vsph_jax.hostmemory import keep_freed_memory
    keep_freed_memory()  # XLA's freed host buffers kept for reuse, before the first computation
    n, times = (12, [0.05, 0.1]) if args.small else (args.n, [0.05, 0.1, 0.13, 0.16])
    stretches = [1.0, 1.25, 1.5, 2.0, 2.7]
    print("stretched lattice rho/rho0 - 1 for s =", stretches)
    for name, shape in (("cubic", cubic), ("wendland_c2", wendland_c2)):
        for hf in (1.3, 2.0):
            print(f"  {name:12s} h = {hf} dx: " + " ".join(f"{stretched_lattice(shape, hf, s):+.4f}" for s in stretches))
    print(f"lattice {n} x {n} advected by the exact flow (cubic, h = 1.3 dx): rho/rho0 - 1")
    for t, mean, lo, hi in advected_density(n, 1.3, times):
        print(f"  t = {t:.3f} (stretch ~ e^(2 pi t) = {math.exp(2 * math.pi * t):.2f}): mean {mean:+.4f} min {lo:+.4f} max {hi:+.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
