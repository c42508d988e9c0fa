"""Tests run in float64 (the library itself runs in float32 or float64)."""
import jax

jax.config.update("jax_enable_x64", True)
