r"""The discrete Lagrangian (eqs. 6, 16, 23), its energy terms and the dissipation.

Contract: the model is one pytree (:class:`Model`) whose array leaves are the
physical parameters (``h``, rest density, gravity, bulk modulus, viscosity, ...);
each physics term is a strategy object, present only if the scene needs it (a
term set to ``None`` or left out of ``dissipation`` costs nothing). Every force of
the solvers is a derivative of the functions in this module, taken by JAX:

* conservative forces: :math:`-\partial\Pi/\partial\mathbf{x}` by ``jax.grad`` of
  :func:`potential_energy` (never a hand-written pressure loop);
* viscous forces: :math:`-\partial R/\partial\mathbf{v}` of a Rayleigh dissipation
  function (Lagrange-d'Alembert principle), by ``jax.grad`` of
  :func:`rayleigh_dissipation`.

Energy terms (sums over particles ``a``, reference volume :math:`V^0_a = m_a/\rho_0`):

.. math::
    K = \tfrac12\sum_a m_a |\mathbf{v}_a|^2, \qquad
    \Pi_{ext} = -\sum_a m_a\,\mathbf{g}\cdot\mathbf{x}_a, \qquad
    \Pi_{iso} = 0\ \text{(Newtonian fluid)},

.. math::
    \Pi_{vol} = \sum_a V^0_a\,\psi(J_a), \quad J_a = \rho_0/\rho_a .

With the quadratic complementary energy of eqs. (14)-(15), eliminating p by its
stationarity condition :math:`p = k (J - 1)` gives :math:`\psi = \tfrac12 k (J-1)^2`
(:class:`QuadraticEnergy`); :class:`TaitEnergy` is the energy whose derivative is
Tait's equation of state. The paper's p is a tension-positive stress: the pressure
used everywhere here is :math:`P = -p = -\psi'(J)`.

The force that :func:`potential_energy` yields by autodiff, written out (eq. 31 with
a finite bulk modulus, checked in ``tests/test_lagrangian.py``):

.. math::
    \mathbf{f}_a = -\frac{\partial \Pi_{vol}}{\partial \mathbf{x}_a}
    = -m_a\sum_b m_b\Big(\frac{P_a}{\rho_a^2} + \frac{P_b}{\rho_b^2}\Big)\nabla_a W_{ab}.

Walls. Wall particles are fixed or moving with a prescribed velocity: they are
holonomic constraints, not degrees of freedom. They carry mass (they enter every
fluid density) and, so that the pair force above is symmetric at the wall, they
carry volumetric energy too, with the density ``rho_w + delta_w`` where
:math:`\delta_w` restores the support that a wall of few layers lacks. Wall
pressure is never negative (a wall does not pull the fluid). Forces on wall
particles are discarded by the integrators.

Free surface (weakly compressible scheme). Fluid particles near a free surface have
deficient kernel support and so :math:`\rho < \rho_0`; unless ``allow_tension`` is
set, the energy is flat for :math:`J > 1` (P = 0 there), which keeps the energy C1.

References:
    Kulasegaram & Bonet, eqs. (5)-(16), (21)-(23), (31); Bonet & Lok (1999);
    Morris, Fox & Zhu (1997) for the laminar viscosity; Monaghan (1992, 1994) for
    the artificial viscosity.
"""
from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp

from .density import PairGeometry, density_from_geometry, pair_geometry
from .kernels import Kernel, dot, dot_components
from .neighbors import Pairs, Space
from .particles import Particles

__all__ = [
    "VolumetricEnergy",
    "TaitEnergy",
    "QuadraticEnergy",
    "Dissipation",
    "MorrisViscosity",
    "ArtificialViscosity",
    "Hyperviscosity",
    "Model",
    "System",
    "kinetic_energy",
    "external_energy",
    "isochoric_energy",
    "volumetric_energy",
    "potential_energy",
    "potential_of_density",
    "lagrangian",
    "lagrangian_and_geometry",
    "discrete_lagrangian",
    "rayleigh_dissipation",
    "dissipation_of_geometry",
    "pressure",
    "density",
    "geometry_and_density",
    "fluid_pairs",
    "constraint_density",
    "pressure_energy",
    "pressure_energy_of_density",
    "discrete_lagrangian_fractional",
]


# --------------------------------------------------------------------------- terms
class VolumetricEnergy(eqx.Module):
    r"""Abstract volumetric strain-energy density :math:`\psi(J)` per reference volume."""

    allow_tension: bool = eqx.field(static=True, default=False)

    @abc.abstractmethod
    def psi(self, J: jax.Array) -> jax.Array:
        """Energy density, with psi(1) = psi'(1) = 0."""

    @abc.abstractmethod
    def sound_speed(self, rest_density) -> jax.Array:
        """Speed of sound at rest, sqrt(K / rho0) with K the bulk modulus at J = 1."""

    def pressure(self, J: jax.Array) -> jax.Array:
        """Raw pressure P = -psi'(J), by forward-mode autodiff (elementwise)."""
        return -jax.jvp(self.psi, (J,), (jnp.ones_like(J),))[1]


class TaitEnergy(VolumetricEnergy):
    r"""Tait's equation of state :math:`P = B((\rho/\rho_0)^\gamma - 1) = B(J^{-\gamma} - 1)`.

    Its energy density, :math:`\psi = -\int_1^J P\,dJ`, is

    .. math:: \psi(J) = B\Big(\frac{J^{1-\gamma} - 1}{\gamma - 1} + J - 1\Big).
    """

    stiffness: jax.Array = 0.0
    gamma: jax.Array = 7.0

    def __check_init__(self):
        if isinstance(self.stiffness, (int, float)) and not self.stiffness > 0:
            raise ValueError(f"TaitEnergy.stiffness must be positive, got {self.stiffness!r}")

    @classmethod
    def from_sound_speed(cls, sound_speed, rest_density, gamma=7.0, allow_tension=False):
        """B = rho0 c^2 / gamma, so that c^2 = dP/drho at rest."""
        c = jnp.asarray(sound_speed)
        stiffness = jnp.asarray(rest_density) * c**2 / gamma
        return cls(allow_tension=allow_tension, stiffness=stiffness, gamma=jnp.asarray(gamma, stiffness.dtype))

    def psi(self, J):
        g = self.gamma
        return self.stiffness * ((J ** (1.0 - g) - 1.0) / (g - 1.0) + J - 1.0)

    def sound_speed(self, rest_density):
        return jnp.sqrt(self.stiffness * self.gamma / rest_density)


class QuadraticEnergy(VolumetricEnergy):
    r"""Eqs. (14)-(15) with finite bulk modulus k: :math:`\psi = \tfrac12 k (J-1)^2`, P = k(1 - J)."""

    bulk_modulus: jax.Array = 0.0

    def psi(self, J):
        return 0.5 * self.bulk_modulus * (J - 1.0) ** 2

    def sound_speed(self, rest_density):
        return jnp.sqrt(self.bulk_modulus / rest_density)


class Dissipation(eqx.Module):
    """Abstract Rayleigh dissipation function R(v) >= 0 at a fixed configuration."""

    @abc.abstractmethod
    def __call__(self, geom: PairGeometry, velocity, rho, particles: Particles, model: "Model") -> jax.Array:
        ...


def _pair_terms(geom: PairGeometry, velocity, particles: Particles, model: "Model"):
    pairs = geom.pairs
    # v_a - v_b by components (a tuple, as the geometry's displacement: see density.pair_geometry)
    v_ab = tuple(pairs.of_i(velocity[:, c]) - pairs.of_j(velocity[:, c]) for c in range(velocity.shape[-1]))
    dwdr = model.kernel.dw_dr(geom.r, model.h)
    m_i, m_j = pairs.of_i(particles.mass), pairs.of_j(particles.mass)
    fluid = particles.fluid
    fluid_i, fluid_j = pairs.of_i(fluid), pairs.of_j(fluid)
    eta2 = 0.01 * model.h**2
    return pairs, v_ab, dwdr, m_i * m_j, fluid_i, fluid_j, eta2


class MorrisViscosity(Dissipation):
    r"""Laminar viscosity of Morris et al. (1997) as a Rayleigh function.

    .. math::
        R = \frac14\sum_a\sum_b c_{ab}|\mathbf{v}_{ab}|^2,\quad
        c_{ab} = m_a m_b\,\frac{\nu(\rho_a+\rho_b)}{\rho_a\rho_b}\,
        \frac{-r_{ab}W'(r_{ab})}{r_{ab}^2 + 0.01h^2} \ge 0,

    whose velocity gradient is Morris's force
    :math:`-\partial R/\partial \mathbf{v}_a = -\sum_b c_{ab}\mathbf{v}_{ab}`.
    ``no_slip=False`` drops the fluid-wall pairs (free-slip walls).

    No-slip walls (Morris et al. 1997, sec. 3.3): a wall particle B seen from fluid particle A
    takes the velocity that extrapolates A's velocity (relative to the wall) to zero at the wall
    surface, :math:`\mathbf{v}_B = \mathbf{v}_w - (d_B/d_A)(\mathbf{v}_A - \mathbf{v}_w)`, so that
    :math:`\mathbf{v}_{AB} = \beta_{AB}(\mathbf{v}_A - \mathbf{v}_w)` with
    :math:`\beta_{AB} = \min(\beta_{max}, 1 + d_B/d_A)`, :math:`d` the distances to the wall
    surface. The fluid particle's force :math:`-\sum_B c_{AB}\beta_{AB}(\mathbf{v}_A - \mathbf{v}_w)`
    is the velocity gradient of R with :math:`c_{AB}` weighted by :math:`\beta_{AB}` (walls are not
    integrated, so their share does not matter): R stays quadratic in v. Without it the fluid
    sticks to the wall particles' own positions, half a spacing inside the wall: a Poiseuille
    channel then flows as if it were one spacing wider (about 10 % fast at 20 particles across).
    Morris et al. cap beta at 1.5; with that cap a Poiseuille channel 10 particles across ran 9.4 %
    fast at steady state here (2.6 % with 2, 2.0 % with 3: ``validate_poiseuille.py``), so the
    default cap is 3.
    ``wall_box = (lower, upper)`` is the fluid region whose faces are the wall surfaces (-inf/+inf
    where there is no wall: periodic axes, an open top); ``None`` keeps the wall particles' own velocity.
    """

    viscosity: jax.Array = 0.0
    no_slip: bool = eqx.field(static=True, default=True)
    wall_box: tuple | None = None
    beta_max: float = eqx.field(static=True, default=3.0)

    def wall_factor(self, geom, fi, fj):
        r""":math:`\beta_{AB}` per pair (1 for fluid-fluid and wall-wall pairs).

        The wall surface seen by wall particle B is the nearest point p of the fluid box,
        :math:`p = \mathrm{clip}(x_B, \mathrm{lower}, \mathrm{upper})`, with outward normal
        :math:`n = (x_B - p)/|x_B - p|`: :math:`d_B = |x_B - p|`, :math:`d_A = (p - x_A)\cdot n`.
        At a corner n is diagonal; the choice is continuous there (a nearest face would jump).
        """
        pairs = geom.pairs
        lower, upper = self.wall_box
        position = geom.position
        p, out, x_f = [], [], []
        for c in range(position.shape[-1]):  # by components, as the geometry (see density.pair_geometry)
            x_i, x_j = pairs.of_i(position[:, c]), pairs.of_j(position[:, c])
            x_f.append(jnp.where(fi, x_i, x_j))  # the fluid particle of a mixed pair
            x_w = jnp.where(fi, x_j, x_i)
            p.append(jnp.clip(x_w, jnp.asarray(lower[c], x_w.dtype), jnp.asarray(upper[c], x_w.dtype)))
            out.append(x_w - p[c])
        d_w2 = dot_components(out, out)
        d_w = jnp.sqrt(jnp.where(d_w2 > 0, d_w2, 1.0))
        d_f = dot_components([pc - fc for pc, fc in zip(p, x_f)], [oc / d_w for oc in out])
        ratio = jnp.where(d_w2 > 0, d_w, 0.0) / jnp.where(d_f > 0, d_f, 1.0)
        beta = jnp.where(d_f > 0, jnp.minimum(self.beta_max, 1.0 + ratio), self.beta_max)
        return jnp.where(fi != fj, beta, 1.0)

    def __call__(self, geom, velocity, rho, particles, model):
        pairs, v_ab, dwdr, mm, fi, fj, eta2 = _pair_terms(geom, velocity, particles, model)
        rho_i, rho_j = pairs.of_i(rho), pairs.of_j(rho)
        active = geom.mask & (fi | fj)
        if not self.no_slip:
            active = active & fi & fj
        c_wall = 1.0
        if self.no_slip and self.wall_box is not None:
            c_wall = self.wall_factor(geom, fi, fj)
        c = mm * self.viscosity * (rho_i + rho_j) / (rho_i * rho_j) * (-geom.r * dwdr) / (geom.r**2 + eta2) * c_wall
        return 0.25 * jnp.sum(jnp.where(active, c * dot_components(v_ab, v_ab), 0.0))


class ArtificialViscosity(Dissipation):
    r"""Monaghan's artificial viscosity (approaching pairs only) as a Rayleigh function.

    .. math::
        R = \frac14\sum_a\sum_b C_{ab}\min(\mathbf{v}_{ab}\cdot\mathbf{x}_{ab}, 0)^2,\quad
        C_{ab} = m_a m_b\,\frac{\alpha c h}{\bar\rho_{ab}}\,\frac{-W'(r)/r}{r^2 + 0.01h^2},

    whose velocity gradient is :math:`m_a\sum_b m_b \Pi_{ab}\nabla_a W_{ab}` with
    :math:`\Pi_{ab} = -\alpha c h\,\mu_{ab}/\bar\rho_{ab}`.
    """

    alpha: jax.Array = 0.0
    sound_speed: jax.Array = 0.0

    def __call__(self, geom, velocity, rho, particles, model):
        pairs, v_ab, dwdr, mm, fi, fj, eta2 = _pair_terms(geom, velocity, particles, model)
        rho_bar = 0.5 * (pairs.of_i(rho) + pairs.of_j(rho))
        active = geom.mask & (fi | fj)
        safe_r = jnp.where(geom.r > 0, geom.r, 1.0)
        c = mm * self.alpha * self.sound_speed * model.h / rho_bar * (-dwdr / safe_r) / (geom.r**2 + eta2)
        vx = jnp.minimum(dot_components(v_ab, geom.dx), 0.0)
        return 0.25 * jnp.sum(jnp.where(active & (geom.r > 0), c * vx**2, 0.0))


class Hyperviscosity(Dissipation):
    r"""A bi-Laplacian (hyperviscous) damping of the fluid's velocity noise, as a Rayleigh function.

    .. math::
        R = \frac{\nu_4}{2}\sum_{a\in\mathrm{fluid}} m_a\,|\mathbf{L}_a|^2,\qquad
        \mathbf{L}_a = \sum_{b\in\mathrm{fluid}} \frac{m_b}{\rho_b}\,F_{ab}\,(\mathbf{v}_b - \mathbf{v}_a),\quad
        F_{ab} = \frac{-2\,r_{ab}W'(r_{ab})}{r_{ab}^2 + 0.01h^2} \ge 0,

    :math:`\mathbf{L}` being Morris's SPH Laplacian of the velocity (the viscous term's own, over fluid pairs),
    and :math:`R` the discrete :math:`\tfrac12\int\rho\,\nu_4|\nabla^2\mathbf{v}|^2`. Its velocity gradient,
    taken by ``jax.grad`` like every other dissipative force, is
    :math:`-\partial R/\partial\mathbf{v}_a = -\nu_4\,[\mathsf{L}^T\mathsf{M}\,\mathsf{L}\,\mathbf{v}]_a`
    (per component; :math:`\mathsf{L}` the matrix of the map :math:`\mathbf{v}\mapsto\mathbf{L}`, :math:`\mathsf{M}`
    the fluid masses), the discrete :math:`-\rho\,\nu_4\nabla^4\mathbf{v}`; ``tests/test_lagrangian.py`` checks it
    against that matrix product. Properties that follow from the form: R is quadratic and :math:`\ge 0`, so the
    force dissipates (:math:`\dot E = -2R`); R does not change when a uniform velocity is added to the fluid, so the
    forces sum to zero (momentum is kept); walls do not enter (the viscous term carries the wall condition).

    Why. A Fourier mode of wavenumber k is damped at the rate :math:`\nu_4 k^4` against the viscosity's
    :math:`\nu k^2`; with :math:`\nu_4 = c\,\nu h^2` (the scenes' ``hyperviscosity = c``) their ratio is
    :math:`c\,(hk)^2`: about :math:`c\,(\pi h/dx)^2` at the lattice's scale (34 c at h = 1.85 dx) and
    :math:`c\,(hk)^2 \to 0` as :math:`h \to 0` for a resolved flow (0.11 c for the Taylor-Green mode at 50 x 50
    with that h): it damps particle-scale velocity noise, which a max-speed measure reads, and leaves the resolved
    flow almost alone, a consistent term of second order in h. Opt-in (off by default); not in the paper. It is
    explicit: in the explicit scheme's force like the viscosity, in the projection as a step of its own after the
    correction (:mod:`vsph_jax.projection`, "Hyperviscosity"), so :func:`~vsph_jax.diagnostics.time_step_limits`
    bounds dt by it (``hyperviscous``).
    """

    coefficient: jax.Array = 0.0  # nu_4 (m^4/s): a leaf of its own (scenes.build sets c nu h^2 once; changing the
    # viscosity or h of a built system later, e.g. through inverse.Viscosity, leaves it as it is)

    def __call__(self, geom, velocity, rho, particles, model):
        pairs = geom.pairs
        fluid = particles.fluid
        active = geom.mask & pairs.of_i(fluid) & pairs.of_j(fluid)
        eta2 = 0.01 * model.h**2
        weight = jnp.where(active, -2.0 * geom.r * model.kernel.dw_dr(geom.r, model.h) / (geom.r**2 + eta2), 0.0)
        weight = weight * pairs.of_j(particles.mass / rho)
        row = pairs.sum_over_j(weight)
        total = 0.0
        for c in range(velocity.shape[-1]):  # by components, as the geometry (see density.pair_geometry)
            vc = velocity[:, c]
            lap = pairs.sum_over_j(weight * pairs.of_j(vc)) - row * vc
            total = total + jnp.sum(jnp.where(fluid, particles.mass * lap * lap, 0.0))
        return 0.5 * self.coefficient * total


class Model(eqx.Module):
    """Physical model: kernel, smoothing length, rest density and the physics terms.

    ``volumetric=None`` means incompressible (the projection method supplies the
    pressure); ``gravity=None`` means no body force. ``shifting`` (a
    :class:`vsph_jax.shifting.ParticleShifting`, explicit scheme only) is a numerical
    regularisation outside the Lagrangian; ``None`` (the default) keeps the step variational.
    """

    kernel: Kernel
    h: jax.Array
    rest_density: jax.Array
    volumetric: VolumetricEnergy | None = None
    gravity: jax.Array | None = None
    dissipation: tuple = ()
    shifting: eqx.Module | None = None

    def sound_speed(self) -> jax.Array:
        if self.volumetric is None:
            raise ValueError("an incompressible model (volumetric=None) has no sound speed")
        return self.volumetric.sound_speed(self.rest_density)


class System(eqx.Module):
    """Everything a step needs besides the state: particles, model and (static) space."""

    particles: Particles
    model: Model
    space: Space = eqx.field(static=True)


# ----------------------------------------------------------------------- energies
def density(position, system: System, pairs: Pairs) -> jax.Array:
    """Summation density of eq. (4) with the wall offset."""
    return geometry_and_density(position, system, pairs)[1]


def geometry_and_density(position, system: System, pairs: Pairs):
    """The pairs' geometry at ``position`` and the summation density (eq. 4, wall offset) built from it, for a
    caller that evaluates more pair sums at ``position`` (the pressure system, the dissipation)."""
    model = system.model
    geom = pair_geometry(position, pairs, system.space, model.kernel, model.h)
    return geom, density_from_geometry(geom, system.particles.mass, model.kernel, model.h,
                                       system.particles.density_offset)


def fluid_pairs(pairs: Pairs, particles: Particles) -> jax.Array:
    """Per pair: at least one particle is fluid (the pairs whose kernel depends on a degree of freedom;
    the projection's density Jacobian keeps exactly these, as :func:`constraint_density` does)."""
    return pairs.of_i(particles.fluid) | pairs.of_j(particles.fluid)


def constraint_density(position, system: System, pairs: Pairs, frozen_position=None) -> jax.Array:
    """Summation density whose derivatives ignore wall-wall pairs (the projection's density).

    Its value equals :func:`density`. Wall-wall pairs depend on no degree of freedom; their
    contribution is held constant, so the density *rate* of a wall particle counts only its fluid
    neighbours, and the relative motion of a moving lid and the fixed side walls stays out of the
    incompressibility constraint (eq. 36).

    ``frozen_position``: where the wall-wall pairs are evaluated. ``None`` evaluates them at
    ``position`` under ``stop_gradient``, which also stops every *outer* derivative of them (with
    respect to h, or to wall positions through a rollout). A caller that takes the inner
    derivative with respect to ``position`` passes the same array again here: the value is the
    same, the derivative with respect to ``position`` still ignores wall-wall pairs, and the
    derivatives with respect to everything else are exact (``tests/test_rollout.py``).
    """
    model = system.model
    geom = pair_geometry(position, pairs, system.space, model.kernel, model.h)
    wall_wall = ~fluid_pairs(pairs, system.particles)
    w = jnp.where(geom.mask, model.kernel(geom.r, model.h), 0.0)
    if frozen_position is None:
        w_ww = jax.lax.stop_gradient(w)
    else:
        frozen = pair_geometry(frozen_position, pairs, system.space, model.kernel, model.h)
        w_ww = jnp.where(frozen.mask, model.kernel(frozen.r, model.h), 0.0)
    w = jnp.where(wall_wall, w_ww, w)
    mass = system.particles.mass
    rho = mass * model.kernel(jnp.zeros((), mass.dtype), model.h) + pairs.sum_over_j(w * pairs.of_j(mass))
    return rho + system.particles.density_offset


def pressure_energy(position, pressure_half, system: System, pairs: Pairs, frozen_position=None) -> jax.Array:
    r"""The position-dependent pressure terms of eq. (23) at step n, as a potential.

    In eq. (23) the term :math:`-\sum_a \tfrac12 p_a (J^{n+1}_a + J^n_a - 2) V^0_a`
    (p tension-positive) depends on :math:`x_n` through :math:`J^n` in both
    :math:`L_{n,n+1}` (with :math:`p^{n+1/2}`) and :math:`L_{n-1,n}` (with
    :math:`p^{n-1/2}`). With the pressure :math:`P = -p` and the average
    :math:`\bar P = (P^{n-1/2} + P^{n+1/2})/2` their sum is

    .. math:: \Pi_P(\mathbf{x}) = -\sum_a \bar P_a V^0_a (J_a(\mathbf{x}) - 1),\quad
        J_a = \rho_0/\rho_a ,

    so the pressure force is :math:`-\nabla\Pi_P = \nabla_x \sum_a \bar P_a m_a/\rho_a`
    (eq. 31); ``pressure_half`` is :math:`\bar P`. ``frozen_position``: see
    :func:`constraint_density`.
    """
    return pressure_energy_of_density(constraint_density(position, system, pairs, frozen_position), pressure_half,
                                      system)


def pressure_energy_of_density(rho, pressure_half, system: System) -> jax.Array:
    r""":math:`\Pi_P` of :func:`pressure_energy` as a function of the densities.

    The projection differentiates it with ``jax.grad`` in rho and applies the transpose of the
    step's linearised density (:math:`\nabla_x\Pi_P = G^T\,\partial\Pi_P/\partial\rho`, the chain
    rule that ``jax.grad`` of :func:`pressure_energy` applies), so the force reuses the kernel
    gradients the pressure solve already holds.
    """
    rho0 = system.model.rest_density
    J = rho0 / rho
    return -jnp.sum(pressure_half * system.particles.mass / rho0 * (J - 1.0))


def discrete_lagrangian_fractional(x_n, x_next, pressure_half, system: System, pairs: Pairs, dt) -> jax.Array:
    r"""Eq. (23) (incompressible, :math:`\hat\Pi_{vol} = 0`) times dt, with P = -p:

    .. math:: L_{n,n+1} = \Delta t\Big[K(v^{n+1/2}) - \Pi_{iso}(x_n) - \Pi_{ext}(x_n)
        + \sum_a \tfrac12 P^{n+1/2}_a (J^{n+1}_a + J^n_a - 2) V^0_a\Big].
    """
    v = _step_velocity(x_n, x_next, system, dt)
    rho0 = system.model.rest_density
    j_n = rho0 / constraint_density(x_n, system, pairs)
    j_next = rho0 / constraint_density(x_next, system, pairs)
    vol = jnp.sum(0.5 * pressure_half * (j_next + j_n - 2.0) * system.particles.mass / rho0)
    return dt * (kinetic_energy(v, system.particles) - isochoric_energy(x_n, system) - external_energy(x_n, system) + vol)


def kinetic_energy(velocity, particles: Particles) -> jax.Array:
    """K = 1/2 sum_a m_a |v_a|^2 over fluid particles (walls are prescribed)."""
    m = jnp.where(particles.fluid, particles.mass, 0.0)
    return 0.5 * jnp.sum(m * dot(velocity, velocity))


def external_energy(position, system: System) -> jax.Array:
    r"""Pi_ext = -sum_a m_a g . x_a over fluid particles (zero without gravity)."""
    g = system.model.gravity
    if g is None:
        return jnp.zeros((), position.dtype)
    m = jnp.where(system.particles.fluid, system.particles.mass, 0.0)
    return -jnp.sum(m * (position @ g))


def isochoric_energy(position, system: System) -> jax.Array:
    """Pi_iso = 0 for a Newtonian fluid (its deviatoric stress is purely viscous)."""
    return jnp.zeros((), position.dtype)


def _tension_kept(J, system: System):
    vol = system.model.volumetric
    tension_ok = system.particles.fluid & vol.allow_tension
    return (J <= 1.0) | tension_ok


def volumetric_energy(rho, system: System) -> jax.Array:
    """Pi_vol = sum_a V0_a psi(J_a), fluid and wall particles (see module docstring)."""
    vol = system.model.volumetric
    if vol is None:
        return jnp.zeros((), rho.dtype)
    rho0 = system.model.rest_density
    J = rho0 / rho
    psi = jnp.where(_tension_kept(J, system), vol.psi(J), 0.0)
    return jnp.sum(system.particles.mass / rho0 * psi)


def pressure(rho, system: System) -> jax.Array:
    """P = -psi'(J) (zero where tension is not allowed); zeros for incompressible models."""
    vol = system.model.volumetric
    if vol is None:
        return jnp.zeros_like(rho)
    J = system.model.rest_density / rho
    return jnp.where(_tension_kept(J, system), vol.pressure(J), 0.0)


def potential_of_density(position, rho, system: System) -> jax.Array:
    """Pi = Pi_iso + Pi_vol + Pi_ext given the summation densities ``rho`` of ``position``."""
    return isochoric_energy(position, system) + volumetric_energy(rho, system) + external_energy(position, system)


def potential_energy(position, system: System, pairs: Pairs):
    """Pi = Pi_iso + Pi_vol + Pi_ext at ``position``; returns (Pi, rho)."""
    rho = density(position, system, pairs)
    return potential_of_density(position, rho, system), rho


def lagrangian(position, velocity, system: System, pairs: Pairs):
    r"""L(x_n, v^{n+1/2}) = K(v^{n+1/2}) - Pi(x_n): the integrand of eq. (6); returns (L, rho)."""
    value, (_, rho) = lagrangian_and_geometry(position, velocity, system, pairs)
    return value, rho


def lagrangian_and_geometry(position, velocity, system: System, pairs: Pairs):
    r""":func:`lagrangian` with the pair geometry it was built from: returns (L, (geom, rho)).

    For a caller that also evaluates the dissipation at ``position`` (:func:`dissipation_of_geometry`): the two
    then share one geometry and one density, so reverse mode transposes each once, not once per term (the
    explicit step's force and its adjoint, :mod:`vsph_jax.explicit`)."""
    geom, rho = geometry_and_density(position, system, pairs)
    return kinetic_energy(velocity, system.particles) - potential_of_density(position, rho, system), (geom, rho)


def _step_velocity(x_n, x_next, system: System, dt):
    """v^{n+1/2} = (x_{n+1} - x_n) / dt with the minimum-image displacement."""
    return system.space.displacement(x_next, x_n) / dt


def discrete_lagrangian(x_n, x_next, system: System, pairs: Pairs, dt) -> jax.Array:
    r"""Eq. (6): :math:`L_{n,n+1} = \Delta t\,[\tfrac12 M(v,v) - \Pi(x_n)]`, v = (x_{n+1} - x_n)/dt."""
    v = _step_velocity(x_n, x_next, system, dt)
    return dt * lagrangian(x_n, v, system, pairs)[0]


def rayleigh_dissipation(position, velocity, system: System, pairs: Pairs, rho) -> jax.Array:
    """Sum of the model's Rayleigh functions R(x, v) at densities ``rho``."""
    if not system.model.dissipation:
        return jnp.zeros((), velocity.dtype)
    model = system.model
    return dissipation_of_geometry(pair_geometry(position, pairs, system.space, model.kernel, model.h), velocity,
                                   system, rho)


def dissipation_of_geometry(geom: PairGeometry, velocity, system: System, rho) -> jax.Array:
    """:func:`rayleigh_dissipation` at the configuration of a precomputed pair geometry."""
    if not system.model.dissipation:
        return jnp.zeros((), velocity.dtype)
    return sum(term(geom, velocity, rho, system.particles, system.model) for term in system.model.dissipation)
