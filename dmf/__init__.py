"""dmf: Deep Medial Fields and Backface Distance Fields in JAX."""
__version__ = "0.1.0"
