"""GG-CNN baseline (Table II "GGCNN + FSS"): class-agnostic depth -> pos / cos 2θ / sin 2θ / width maps.

The `ggcnn` stage (`fsg_jax.train.stages`): the same frames as the Backbone stage (every train frame, no
supports), MSE per map, Adam.
The few-shot mask is applied at evaluation (`fsg_jax.eval.evaluate`, kind 'ggcnn_fss').

    fsg-jax train --config experiments/ggcnn.py --workdir runs/ggcnn --config.data.path=/data/graspnet_offline
    fsg-jax train --config experiments/ggcnn.py:quick --workdir runs/ggcnn_quick
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from _common import stage_config  # noqa: E402


def get_config(arg=None):
    config, variant, _ = stage_config(arg, "ggcnn", __file__)  # class-agnostic data + Adam as the grasp stages
    config.model.ggcnn = {}  # upstream GG-CNN (62k parameters) at both sizes
    config.optimizer.lr = 3e-3 if variant == "quick" else 1e-3  # paper setting: GG-CNN's Adam default
    return config
