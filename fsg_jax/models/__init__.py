"""Flax Linen modules of FSG-Net, its few-shot modules and the planar-grasp baselines (NHWC)."""
