"""fsg_jax: a JAX/Flax reimplementation of FSG-Net (few-shot semantic grasping, ICRA 2023).

Layers (each only looks down):
  fsg_jax.data    GraspNet-format I/O, 6-DoF -> planar conversion, heatmaps, offline dataset
  fsg_jax.models  Flax Linen modules
  training / evaluation / inference compose both.

Importing the package sets glibc's malloc to keep freed memory (`fsg_jax.malloc_tuning`: XLA:CPU's large
buffers then skip page faults; up to 2x faster convolutions on a small VM). ``FSG_JAX_MALLOC_TUNING=0``
turns it off.
"""

from fsg_jax import malloc_tuning as _malloc_tuning

if _malloc_tuning.enabled_by_env():
    _malloc_tuning.apply()

__version__ = "0.1.0"
