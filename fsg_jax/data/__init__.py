"""Host-side (numpy) data layer: GraspNet-format reading, grasp conversion, heatmaps, datasets.

Nothing here imports JAX or the models.
"""
