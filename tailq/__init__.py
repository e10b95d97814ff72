"""tailq: learn the tail quantiles of driver behaviour from highD-format trajectories."""

__all__ = ["__version__"]

__version__ = "0.1.0"
