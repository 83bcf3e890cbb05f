"""Simulated robot trials (paper §VI-C in pybullet): execute planar grasps with a parallel-jaw gripper.

Layout: `geometry` (pixel grasp <-> 3-D grasp pose, the overhead camera), `gripper` (the GraspNet-sized
parallel-jaw gripper, the physics config and one grasp attempt with its outcome), `policies` (model,
oracle and random-object policies), `protocol` (the 10 x 10 protocol), `report` (accuracies, tables, files),
`trials` (`fsg-jax sim-trials`).
Importing this package imports neither JAX nor pybullet.
"""
