"""fsg_jax: a JAX/Flax reimplementation of FSG-Net (few-shot semantic grasping, ICRA 2023).

Layers (each only looks down):
  fsg_jax.data    GraspNet-format I/O, 6-DoF -> planar conversion, heatmaps, offline dataset
  fsg_jax.models  Flax Linen modules
  training / evaluation / inference compose both.
"""

__version__ = "0.1.0"
