"""Test set-up: float64 everywhere accuracy is asserted, and two CPU devices so the sharded agent axis runs."""

import os

os.environ.setdefault("MFCX_COMPILATION_CACHE", "off")

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_num_cpu_devices", 2)
