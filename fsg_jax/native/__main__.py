"""`python -m fsg_jax.native`: build the native kernels if needed and say where they are (or why not)."""

from fsg_jax import native

print(("native kernels: " if native.available() else "native kernels unavailable: ") + native.status())
