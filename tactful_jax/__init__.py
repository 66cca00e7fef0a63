"""tactful_jax: vision-free tactile exploration (TACTFUL) as a massively parallel JAX/MJX stack."""

__version__ = "0.1.0"
