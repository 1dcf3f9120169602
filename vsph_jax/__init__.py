"""vsph_jax: differentiable variational SPH with the Kulasegaram & Bonet fractional step.

Importing the package is cheap: submodules (which import jax and jax-md) load on use.
"""
__version__ = "0.1.0"
