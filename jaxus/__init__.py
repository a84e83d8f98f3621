"""jaxus: Bayesian optimisation of robotic-ultrasound probe poses with a Deep Kernel, in JAX."""

__version__ = "0.1.0"
