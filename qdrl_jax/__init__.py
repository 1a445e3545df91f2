"""qdrl-jax: end-to-end compiled quantum and classical SAC on MJX Walker2d and Humanoid."""

__version__ = "0.1.0"
