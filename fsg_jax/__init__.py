"""fsg_jax: a JAX/Flax reimplementation of FSG-Net (few-shot semantic grasping, ICRA 2023).

Layers (each only looks down):
  fsg_jax.data    GraspNet-format I/O, 6-DoF -> planar conversion, heatmaps, offline dataset
  fsg_jax.models  Flax Linen modules
  training / evaluation / inference compose both.

Importing the package (or any submodule) changes nothing process-wide: no allocator settings, no
environment variables, no compilation. glibc's malloc settings that make XLA:CPU's large buffers cheap are
opt-in (`fsg_jax.malloc_tuning.apply_if_enabled()`; the ``fsg-jax`` command line and the benchmarks call it).
"""

__version__ = "0.1.0"
