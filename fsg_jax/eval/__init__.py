"""Evaluation (host side, numpy): the paper's grasp accuracies, few-shot segmentation IoU, and the tables.

Nothing here imports JAX: predictions arrive as plain numbers / arrays from the predictor.
"""
