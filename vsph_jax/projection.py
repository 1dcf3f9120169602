r"""The variational fractional step (projection): eqs. (32), (33), (41), solved matrix-free.

Notation: pressure :math:`P = -p` (compression positive; the paper's p is a
tension-positive stress), :math:`V^0_a = m_a/\rho_0`, :math:`J_a = \rho_0/\rho_a`,
:math:`G = D\rho(\mathbf{x}_n)` the Jacobian of the summation density (eq. 4), so
that :math:`G\mathbf{w}` is the density rate of a velocity field w (eq. 35), a JVP,
and :math:`G^T\mathbf{u}` is a VJP. :math:`D_w = \mathrm{diag}(m_a/\rho_a^2)`,
:math:`M^{-1}` the inverse mass on fluid particles and zero on walls.

Derivation. The position-dependent pressure terms of eq. (23) at step n give the
potential :func:`~vsph_jax.lagrangian.pressure_energy`, whose force is
:math:`\nabla_x\sum_a \bar P_a m_a/\rho_a = -G^T D_w \bar P`. The discrete
Euler-Lagrange equation (9) for the Lagrangian of eq. (23) is then

.. math::
    M\frac{\mathbf{v}^{n+1/2} - \mathbf{v}^{n-1/2}}{\Delta t} = \mathbf{F}^n - \mathbf{T}'^n
    - G^T D_w\,\tfrac12\big(P^{n-1/2} + P^{n+1/2}\big),

(eqs. 26-31; eq. 26 prints :math:`\rho^0` where eq. 27 has the correct :math:`\rho^n`).
With :math:`P^{n+1/2} = P^{n-1/2} + \Delta P` it splits into the explicit predictor

.. math:: \tilde{\mathbf{v}} = \mathbf{v}^{n-1/2} + \Delta t M^{-1}\big[\mathbf{F}^n
    - \mathbf{T}'^n - G^T D_w P^{n-1/2}\big] \qquad (32)

(forces by ``jax.grad`` of the Lagrangian with :math:`P^{n-1/2}` frozen, viscosity by
``jax.grad`` of the Rayleigh function) and the correction

.. math:: \mathbf{v}^{n+1/2} = \tilde{\mathbf{v}} - \tfrac{\Delta t}{2} M^{-1} G^T D_w \Delta P. \qquad (33)

The incompressibility condition at n (eqs. 36-38) asks that the density rate of the
central velocity vanish, :math:`G(\mathbf{v}^{n+1/2} + \mathbf{v}^{n-1/2}) = 0`.
Substituting (33) (eq. 39) gives the pressure-increment system

.. math:: \tfrac{\Delta t}{2}\, G M^{-1} G^T D_w\,\Delta P = G(\tilde{\mathbf{v}} + \mathbf{v}^{n-1/2}),

whose right-hand side is the density rate of :math:`\tilde v + v^{n-1/2}`: eq. (41) as
printed has :math:`v^{n+1/2}` (unknown) in place of :math:`v^{n-1/2}`. Multiplying by
:math:`D_w` makes it symmetric positive (semi-)definite, and that is what CG solves:

.. math:: A\,\Delta P = D_w G(\tilde{\mathbf{v}} + \mathbf{v}^{n-1/2}),\qquad
    A = \tfrac{\Delta t}{2}(D_w G) M^{-1} (D_w G)^T .

The paper's matrix of eq. (42), in its convention (rows times :math:`m_a`, unknown
:math:`\Delta p = -\Delta P`), is :math:`K = \tfrac{\Delta t}{2}\,\mathrm{diag}(m)\,G M^{-1} G^T
D_w = \mathrm{diag}(\rho^2) A`, and :math:`K = K^1 + K^2 - K^3 + K^4`: :math:`K^3` as printed
has the wrong sign (``tests/test_projection.py`` assembles all four terms and compares).

Matrix-free: G is built once per step as its per-pair blocks (the kernel gradients by
autodiff, :class:`~vsph_jax.density.DensityJacobian`), so CG iterations do not re-evaluate
kernels, and both G w and G^T u are gathers over the (symmetric) pair list. Until 2026-12-14 this
was ``jax.linearize`` of the density and ``jax.linear_transpose`` of it: the same operator to
round-off (tested), about three times slower per application on this CPU (3.7 against 1.1-1.3 ms at
6,519 particles: its tangent re-ran the kernel chain and its transpose scattered).

Boundary conditions (all from the same Lagrangian):
    * Walls take part in the constraint. A wall particle's density (fluid neighbours only,
      :func:`~vsph_jax.lagrangian.constraint_density`) must not change: the fluid may not
      compress against, or penetrate, the wall. Walls have pressure unknowns (their pressure
      pushes the fluid through the symmetric pair force) but no velocity unknowns
      (:math:`M^{-1} = 0` there). We chose this over extrapolating a wall pressure because it
      keeps the operator symmetric and the wall force variational.
    * Free surface: a fluid or wall particle whose density is below
      ``free_surface_threshold`` times :math:`\rho_0` (deficient kernel support; wall
      particles above the water line too) carries no constraint: its :math:`P^{n+1/2}` is set
      to 0 (a Dirichlet value: :math:`\Delta P = -P^{n-1/2}` there) and the known part moves to
      the right-hand side. The mask is discrete: gradients treat it as a constant.
    * A periodic box (no wall, no free surface): :math:`G^T D_w` has a near-null mode (a
      nearly uniform pressure exerts almost no force). CG started from zero keeps the solution
      in the Krylov space of the right-hand side; the free constant is then fixed by removing
      the volume-weighted mean of :math:`P^{n+1/2}` (a uniform pressure exerts no net force).

Beyond the paper, ``constraint="position"`` enforces a condition on :math:`J^{n+1}_a = J_a(x_{n+1})`
itself by Newton iterations whose linear step is the same CG solve; it is meant to stop the density drift
that the velocity-level form lets accumulate. The residual of an iterate :math:`\Delta P` is

.. math::
    F(\Delta P) = S^T\Big[\tfrac{m}{\rho_0\Delta t}\big(J(x_{n+1}(\Delta P)) - J^*\big)
    + L\,S\Delta P\Big] + C\,(P^{n-1/2} + \Delta P),

:math:`x_{n+1}(\Delta P) = x_n + \Delta t(\tilde v^{n+1/2} - \tfrac{\Delta t}{2} M^{-1}G^T D_w S\Delta P)`,
:math:`J^*` the target, S the wall-column expansion, C the compliance of a finite bulk modulus and L the
velocity level's stabilisation (the compact pressure Laplacian). Since
:math:`\partial J/\partial x = -(\rho_0/\rho^2) G`, the first term's derivative at :math:`x_n` is
:math:`\tfrac{\Delta t}{2} D_w G M^{-1} G^T D_w`, so :math:`\partial F/\partial\Delta P = A`, the velocity
level's operator with L and C, evaluated at :math:`x_n`: the iterations :math:`A\delta = -F` are Newton's
method but for the change of G between :math:`x_n` and :math:`x_{n+1}`. The L term makes the converged
condition the velocity level's stabilised one (the constraint met up to the penalty :math:`L\Delta P` on the
increment's roughness, zero for a linear field). Without it in F (until 2026-12-17) the linear step's L was
not the residual's derivative and the iterations converged by a factor of about 0.85 an iteration (the dam
break at dx = a/10, float64: 5.8e-4, 3.0e-4, 2.1e-4, ... 8.7e-5 after eight); with it the residual falls from
5.8e-4 to 8e-7 and 3e-8 (CG's floor) in two. Two targets (``position_target`` of :func:`fractional_step`):

* ``"average"``: eq. (20) as printed, :math:`J^{n+1}_a + J^n_a = 2`. It does not converge here. On the
  hydrostatic tank at H/dx = 10 its residual |J^{n+1} + J^n - 2| grows from 3e-4 to 0.4 within eight steps
  with 1, 3 or 6 Newton iterations, and the run stops at step 15 (a particle leaves the domain; 2026-12-17,
  bilateral walls); in the dam break at step 9 (22 % compression). With the stabilised residual above: at step
  22 (5.5 % compression) and step 13 (5.3 %). Why: the condition fixes only the two
  steps' average, so :math:`J^{n+1} = 2 - J^n` mirrors every departure from 1 into the next step. The rows
  just below a free surface keep their constraint (their density, 0.95-1 :math:`\rho_0`, is above the
  free-surface threshold) although their support is deficient, not expanded: J = 1.03 there is asked to become
  0.97 in the next step and 1.03 again after, a period-2 forcing of the lattice (the central constraint's
  alternating mode, at the position level). The same happened with SHAKE (the multiplier acting fully in the
  step and J(x^{n+1}) = 1) on the Taylor-Green vortex; experiments on branch ``issue3-experiments``.
* ``"compression"`` (the default): :math:`J^{n+1}_a = \max(J^n_a, 1)`. A compressed particle
  (:math:`\rho_a > \rho_0`) is brought back to :math:`\rho_0` within the step (Shao & Lo's density-invariant
  target, at the position level and solved to the Newton iterations' accuracy rather than linearised); any
  other keeps its J, so a deficient-support row is not pulled down (an end-of-step target :math:`J^{n+1} = 1`
  everywhere, tried on 2026-12-16, set the tank in motion at 0.24-1.7 m/s for that reason). To first order in
  :math:`\Delta t` the condition is the velocity level's :math:`G\mathbf{v}^{n+1/2} = 0` (theta = 0); what it
  adds is the :math:`O(\Delta t^2)` density change of the step, removed where it compresses. Measured
  (float64, bilateral walls, ``examples/constraint_drift.py``): README, Validation.

Unilateral walls at the position level (``wall_contact="unilateral"``, what a scene's ``"auto"`` gives in an
open tank; since 2026-12-18). A wall may push but not pull: :math:`P \ge 0` on wall unknowns, with :math:`P = 0` where the
fluid leaves the wall. As at the velocity level the contact set is found by one release: the first Newton
iterate is solved with every wall constrained, the wall unknowns whose :math:`P^{n+1/2} = P^{n-1/2} + \Delta P`
came out negative lose their constraint (their :math:`\Delta P` set to the Dirichlet value
:math:`-P^{n-1/2}`), and the remaining iterations are Newton's for the reduced set: F restricted to its
rows, evaluated at the :math:`x_{n+1}` that the whole :math:`\Delta P` (released walls at P = 0) gives, so
the iterations converge to the reduced set's solution as before (at least two iterations are needed: a
release after the last one would leave the fluid beside the released walls unsolved). Unlike the velocity
level, whose re-solve starts again from the Dirichlet values, the later iterations start from the first
iterate. Measured (20 steps of the falling column, dx = a/10, float64): bilateral walls pull down to -15 kPa
at 24 walls (largest pressure 36 kPa), unilateral ones not at all (``tests/test_projection.py``); on
SPlisHSPlasH's dam break it reaches t = 1 s through the far-wall impact at the default dt, where the paper's
velocity level stops (README, Validation).

Hyperviscosity (beyond the paper; a scene's ``hyperviscosity``, :class:`~vsph_jax.lagrangian.Hyperviscosity`,
off by default): its Rayleigh function :math:`R_4` is left out of the predictor (32) and applied as a fractional
step of its own at the end of the step, after the correction (33) and after the positions have moved,
:math:`x_{n+1} = x_n + \Delta t\,\mathbf{v}^{n+1/2}` with the corrected velocity:

.. math:: \mathbf{v}^{n+1/2} \leftarrow \mathbf{v}^{n+1/2}
    - \Delta t\,M^{-1}\,\partial R_4/\partial\mathbf{v}\,\big(\mathbf{v}^{n+1/2}\big)

(``jax.grad`` of :math:`R_4`, at the step's geometry :math:`x_n`). The damped velocity is the one the step hands
on (the next step's :math:`\mathbf{v}^{n-1/2}`) and the one a frame reports. The term exists to damp
particle-scale velocity noise, and the correction is where a step's noise comes from (the pressure's near-null
modes, CG's tolerance): here the damping reaches that noise before anything reads it; in the predictor, at
:math:`\mathbf{v}^{n-1/2}`, a frame would read it undamped. The particles move with the corrected velocity, which
meets the constraint: the damped one does not exactly (:math:`\nabla^4` keeps a divergence-free field
divergence-free in the continuum, the SPH operators only approximately), and the next step's projection takes up
the rest, as it does the density feedback's. Measured 2026-12-24 (Taylor-Green, the record's settings, 50 x 50,
float32, jitter seeds 0 / 1 / 2, ``hyperviscosity = 0.08``): this placement 1.59 / 1.67 / 1.44 % max-speed error
to t = 2, the mode's amplitude about -2.0 % at t = 2, L2 0.029-0.030; in the predictor 1.81 / 2.28 / 2.37 %,
-2.3 to -2.5 %, L2 0.036-0.038; damped before the positions move, seed 0 stopped at t = 0.2 (density 5.7 %: the
damped velocity compressed the stretched lattice). README, Validation. ``tests/test_projection.py`` checks the
placement.

References:
    Kulasegaram & Bonet, sections 4-5, eqs. (16)-(20), (23)-(42); Cummins & Rudman (1999) and
    Shao & Lo (2003) for projection SPH.
"""
from __future__ import annotations

import abc
import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.sparse.linalg as jsl

from .density import DensityJacobian, PairGeometry, density_jacobian, support_pairs
from .diagnostics import step_stats
from .lagrangian import (Hyperviscosity, System, constraint_density, density, dissipation_of_geometry, external_energy,
                         fluid_pairs, geometry_and_density, kinetic_energy, pressure_energy_of_density)
from .neighbors import NeighborList, NeighborSearch, did_overflow, mark_slots_overflow, pairs_of
from .particles import State

__all__ = ["LinearSolver", "ConjugateGradient", "default_solver", "step_pairs", "support_capacity", "DenseSolve", "SolveInfo", "STABILIZATION", "RELEASE_TOLERANCE", "fractional_step", "PressureSystem",
           "pressure_system", "check_model", "compliance", "explicit_force"]


#: default weight gamma of the pressure stabilisation (fractional_step's ``stabilization``, Scene.pressure_stabilization)
STABILIZATION = 0.05

#: default factor on the solver's tolerance for the unilateral walls' first solve (fractional_step's ``release_tolerance``)
RELEASE_TOLERANCE = 3.0


class SolveInfo(eqx.Module):
    """Returned by every pressure solve: the true relative residual and whether it met tol."""

    residual: jax.Array
    tolerance: jax.Array
    converged: jax.Array


class LinearSolver(eqx.Module):
    """Strategy for solving the SPD pressure system A x = b (matrix-free)."""

    @abc.abstractmethod
    def solve(self, operator, rhs, diagonal, n: int, scale, guess=None):
        """Return (x, SolveInfo).

        Convergence is ``|A x - b| <= tol * max(|b|, scale)``: ``scale`` is the norm the
        right-hand side would have if the flow were fully compressive (see
        :func:`fractional_step`), so a flow that is already divergence-free (|b| at
        round-off) does not ask CG for digits that are not there. ``guess``: where an iterative
        solver may start (the last step's pressure); the solution must not depend on it.
        """

    def solve_deferred(self, operator, rhs, diagonal, n: int, scale, guess=None):
        """``(x, info)`` with ``info`` a function returning the :class:`SolveInfo`, for a caller that may discard it
        (the unilateral walls' first solve, replaced by the second in most steps): called inside the branch that keeps
        it, its true residual's application of A runs only there. This default solves at once; a solver that can
        put the residual off overrides it (:class:`ConjugateGradient`). The step calls this method, so a subclass of
        :class:`ConjugateGradient` that wraps the operator (a counting one, say) wraps it here, not in :meth:`solve`."""
        x, info = self.solve(operator, rhs, diagonal, n, scale, guess=guess)
        return x, lambda: info

    def loosened(self, factor: float) -> "LinearSolver":
        """The same solver stopping at ``factor`` times its tolerance (the unilateral walls' first solve, which
        only decides which walls pull: :func:`fractional_step`'s ``release_tolerance``). An exact solver
        (:class:`DenseSolve`) returns itself."""
        return self


def _info(operator, x, rhs, tol, scale):
    r = operator(x) - rhs
    b = jnp.maximum(jnp.linalg.norm(rhs), scale)
    rel = jnp.where(b > 0, jnp.linalg.norm(r) / jnp.where(b > 0, b, 1.0), jnp.linalg.norm(r))
    return SolveInfo(residual=rel, tolerance=jnp.asarray(tol, rel.dtype), converged=rel <= tol)


class ConjugateGradient(LinearSolver):
    r"""``jax.scipy.sparse.linalg.cg`` with an optional Jacobi preconditioner.

    jax.scipy's CG reports no convergence, so the true residual ``|A x - b| / |b|`` is
    computed after the solve and returned. Gradients flow through the solve implicitly
    (``lax.custom_linear_solve``).

    Stopping rules. The solve stops at :math:`|r| \le \mathrm{tol}\,\max(|b|, s)` with ``scale``
    :math:`= s` (a rhs of round-off, e.g. a fluid at rest, cannot be met relatively in float32). The
    derivative solves do not take that absolute floor: an adjoint right-hand side (reverse mode) is the
    loss's sensitivity, in the loss's units, and a floor in the forward system's units stopped every adjoint
    solve whose rhs fell below it at zero: the projection rollout's gradient of ``test_rollout``'s tank
    loss scaled by 1e-6 differed from 1e-6 times the gradient by up to 9.7 times its size at tol 1e-6 (scaled
    by 1e-12, by up to 1.8 times at tol 1e-10) (measured 2026-12-22, before this rule). So the solves are written homogeneous in
    their rhs, through our own ``lax.custom_linear_solve``: the forward one at the relative tolerance
    :math:`\mathrm{tol}\,\max(1, s/|b_0|)`, the same rule at the forward rhs :math:`b_0` and a
    scale-free one for the tangents of forward mode that reuse it; the adjoint at ``tol`` relative to its
    own rhs. ``tests/test_rollout.py`` checks that the gradient of a scaled loss is the scaled gradient.
    """

    tol: float = eqx.field(static=True, default=1e-6)
    maxiter: int = eqx.field(static=True, default=2000)
    jacobi: bool = eqx.field(static=True, default=True)
    regularization: float = eqx.field(static=True, default=1e-10)

    def solve(self, operator, rhs, diagonal, n, scale, guess=None):
        """See :meth:`solve_deferred`: the solution and its :class:`SolveInfo`."""
        x, info = self.solve_deferred(operator, rhs, diagonal, n, scale, guess=guess)
        return x, info()

    def solve_deferred(self, operator, rhs, diagonal, n, scale, guess=None):
        """Solve (A + eps diag(A)) x = b + eps diag(A) g for a start g (``guess``, 0 if None); the
        reported residual is that of A x = b.

        The shift ``eps = regularization`` keeps CG from breaking down on the exact null
        modes of a perfect lattice (uniform and period-2 pressure patterns exert no force
        on a regular lattice, so a periodic box starts singular); it must stay well below
        ``tol`` times the smallest resolved eigenvalue (about 1e-3 of diag(A)). With a start the
        shift acts on the change x - g only: x = g + (A + eps diag(A))^{-1} (b - A g), the system that
        solving for the difference from zero gives, so no x depends on g beyond round-off and the shift's
        O(eps), in value and in derivative ((A + eps D)^{-1} eps D both ways).

        The start. CG begins at x0 = g, so its first residual b - A g is the only application of A
        before the iterations (solving for the difference from zero costs two: A g for the difference's
        rhs, and the A x0 = A 0 that jax's CG computes). The solve inside ``lax.custom_linear_solve`` is
        also the one its forward-mode tangents reuse (``jax.jvp``, on rhs's tangents), so the start must
        be linear in the rhs, and small for a small rhs: x0(b) = g (b0 . b) / (b0 . b0) with b0 the
        forward rhs (g, b0 held constant: ``stop_gradient``), which is g at b = b0 and, for a tangent,
        g scaled by that tangent's component along b0. Measured 2026-12-24 (SPlisHSPlasH's dam break, float32,
        the standard form, six steps from one state at t = 0.5 s): the same iterations as from zero and one
        application fewer per solve, about 2 of 20 a step (README, "Benchmarks"). ``tests/test_projection.py``
        checks the count, the solution and both modes' derivatives against dense solves.
        """
        precond = None
        if self.jacobi:
            inv_d = jnp.where(diagonal > 0, 1.0 / jnp.where(diagonal > 0, diagonal, 1.0), 0.0)
            precond = lambda v: inv_d * v  # noqa: E731
        shifted = lambda v: operator(v) + self.regularization * diagonal * v  # noqa: E731
        # rows with a zero diagonal (e.g. a wall unknown with no fluid in reach) are zero rows: their
        # value is 0 and, masked outside the solve, so is their adjoint (an adjoint right-hand side
        # there would never converge and the preconditioned CG would break down into NaN)
        # (their rows are also left out of the reported residual: no x can meet a right-hand side there. The
        # standard form's density feedback gives one to a wall column out of the fluid's reach whose own
        # summation density is off rho0, e.g. at a tank's far corners at dx = 0.03: reporting it made a
        # consistent solve read as a relative residual of 0.71)
        active = diagonal > 0
        rhs = jnp.where(active, rhs, 0.0)
        b = rhs
        start = None
        if guess is not None:
            guess = jnp.where(active, guess, 0.0)
            b = rhs + self.regularization * diagonal * guess  # the shift on x - g only (see above)
            g, b_ref = jax.lax.stop_gradient(guess), jax.lax.stop_gradient(b)
            bb = jnp.vdot(b_ref, b_ref)
            start = lambda v: g * (jnp.vdot(b_ref, v) / jnp.where(bb > 0, bb, 1.0))  # noqa: E731
        # the forward rule |r| <= tol max(|b0|, scale) as a relative tolerance (see the class docstring)
        b0 = jnp.linalg.norm(b)
        floor = jax.lax.stop_gradient(jnp.maximum(1.0, scale / jnp.where(b0 > 0, b0, 1.0)))

        def cg_at(tol, start=None):
            def cg(matvec, v):
                x0 = None if start is None else start(v)
                return jsl.cg(matvec, v, x0=x0, tol=tol, atol=0.0, maxiter=self.maxiter, M=precond)[0]
            return cg

        x = jax.lax.custom_linear_solve(shifted, b, solve=cg_at(self.tol * floor, start),
                                        transpose_solve=cg_at(self.tol), symmetric=True)
        x = jnp.where(active, x, 0.0)
        return x, lambda: _info(operator, x, rhs, self.tol, scale)

    def loosened(self, factor: float) -> "ConjugateGradient":
        return self if factor == 1 else dataclasses.replace(self, tol=self.tol * factor)


def default_solver(dtype) -> ConjugateGradient:
    """The pressure solve :func:`fractional_step` uses unless given one: Jacobi CG at relative tolerance 1e-6 in
    float64, 1e-3 in float32 (round-off bounds the attainable residual near eps * cond(A)), with the shift of
    :meth:`ConjugateGradient.solve` well below it."""
    if jnp.dtype(dtype) == jnp.float64:
        return ConjugateGradient(tol=1e-6, regularization=1e-10)
    return ConjugateGradient(tol=1e-3, regularization=1e-6)


class DenseSolve(LinearSolver):
    """Assemble A column by column and solve densely (tests and tiny systems only)."""

    tol: float = eqx.field(static=True, default=1e-8)

    def solve(self, operator, rhs, diagonal, n, scale, guess=None):
        # exact: a start (guess) has nothing to do
        eye = jnp.eye(n, dtype=rhs.dtype)
        a = jax.vmap(operator, in_axes=1, out_axes=1)(eye)
        active = diagonal > 0
        # rows/columns without a constraint are identity rows with zero right-hand side
        a = jnp.where(active[:, None] & active[None, :], a, jnp.where(jnp.eye(n, dtype=bool), 1.0, 0.0))
        rhs = jnp.where(active, rhs, 0.0)  # zero rows: see ConjugateGradient.solve
        x = jnp.linalg.solve(a, rhs)
        return x, _info(operator, x, rhs, self.tol, scale)


class PressureSystem(eqx.Module):
    """The linearised pressure-increment system at x_n (built once per step).

    Unknowns live on fluid particles and on the wall *representatives*; every other wall
    particle copies its representative's pressure (``expand``), and its constraint row is
    added to the representative's (``restrict``): the operator is :math:`S^T A S`.
    """

    rho: jax.Array
    weight: jax.Array          # D_w = m / rho^2
    inv_mass: jax.Array        # 1/m on fluid, 0 on walls
    representative: jax.Array  # int (N,)
    unknown: jax.Array         # bool: carries a pressure unknown (fluid, wall representatives)
    constrained: jax.Array     # bool: an unknown that carries the incompressibility constraint
    dt: jax.Array
    compliance: jax.Array      # 2 m / (rho0 k dt): the finite-k term of eqs. (14)-(15), 0 for k = inf
    particle_diagonal: jax.Array  # diag(A) per particle, before the wall-column reduction
    stab_w: jax.Array          # pair weights beta * (-W'(r)/r) >= 0, zero for inactive pairs
    stab_row: jax.Array        # sum_b beta_ab
    jacobian: DensityJacobian  # G at x_n, wall-wall pairs excluded (constraint_density's derivative)
    pressure_block: tuple      # g_ab (w/m)_b per pair, by components: G^T D_w dP from one gather of dP
    geometry: PairGeometry     # the pairs' geometry at x_n (the predictor's dissipation shares it)

    def expand(self, y):
        return y[self.representative]

    def restrict(self, z):
        return jax.ops.segment_sum(z, self.representative, num_segments=z.shape[0])

    def density_rate(self, velocity):
        """G w: the density rate of the velocity field w (eq. 35)."""
        return self.jacobian.jvp(velocity)

    def pressure_acceleration(self, dp):
        """-M^{-1} G^T D_w dP for a per-particle pressure field dP."""
        return -self.inv_mass[:, None] * self.jacobian.vjp(self.weight * dp)

    def _particle_operator(self, dp):
        r"""-dt/2 D_w G M^{-1} G^T D_w dP + L dP, component by component (:meth:`DensityJacobian.jvp_components`).

        G^T u with u = D_w dP (:meth:`DensityJacobian.vjp_components`) is
        :math:`u_k\mathbf{s}_k + m_k\sum_b \mathbf{g}_{kb}\,u_b/m_b` with :math:`u_b/m_b = (w/m)_b\,dP_b`:
        the per-pair factor :math:`\mathbf{g}_{kb}(w/m)_b` (``pressure_block``) is fixed for the step, so an
        application gathers dP once, for this product and the stabilisation alike, instead of also gathering
        u/m (the same product in another order: equal to round-off). Measured 2026-12-24 (SPlisHSPlasH's dam
        break at t = 0.3 s, 6,519 particles, 48 slots, float32, 50 applications in a loop, the two forms in turn
        in one process, 40 rounds, two processes): 0.94 of the time an application took gathering u/m."""
        jac, pairs = self.jacobian, self.jacobian.pairs
        dp_j = pairs.of_j(dp)
        u = self.weight * dp
        accel = [-self.inv_mass * (u * s + jac.mass * pairs.sum_over_j(c * dp_j))
                 for s, c in zip(jac.row_sum, self.pressure_block)]
        a = -0.5 * self.dt * self.weight * jac.jvp_components(accel)
        return a + self._stabilization(dp, dp_j)

    def stabilization(self, dp):
        """L dP = sum_b beta_ab (dP_a - dP_b): a compact pressure Laplacian (symmetric, PSD, zero on
        constant and linear fields in the bulk) that penalises the checkerboard modes of A."""
        return self._stabilization(dp, self.jacobian.pairs.of_j(dp))

    def _stabilization(self, dp, dp_j):
        return dp * self.stab_row - self.jacobian.pairs.sum_over_j(self.stab_w * dp_j)

    def jacobi_diagonal(self):
        """The Jacobi preconditioner's diagonal on the constrained unknowns (zero elsewhere)."""
        return jnp.where(self.constrained, self.restrict(self.particle_diagonal) + self.compliance, 0.0)

    def apply(self, y):
        """A' y = S^T A S y on the constrained unknowns (zero elsewhere): symmetric, PSD."""
        y = jnp.where(self.constrained, y, 0.0)
        out = self.restrict(self._particle_operator(self.expand(y))) + self.compliance * y
        return jnp.where(self.constrained, out, 0.0)

    def apply_from(self, y):
        """Rows of the constrained unknowns, columns of any unknown (moves Dirichlet values)."""
        return jnp.where(self.constrained, self.restrict(self._particle_operator(self.expand(y))), 0.0)


def _diagonal(jac: DensityJacobian, weight, inv_mass, dt):
    r"""diag(A) matrix-free: :math:`\tfrac{\Delta t}{2} w_a^2 \sum_k m_k^{-1} |\partial\rho_a/\partial x_k|^2`
    with :math:`\partial\rho_a/\partial x_a = \sum_b m_b\nabla W_{ab}`,
    :math:`\partial\rho_a/\partial x_b = -m_b\nabla W_{ab}` (the blocks of G)."""
    pairs = jac.pairs
    cross = pairs.sum_over_j(pairs.of_j(inv_mass) * jac.block_norm2())
    total = inv_mass * jac.row_norm2() + cross
    return 0.5 * dt * weight**2 * total


def check_model(system: System) -> None:
    """The projection takes volumetric=None (k = inf) or QuadraticEnergy (eqs. 14-15); else a clear error."""
    from .lagrangian import QuadraticEnergy

    vol = system.model.volumetric
    if vol is not None and not isinstance(vol, QuadraticEnergy):
        raise ValueError(f"the projection takes volumetric=None (incompressible) or QuadraticEnergy (eqs. 14-15), "
                         f"got volumetric={type(vol).__name__}; build the scene with scenes.build(scene, "
                         f"method='isph')")


def compliance(system: System, dt):
    r"""The finite-bulk-modulus term :math:`2 V^0_a/(k\,\Delta t)` (zero when incompressible).

    With eq. (15), :math:`\hat\Pi = \tfrac12\int p^2/k`, stationarity in p (eq. 20) reads
    :math:`\tfrac12(J^{n+1} + J^n - 2) = -P^{n+1/2}/k`; its rate form
    :math:`D J^n[\tfrac12(v^{n+1/2} + v^{n-1/2})] = -\Delta P/(k\Delta t)` adds
    :math:`2 m_a/(\rho_0 k \Delta t)` to the diagonal of A. Only
    :class:`~vsph_jax.lagrangian.QuadraticEnergy` (eqs. 14-15) is allowed here.
    """
    check_model(system)
    vol = system.model.volumetric
    if vol is None:
        return jnp.zeros_like(system.particles.mass)
    return 2.0 * system.particles.mass / (system.model.rest_density * vol.bulk_modulus * dt)


def pressure_system(position, system: System, pairs, dt, free_surface_threshold, stabilization=0.0) -> PressureSystem:
    """The pressure system at x_n: G (wall-wall pairs excluded, see
    :func:`~vsph_jax.lagrangian.constraint_density`), densities, diag(A), masks."""
    particles = system.particles
    model = system.model
    geom, rho = geometry_and_density(position, system, pairs)
    fluid = particles.fluid
    jac = density_jacobian(geom, particles.mass, model.kernel, model.h, live=fluid_pairs(pairs, particles))
    n = position.shape[0]
    rep = jnp.arange(n, dtype=jnp.int32) if particles.representative is None else particles.representative
    unknown = rep == jnp.arange(n, dtype=rep.dtype)
    inv_mass = jnp.where(fluid, 1.0 / particles.mass, 0.0)
    weight = particles.mass / rho**2
    constrained = unknown & (rho >= free_surface_threshold * model.rest_density)
    diag_a = _diagonal(jac, weight, inv_mass, dt)
    stab_w = _stabilization_weights(geom, system, pairs, diag_a, stabilization)
    return PressureSystem(rho=rho, weight=weight, inv_mass=inv_mass, representative=rep, unknown=unknown,
                          constrained=constrained, dt=jnp.asarray(dt, position.dtype),
                          compliance=ps_compliance(system, dt, rep), particle_diagonal=diag_a, stab_w=stab_w,
                          stab_row=pairs.sum_over_j(stab_w), jacobian=jac, geometry=geom,
                          pressure_block=tuple(b * jac.pairs.of_j(weight / particles.mass) for b in jac.block))


def _stabilization_weights(geom, system, pairs, diag_a, gamma):
    r"""Pair weights :math:`\beta\,(-W'(r)/r)` of the pressure stabilisation, scaled so that its
    diagonal is ``gamma`` times the mean diagonal of A over fluid particles (0 disables it)."""
    model = system.model
    kappa = jnp.where(geom.mask, -model.kernel.dw_dr_over_r(geom.r, model.h), 0.0)
    if not gamma:
        return jnp.zeros_like(kappa)
    fluid = system.particles.fluid
    mean_a = jnp.sum(jnp.where(fluid, diag_a, 0.0)) / jnp.maximum(jnp.sum(fluid), 1)
    row = pairs.sum_over_j(kappa)
    mean_row = jnp.sum(jnp.where(fluid, row, 0.0)) / jnp.maximum(jnp.sum(fluid), 1)
    return gamma * mean_a / mean_row * kappa


def ps_compliance(system, dt, rep):
    """Compliance per unknown: summed over a wall column, like every constraint row."""
    c = compliance(system, dt)
    return jax.ops.segment_sum(c, rep, num_segments=c.shape[0])


def split_hyperviscosity(system: System) -> tuple[System, System | None]:
    """``(system without Hyperviscosity terms, system with only those)``, the second ``None`` without any: the
    predictor's dissipation and the split step's (module docstring, "Hyperviscosity")."""
    terms = system.model.dissipation
    hyper = tuple(t for t in terms if isinstance(t, Hyperviscosity))
    if not hyper:
        return system, None
    rest = tuple(t for t in terms if not isinstance(t, Hyperviscosity))
    return (eqx.tree_at(lambda s: s.model.dissipation, system, rest),
            eqx.tree_at(lambda s: s.model.dissipation, system, hyper))


def hyperviscous_step(v, hyper_system: System | None, ps, dt):
    """v - dt M^{-1} dR_4/dv (v) on fluid particles at the pressure system's geometry, the step's last operation
    (module docstring, "Hyperviscosity"); v itself without Hyperviscosity terms."""
    if hyper_system is None:
        return v
    force = -jax.grad(dissipation_of_geometry, argnums=1)(ps.geometry, v, hyper_system, ps.rho)
    return v + dt * ps.inv_mass[:, None] * force  # inv_mass: 1/m on fluid, 0 on walls


def explicit_force(x, v, p, system, ps):
    """-grad of the external and pressure potentials and of the Rayleigh function at x_n.

    The pressure potential's gradient is ``jax.grad`` of :func:`pressure_energy` by the chain
    rule through the density: ``jax.grad`` in rho, then G^T from the step's Jacobian
    (the same derivative, without evaluating the kernel gradients again;
    ``tests/test_projection.py`` compares it with ``jax.grad`` of :func:`pressure_energy`). ``p=None``: no
    pressure in the predictor (Chorin's form, the starting pressure), and no product G^T 0 to pay for."""
    force = -jax.grad(external_energy)(x, system)
    if p is not None:
        force = force - ps.jacobian.vjp(jax.grad(pressure_energy_of_density)(ps.rho, p, system))
    if system.model.dissipation:
        # at the pressure system's geometry: reverse mode (gradients through rollouts) transposes it once
        force = force - jax.grad(dissipation_of_geometry, argnums=1)(ps.geometry, v, system, ps.rho)
    return force


def support_capacity(slots: int, cutoff: float, skin: float, dim: int, headroom: float = 1.1) -> int:
    """Slots a row for the pairs within the kernel support: the list's ``slots`` (pairs out to cutoff +
    skin, with the list's own head room) in proportion to the volumes, times ``headroom``, rounded up to a
    multiple of 8 slots.

    SPlisHSPlasH's dam break (6,519 particles, dense list of 48 slots, skin 0.6 h): 39 pairs at most
    within reach, 24 at most within the support, capacity 32. Lattice counts do not follow the volumes
    exactly: at h = 1.12 dx a 2D lattice has 20 pairs within 2h where 1.1 times the volume ratio gives 20
    slots (review, 2026-12-17). Rounded up to a multiple of 8, the capacity exceeds a lattice's count within
    2h by 1.11 times at least for every h/dx the scenes allow (1.0-2.0, 2D and 3D, skin 0.6 h; a test checks
    it), where a head room of 1.2 rounded to 4 slots gave the dam break 36 slots. XLA on this CPU runs rows
    of odd length badly (the dam break's step at t = 0.31 s against the whole list, one process, 12-30
    rounds: 32 slots 0.79-0.84 of its time, 35 slots 1.09-1.20, 36 slots 0.91-0.96, 40 slots 0.97). A row
    with more pairs than the capacity is an overflow: the driver reallocates a larger list, whose capacity
    grows with it."""
    wanted = int(math.ceil(slots * (cutoff / (cutoff + skin)) ** dim * headroom))
    return min(slots, -(-wanted // 8) * 8)


def step_pairs(x, pairs, system: System, neighbor: NeighborSearch):
    """The pairs a step sums over at ``x``: a dense list's pairs within the kernel support in
    :func:`support_capacity` slots (:func:`~vsph_jax.density.support_pairs`), and whether a row had more; a
    sparse list's pairs as they are, and so a list without a skin (``neighbor.skin == 0``: rebuilt at every
    update, at ``x``, it holds the pairs within the support and no others)."""
    if neighbor.skin == 0:
        return pairs, jnp.zeros((), bool)
    n, slots = pairs.j.shape if pairs.dense else (0, 0)
    # jax-md caps a dense list at N - 1 slots (every other particle): there the list has no head room to
    # grow into, and a capacity in proportion to the volumes could overflow for good (a 5 x 5 periodic box)
    if not pairs.dense or slots >= n - 1:
        return pairs, jnp.zeros((), bool)
    capacity = support_capacity(slots, neighbor.cutoff, neighbor.skin, x.shape[-1])
    return support_pairs(x, pairs, system.space, system.model.kernel, system.model.h, capacity)


def fractional_step(neighbor: NeighborSearch, solver: LinearSolver | None = None, constraint: str = "velocity",
                    newton_iterations: int = 3, free_surface_threshold: float = 0.95, theta: float = 1.0,
                    stabilization: float = STABILIZATION, wall_contact: str = "bilateral", density_feedback: float = 0.0,
                    incremental: bool = True, feedback_compression_only: bool = False,
                    compact_pairs: bool = True, position_target: str = "compression",
                    release_tolerance: float = RELEASE_TOLERANCE):
    r"""Build the projection step.

    Args:
        neighbor: neighbour-list factory.
        solver: the pressure solve (default :func:`default_solver`: Jacobi CG at relative
            tolerance 1e-6 in float64, 1e-3 in float32); a test swaps in :class:`DenseSolve`.
        constraint: ``"velocity"`` (eqs. 36-41, the paper) or ``"position"`` (a condition on
            :math:`J(x_{n+1})` by Newton iterations: ``position_target``).
        newton_iterations: for ``"position"`` (at least 2 with unilateral walls).
        position_target: for ``"position"``: ``"compression"`` (:math:`J^{n+1} = \max(J^n, 1)`) or
            ``"average"`` (eq. 20 as printed, :math:`J^{n+1} + J^n = 2`; it does not converge here): see the
            module docstring.
        free_surface_threshold: rho / rho0 below which a particle is free surface; 0 for a flow
            without one (a periodic box), where a rarefied particle must keep its constraint.
        theta: weight of :math:`v^{n-1/2}` in the velocity-level constraint
            :math:`G(v^{n+1/2} + \theta v^{n-1/2}) = 0`; 1 is the paper's central form
            (eqs. 37-38), 0 makes each :math:`v^{n+1/2}` divergence-free (see below).
        stabilization: weight ``gamma`` of a compact pressure Laplacian L added to A (its
            diagonal is ``gamma`` times A's mean diagonal); 0 is the paper's system. See below.
        wall_contact: ``"bilateral"`` (walls push and pull) or ``"unilateral"`` (a wall unknown
            whose :math:`P^{n+1/2}` comes out negative is released and the system solved again; at the
            position level after the first Newton iteration, the later ones solving the reduced set).
        release_tolerance: at the velocity level with unilateral walls, the first solve (which decides which
            walls pull) stops at this many times the solver's tolerance; see "Unilateral walls" below. 1 solves
            it to the tolerance as the final solve (the code before 2026-12-24's thirty-sixth session).
        density_feedback: ``beta`` of the density-error term (see below); 0 is the paper's.
        feedback_compression_only: the density-error term acts on compression only,
            :math:`\max(\rho - \rho_0, 0)` (see below).
        incremental: True is the paper's incremental form (the predictor carries
            :math:`P^{n-1/2}`, the solve gives :math:`\Delta P`); False drops the pressure from the
            predictor (Chorin's projection: the solve gives the whole pressure). See below.
        compact_pairs: each step's sums over pairs at x_n run over the pairs within the kernel support
            only (:func:`~vsph_jax.density.support_pairs`, dense lists; the same values), not over all
            those the list holds out to cutoff + skin. A row with more such pairs than
            :func:`support_capacity` is an overflow of the list's slots (its bit is set:
            :func:`~vsph_jax.neighbors.mark_slots_overflow`).

    Returns:
        ``(init_fn, step_fn)``. ``step_fn(state, nbrs, system, dt) -> (state, nbrs, stats)``.
        ``init_fn(state, nbrs, system, dt) -> (state, info)`` sets the starting pressure
        :math:`P^{-1/2}` (see below).

    Starting pressure. The pressure of eq. (17) enters as the average
    :math:`\tfrac12(P^{n-1/2} + P^{n+1/2})`, so :math:`P^{n+1/2}` carries a neutral mode
    :math:`(-1)^n q` that the constraint cannot see: starting a tank at rest from P = 0
    gives P alternating between 0 and twice the hydrostatic pressure. ``init_fn`` removes
    it by solving once for the :math:`P^{-1/2}` that makes the first step's increment
    vanish: with :math:`\Delta P = 0` the first step is consistent when
    :math:`2A\,P = D_w G(2\mathbf{v}^{-1/2} + \Delta t M^{-1}\mathbf{F})`, the same operator.
    The pressure that acts in step n, :math:`\bar P^n = P^{n-1/2} + \tfrac12\Delta P`, is what a
    state's ``pressure`` (and a frame) holds; ``pressure_half`` is :math:`P^{n+1/2}`.

    The central constraint's neutral mode. :math:`G_n(v^{n+1/2} + v^{n-1/2}) = 0` fixes only
    the *average* of two successive velocities: the divergent part of :math:`v^{n+1/2}`
    (measured by :math:`G_n`) is minus that of :math:`v^{n-1/2}`. In a fixed configuration this
    alternating mode is neutral; in a moving one every step feeds it with
    :math:`(G_n - G_{n-1})v^{n-1/2} = O(\Delta t)`, and we measured it growing (Taylor-Green,
    20 x 20, dt at CFL 0.25: the pressure alternated in sign at 20-40 times the physical
    amplitude within ten steps and grew without bound; the dam break blew up at t = 0.3 s).
    Checkerboard modes. A is a product of two first-derivative operators (the exact projection):
    on a near-regular lattice uniform and period-2 (checkerboard) pressure patterns exert almost
    no force, so A is (nearly) singular there, and the small spurious divergence that a sheared
    lattice shows along those patterns is removed by huge velocity corrections (we measured the
    whole Taylor-Green velocity gone after one step at dt = 0.002). The stabilisation
    :math:`(A + L)\Delta P = b`, L a compact SPH Laplacian, is the pressure stabilisation of mixed
    finite elements (Brezzi-Pitkaranta): it is zero on constant and linear pressure fields, so a
    smooth pressure is unchanged to O(h^2), and it lifts exactly the checkerboard modes. The
    finite bulk modulus of eqs. (14)-(15) (:func:`compliance`) also regularises, but uniformly:
    with c = 10 U it softened the smooth modes too (a tank at rest bounced like a weakly
    compressible one), so it is an option, not the default.

    ``theta < 1`` damps it by a factor :math:`-\theta` per step; ``theta = 0`` is the standard
    projection :math:`G_n v^{n+1/2} = 0`, first order in the constraint's timing. The
    position level's default target (:math:`J^{n+1} = \max(J^n, 1)`, module docstring) has no such mode;
    eq. (20) as printed has it at the position level.

    The incremental recursion's own neutral mode. Whatever theta, the pressure that acts in step n
    is :math:`\bar P^n = P^{n-1/2} + \tfrac12\Delta P`, so :math:`P^{n+1/2} = 2\bar P^n - P^{n-1/2}`:
    the split carries an alternating part that no constraint sees. In a fixed configuration it is
    harmless; in the Taylor-Green vortex (periodic, 20 x 20, theta = 0, a 0.001 dx jitter) we measured
    the pressure growing from 300 Pa to 4.7e4 Pa in 30 steps at dt = 0.004, and to 3.3e4 Pa by step 8
    at dt = 0.016 (the physical amplitude is 250 Pa), before the velocity blew up. ``incremental=False`` (Chorin) drops
    :math:`P^{n-1/2}` from the predictor and the Dirichlet values, so the solve returns
    :math:`\Delta P = 2\bar P^n` with no memory of earlier steps: the same run stays at the physical
    amplitude. Use it with ``theta = 0`` (with theta = 1 the constraint itself keeps the
    alternating velocity mode above).

    Density feedback. The velocity-level constraint makes the density rate vanish at
    :math:`x_n`; the density change over a step is then :math:`O(\Delta t^2)` (the curvature of the
    summation density along the motion: 0.9 % a step at the advective CFL of the Taylor-Green
    vortex, accumulating). With ``density_feedback = beta`` the constraint asks that the density
    error :math:`\rho_a - \rho_0` be removed at the rate beta per step,

    .. math:: D_w G(\mathbf{v}^{n+1/2} + \theta\mathbf{v}^{n-1/2}) =
        -(1+\theta)\,\frac{\beta}{\Delta t}\,D_w(\rho - \rho_0),

    i.e. the rhs of the system gains :math:`(1+\theta)\beta D_w(\rho - \rho_0)/\Delta t` (a
    Baumgarte term; Shao & Lo's density-invariant ISPH is beta = 1 on its own). In a box without a
    Dirichlet value its mean is removed with the rest of the rhs (a uniform density offset, such as
    a stretched lattice's, is no compression). ``Scene.projection = "standard"`` is
    ``theta = 0, incremental = False, density_feedback = 1``. On the dam break (a/20, the paper's
    form, unilateral walls) a compression-only feedback of 0.5 stopped the run at t = 0.045 s
    (12 % density error) against t = 0.96 s without: it is not used there.

    Compression-only feedback (``feedback_compression_only=True``: :math:`\max(\rho - \rho_0, 0)` in
    place of :math:`\rho - \rho_0`). A density deficit is not always an expansion: a particle within 2h
    of a free surface has a deficient kernel support, and the rows just below the surface sit at
    0.95-1 :math:`\rho_0`, above the free-surface threshold, so they keep their constraint. The two-sided
    term asks them to regain :math:`\rho_0` within a step, which pulls the surface down: a hydrostatic
    tank (standard form, float32, 400 particles) moved at 0.2 m/s at t = 1 s, against 0.006 m/s with
    the compression-only term. On SPlisHSPlasH's dam break (4,851 particles, to t = 1 s) the fluid's SPH
    volume changed by -0.42 % from t = 0.3 to 1 s with the two-sided term and by +0.08 % with compression
    only, and the run took 316 s against 243 s (one loaded core, 2026-12-16); on PySPH's, about 480 s
    against 168 s.
    SPlisHSPlasH's DFSPH and IISPH likewise correct compression only. Where no free surface can form (a
    periodic box, a closed cavity) every deficit is an expansion and the two-sided term is right:
    :attr:`~vsph_jax.scenes.Scene.projection_options` chooses compression only for scenes with a free surface.

    Unilateral walls (``wall_contact="unilateral"``, velocity level). A wall may push but not pull: the first
    solve gives every wall unknown its :math:`P^{n+1/2}`, those that come out negative are released (P = 0, no
    constraint) and the reduced system is solved again from the form's own start (the last step's pressure in
    the standard form, zero for the paper's increment), not from the first solution (the comment at the second
    solve says why). The first solve is then only the decision which walls pull: on a dam break most steps
    release some, and the digits of its solution beyond the walls' signs are discarded. So it stops at
    ``release_tolerance`` times the solver's tolerance (default 3), and a step that releases no wall goes on from
    its solution, on the same system, to the solver's own tolerance (the start's residual is then that of the
    looser stop, above the tolerance, so CG goes on from it; a start after a release is another system, where
    the first solve's residual already met the tolerance). Every step's pressure is thus a solve at the solver's
    tolerance (its true residual is the step's ``solver_residual``); the released set can differ from that of a
    solve at the full tolerance only at walls whose pressure is within the looser stop of zero. Measured
    2026-12-24 (float32, the standard form, to t = 1 s): SPlisHSPlasH's dam break at ``--cfl 0.75`` 10.3
    operator applications a step against 14.0 at ``release_tolerance=1`` (2 / 5 / 10: 11.6 / 10.8 / 9.5; largest
    compression 3.8 % against 4.3 %, 3.9 / 4.9 / 4.9 %), at its default fixed dt 6.3 against 8.5; PySPH's dam break
    at fixed dt 0.8-1.3 times the default: the same runs reach t = 1 s (0.8-1.1) and the same stop at the far
    wall's impact (1.2, 1.3; density beyond 5 % at t = 0.73 s) with either factor.
    """
    if constraint not in ("velocity", "position"):
        raise ValueError(f"constraint={constraint!r}; allowed: 'velocity', 'position'")
    if wall_contact not in ("bilateral", "unilateral"):
        raise ValueError(f"wall_contact={wall_contact!r}; allowed: 'bilateral', 'unilateral'")
    if position_target not in ("compression", "average"):
        raise ValueError(f"position_target={position_target!r}; allowed: 'compression', 'average'")
    if wall_contact == "unilateral" and constraint == "position" and newton_iterations < 2:
        raise ValueError(f"newton_iterations={newton_iterations!r} with wall_contact='unilateral'; the position level "
                         f"releases pulling walls after its first iteration and needs at least 2")
    if not density_feedback >= 0.0:
        raise ValueError(f"density_feedback={density_feedback!r}; expected a number >= 0")
    if not 0.0 <= theta <= 1.0:
        raise ValueError(f"theta={theta!r}; expected a number in [0, 1]")
    if isinstance(release_tolerance, bool) or not (isinstance(release_tolerance, (int, float))
                                                   and 1.0 <= release_tolerance <= 1e3):
        raise ValueError(f"release_tolerance={release_tolerance!r}; expected a number in [1, 1000] (a factor on the "
                         f"solver's tolerance)")
    if constraint == "position" and neighbor.skin == 0:
        raise ValueError("constraint='position' with a neighbour search of skin 0: the position level evaluates "
                         "densities at x^{n+1} with the list built at x^n, which needs a skin > 0")
    if not 0.0 <= free_surface_threshold < 1.0:
        raise ValueError(f"free_surface_threshold={free_surface_threshold!r}; expected a number in [0, 1)")
    def at_support(x, pairs, system):
        """The step's pairs (see ``compact_pairs``) and whether a row overflowed."""
        if not compact_pairs:
            return pairs, jnp.zeros((), bool)
        return step_pairs(x, pairs, system, neighbor)

    def get_solver(dtype):
        return default_solver(dtype) if solver is None else solver

    def solve_with(ps, slv, diagonal, rhs, scale, guess=None, deferred=False):
        """The solve on the constrained unknowns; ``deferred``: its SolveInfo as a function (LinearSolver.solve_deferred)."""
        if guess is not None:
            guess = jnp.where(ps.constrained, guess, 0.0)
        y, info = slv.solve_deferred(ps.apply, jnp.where(ps.constrained, rhs, 0.0), diagonal, rhs.shape[0], scale,
                                     guess=guess)
        return jnp.where(ps.constrained, y, 0.0), (info if deferred else info())

    def rhs_scale(ps, system, speed):
        """|b| of a fully compressive flow: D_w rho0 |v| / h per constrained unknown."""
        typical = ps.restrict(ps.weight * system.model.rest_density * speed / system.model.h)
        return jnp.linalg.norm(jnp.where(ps.constrained, typical, 0.0))

    def init_fn(state: State, nbrs: NeighborList, system: System, dt):
        """Starting pressure P^{-1/2} (see above); returns (state, SolveInfo)."""
        nbrs = neighbor.update(state.position, nbrs)
        x, v = state.position, state.velocity
        # the whole list, not the support's pairs: it runs once, and the driver redoes chunks, not this solve,
        # when a list overflows, so a truncated selection here would stay in P^{-1/2} (review, 2026-12-17)
        pairs = pairs_of(nbrs)
        ps = pressure_system(x, system, pairs, dt, free_surface_threshold, stabilization)
        force = explicit_force(x, v, None, split_hyperviscosity(system)[0], ps)
        fluid = system.particles.fluid[:, None]
        v_tilde = jnp.where(fluid, v + dt * force / system.particles.mass[:, None], v)
        diagonal = ps.jacobi_diagonal()
        rhs = 0.5 * ps.restrict(ps.weight * ps.density_rate(v_tilde + v))
        speed = jnp.linalg.norm(v_tilde, axis=-1) + jnp.linalg.norm(v, axis=-1)
        y, info = solve_with(ps, get_solver(x.dtype), diagonal, rhs, 0.5 * rhs_scale(ps, system, speed))
        p0 = ps.expand(y)
        return dataclasses.replace(state, pressure=p0, pressure_half=p0), info

    def step_fn(state: State, nbrs: NeighborList, system: System, dt):
        particles = system.particles
        nbrs = neighbor.update(state.position, nbrs)
        pairs = pairs_of(nbrs)
        x, v, p_old = state.position, state.velocity, state.pressure_half
        if not incremental:
            p_old = jnp.zeros_like(p_old)
        fluid = particles.fluid[:, None]
        shifting = system.model.shifting
        if shifting is not None:  # opt-in, non-variational: see vsph_jax.shifting (as in the explicit step)
            x, v = shifting(x, v, density(x, system, pairs), system, pairs, dt)
            nbrs = neighbor.update(x, nbrs)  # the list's error bits stay set through an update (jax-md's too)
            pairs = pairs_of(nbrs)
        pairs_reach = pairs  # out to cutoff + skin: for the densities at x_{n+1} of the position-level form
        pairs, lost = at_support(x, pairs, system)
        nbrs = mark_slots_overflow(nbrs, lost)  # a capacity sized from the slots: the driver grows the slots

        ps = pressure_system(x, system, pairs, dt, free_surface_threshold, stabilization)
        slv = get_solver(x.dtype)
        # eq. (32): forces of the Lagrangian (23) at x_n with P^{n-1/2} frozen, and viscosity
        predictor_system, hyper_system = split_hyperviscosity(system)
        force = explicit_force(x, v, p_old if incremental else None, predictor_system, ps)
        v_tilde = jnp.where(fluid, v + dt * force / particles.mass[:, None], v)

        scale = rhs_scale(ps, system, jnp.linalg.norm(v_tilde, axis=-1) + jnp.linalg.norm(v, axis=-1))

        def solver_for(ps):
            diagonal = ps.jacobi_diagonal()
            # P^{n+1/2} = 0 on unknowns without a constraint (free surface): a Dirichlet value
            known = jnp.where(ps.unknown & ~ps.constrained, -p_old, 0.0)
            # no Dirichlet value anywhere (periodic box, closed cavity): the pressure's constant is free
            no_dirichlet = ~jnp.any(ps.unknown & ~ps.constrained)
            n_constrained = jnp.maximum(jnp.sum(ps.constrained), 1)

            def solve(rhs, guess=None, deferred=False, loose=1.0):
                # ``loose``: a factor on the solver's tolerance (the unilateral walls' first solve)
                solver_here = slv.loosened(loose)
                # No Dirichlet value (periodic box, closed channel): a uniform pressure exerts no force, so
                # A is (nearly) singular along the constant and the system is consistent only for a rhs
                # orthogonal to it (the rhs's mean is the rate of the total SPH volume, round-off and
                # O(h^2) here). Without this CG stalled in a closed Poiseuille channel (residual 1e-5 after
                # 2,000 iterations, step 108).
                mean = jnp.sum(jnp.where(ps.constrained, rhs, 0.0)) / n_constrained
                rhs = jnp.where(no_dirichlet & ps.constrained, rhs - mean, rhs)
                if guess is None:
                    return solve_with(ps, solver_here, diagonal, rhs, scale, deferred=deferred)
                # start from `guess` (only the physical rhs has its mean removed: the solution does not depend
                # on the start). The tolerance is relative to the whole system's rhs, |A x - b| <= tol |b|:
                # relative to the change's rhs b - A guess, which a good guess makes round-off, float32 cannot
                # meet it (the dam break at dx = 0.03 from rest stopped at step 1 with a "residual" of 0.71 of
                # a rhs of round-off) (over the rows the solvers keep: diagonal > 0, see
                # ConjugateGradient.solve). CG starts at x0 = guess with the solvers' shift eps diag(A) on the
                # change x - guess only (ConjugateGradient.solve). Until 2026-12-24 this solved for the change
                # from zero, rhs - A guess, which costs one application more (A guess, and jax's CG's A 0). A
                # start at x0 = guess with the shift on the whole pressure (2026-12-22) took 12 operator
                # applications a step against 6 (SPlisHSPlasH's dam break at t = 0.31 s), put down then to the
                # shift; but eps diag(A) guess is small there (4e-7 against a stopping residual of 6e-3 at
                # t = 0.5 s, 2026-12-24), so that cause is not established (the two trajectories' states also
                # differ in what a step costs: 4 against 8 applications a solve at t = 0.31 s, either code)
                whole = jnp.linalg.norm(jnp.where(diagonal > 0, rhs, 0.0))
                return solve_with(ps, solver_here, diagonal, rhs, jnp.maximum(scale, whole), guess=guess,
                                  deferred=deferred)

            return known, no_dirichlet, solve

        def constraint_rhs():
            """b of eq. (41) before the Dirichlet values are moved over: the same for every wall-contact
            set (``restrict``, ``weight`` and ``rho`` do not depend on which unknowns are constrained)."""
            rhs = ps.restrict(ps.weight * ps.density_rate(v_tilde + theta * v))
            if density_feedback:
                err = ps.rho - system.model.rest_density
                if feedback_compression_only:
                    err = jnp.maximum(err, 0.0)
                rhs = rhs + (1.0 + theta) * density_feedback / dt * ps.restrict(ps.weight * err)
            return rhs

        def velocity_increment(ps, rhs):
            """The solve of eq. (41) for the constrained set of ``ps``, as a function ``increment(deferred=False,
            loose=1.0, start=None) -> (dP, info, no_dirichlet)``: ``deferred``, its SolveInfo as a function;
            ``loose``, a factor on the solver's tolerance; ``start``, a solution of this system to go on from (else
            the form's own start, below). The system's preparation (its Dirichlet values moved to the rhs: an
            application of A in the incremental form) is made once, for every solve of it."""
            known, no_dirichlet, solve = solver_for(ps)
            if incremental:
                rhs = rhs - ps.apply_from(known)

            def increment(deferred=False, loose=1.0, start=None):
                if start is not None:
                    guess = start - known
                elif incremental:
                    guess = None
                else:
                    # Chorin's form drops P^{n-1/2}, so its Dirichlet values are all zero (nothing to move to the
                    # rhs). The whole pressure: CG starts from the last step's (P^{n-1/2} = that step's dP;
                    # solve_with keeps it on the constrained unknowns); from zero, float32 CG stalled at 1.01e-3 >
                    # tol on the 4,851-particle dam break (the whole hydrostatic pressure each step)
                    guess = state.pressure_half
                y, info = solve(rhs, guess=guess, deferred=deferred, loose=loose)
                return y + known, info, no_dirichlet

            return increment

        def release_pulling_walls(ps, dp):
            """Unilateral walls: a wall may push but not pull. Wall unknowns whose P^{n+1/2} = P^{n-1/2} + dP
            came out negative lose their constraint (P = 0 there, the fluid may leave the wall); returns them
            and the reduced system. The mask is discrete, so gradients treat it as a constant."""
            release = ps.constrained & ~particles.fluid & (p_old + dp < 0)
            return release, eqx.tree_at(lambda s: s.constrained, ps, ps.constrained & ~release)

        if constraint == "velocity":
            rhs = constraint_rhs()
            unilateral = wall_contact == "unilateral"
            # unilateral: the first solve's SolveInfo is computed only where it is kept, no wall released (its true
            # residual is an application of A, and most steps release some walls and solve again); with
            # release_tolerance > 1 the first solve only decides which walls pull, at a looser tolerance, and the
            # step's pressure is always a second solve at the solver's own ("Unilateral walls")
            loose = release_tolerance if unilateral else 1.0
            increment = velocity_increment(ps, rhs)
            dp, info, no_dirichlet = increment(deferred=unilateral, loose=loose)
            if unilateral:
                # the released walls' system is solved again (release_pulling_walls)
                release, ps_released = release_pulling_walls(ps, dp)
                # the second solve reuses the first one's rhs (the same vector) but not its solution as a
                # start: from it CG stopped at once (the global residual already met tol, the fluid next to the
                # released walls was not solved again) and on SPlisHSPlasH's dam break (6,519 particles, float32,
                # 2026-12-17) the paper's form then failed at t = 0.25 s instead of 0.90 s; on PySPH's the paper's
                # form at 0.36 s instead of 0.74 s and the standard form at 0.73 s instead of reaching t = 1 s.
                # Retried 2026-12-23 for the standard form alone (float32, tol 1e-3; the paper's incremental form
                # failed examples/validate_dam_break.py at a/30 with it, density 5.02 % at t = 0.445 s): the
                # second solve then takes about 3 operator applications instead of about 9 (SPlisHSPlasH's dam
                # break at `--cfl 0.75`: 11.5 a step against 18.1, the run 0.72-0.875 of the time in five pairs
                # of processes), but at a fixed dt on PySPH's geometry 2 of 6 runs (dt 0.8-1.2 times the default)
                # stopped at the far-wall impact (density 5.6 % at t = 0.73 s; CG stalled at 1.5e-3 in both
                # solves at t = 0.86 s) where all 6 from the last step's pressure reached t = 1 s. The speed is
                # the tolerance's allowance, not a better start: the release leaves a residual near tol, and
                # asking the second solve for a tenth of its own starting residual as well cost more applications
                # than this cold start (17-28 a step); in float64 at tol 1e-6 the start made no difference (22
                # against 22 applications at step 11 of the falling column, dx = a/10). Not adopted.
                first = dp
                kept = ((lambda: increment(start=first)) if loose != 1.0  # the same system, to the full tolerance
                        else (lambda: (first, info(), no_dirichlet)))
                dp, info, no_dirichlet = jax.lax.cond(jnp.any(release), lambda: velocity_increment(ps_released, rhs)(),
                                                      kept)
        else:
            known, no_dirichlet, solve = solver_for(ps)
            rho0 = system.model.rest_density
            j_n = rho0 / ps.rho
            to_rate = particles.mass / (rho0 * dt)
            dp = known
            info = None
            for iteration in range(newton_iterations):
                v_new = jnp.where(fluid, v_tilde + 0.5 * dt * ps.pressure_acceleration(ps.expand(dp)), v)
                x_new = system.space.shift(x, dt * jnp.where(fluid, v_new, 0.0))  # walls stay put (a lid is a belt)
                j_new = rho0 / constraint_density(x_new, system, pairs_reach, x_new)
                if position_target == "average":  # eq. (20)
                    gap = j_new + j_n - 2.0
                else:  # compressed particles back to rho0, the others keep their J (module docstring)
                    gap = j_new - jnp.maximum(j_n, 1.0)
                # the stabilisation is part of the residual (module docstring): A, L included, is then its
                # Jacobian at x_n, and the iterations are Newton's up to the change of G over the step
                resid = (ps.restrict(to_rate * gap + ps.stabilization(ps.expand(dp)))
                         + ps.compliance * (ps.expand(p_old) + dp))
                delta, info = solve(-resid)
                dp = dp + delta
                if wall_contact == "unilateral" and iteration == 0:
                    # as at the velocity level (release_pulling_walls), after the first Newton step: P = 0 on the
                    # released walls (the Dirichlet value -P^{n-1/2} in dP) and the remaining iterations solve the
                    # reduced set; every later iterate's residual is then that of the reduced set, at the x_{n+1}
                    # its dP gives (module docstring)
                    release, ps = release_pulling_walls(ps, dp)
                    known, no_dirichlet, solve = solver_for(ps)
                    dp = jnp.where(release, known, dp)
        dp = ps.expand(dp)
        # fix the free constant of pressure where nothing else does (periodic, no free surface)
        vol = particles.mass / ps.rho

        def fix_constant(p):
            return jnp.where(no_dirichlet, p - jnp.sum(vol * p) / jnp.sum(vol), p)

        p_new = fix_constant(ps.expand(p_old) + dp)

        v_new = jnp.where(fluid, v_tilde + 0.5 * dt * ps.pressure_acceleration(dp), v)
        x_new = system.space.shift(x, dt * jnp.where(fluid, v_new, 0.0))  # walls stay put (a lid is a belt)
        v_new = hyperviscous_step(v_new, hyper_system, ps, dt)  # its own fractional step (module docstring)

        p_mean = fix_constant(ps.expand(p_old) + 0.5 * dp)
        new_state = State(position=x_new, velocity=v_new, pressure=p_mean, time=state.time + dt, step=state.step + 1,
                          pressure_half=p_new)
        energy = kinetic_energy(0.5 * (v + v_new), particles) + external_energy(x, system)
        stats = step_stats(new_state, ps.rho, system, energy=energy, overflow=did_overflow(nbrs),
                           solver_residual=info.residual, solver_failed=~info.converged,
                           free_surface=jnp.sum(particles.fluid & ~ps.constrained))
        return new_state, nbrs, stats

    return init_fn, step_fn
