"""Staged FSG-Net training (the paper's five stages): losses, stages, trainable/frozen partition, orbax checkpoints, trainer.

Layout: `losses` (pure JAX losses), `stages` (which sub-trees each stage trains / freezes, forward + loss),
`partition` (freezing by structure), `checkpoint` (orbax items and work-dir layout), `trainer` (the jitted
steps and the loop), `config` (shared config defaults, `file.py:arg` loading, overrides), `cli` / `plot`
(the `fsg-jax train` / `fsg-jax plot` commands). Importing this package does not import JAX.
"""
