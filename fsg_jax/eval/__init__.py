"""Evaluation: the paper's grasp accuracies, few-shot segmentation IoU, and the tables.

Layout: `metrics` (rect outcomes, accuracy cells, IoU; numpy), `evaluate` (the episode protocol: views,
grasp decoding, scoring, the resumable loop), `runners` (the model kinds' jitted runners and the oracle),
`checkpoints` (modules from work dirs, export), `tables` / `run_tables` (Table II and the few-shot table,
`fsg-jax tables`), `pictures`. Importing this package does not import JAX (the runners import it when built).
"""
