"""GR-ConvNet baseline (Table II "GR-ConvNet + FSS"): class-agnostic RGB-D -> pos / cos 2θ / sin 2θ / width.

The `grconvnet` stage (`fsg_jax.train.stages`): the same data as the Backbone stage, smooth L1 per map
(upstream GR-ConvNet), Adam. The few-shot mask is applied at evaluation (`fsg_jax.eval.evaluate`, kind
'grconvnet_fss').

    fsg-jax train --config experiments/grconvnet.py --workdir runs/grconvnet --config.data.path=/data/graspnet_offline
    fsg-jax train --config experiments/grconvnet.py:quick --workdir runs/grconvnet_quick
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from _common import stage_config  # noqa: E402


def get_config(arg=None):
    config, variant, _ = stage_config(arg, "grconvnet", __file__)
    config.model.grconvnet = {"filters": 8} if variant == "quick" else {}  # upstream channel_size 32
    config.optimizer.lr = 3e-3 if variant == "quick" else 1e-3
    return config
