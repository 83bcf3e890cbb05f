"""Optional joint fine-tune (upstream's E2E loss, not in its train.py): backbone, angle, width and quality
trained together from their stage checkpoints (sum of their losses), the few-shot module frozen.

Launch (paper setting)::

    fsg-jax train --config experiments/joint.py --workdir runs/joint --config.data.path=/data/graspnet_offline

Quick (synthetic dataset, CPU)::

    fsg-jax train --config experiments/joint.py:quick --workdir runs/joint_quick
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from _common import stage_config  # noqa: E402


def get_config(arg=None):
    config, _, _ = stage_config(arg, "joint", __file__, init={"fss": "fss_fold3", "backbone": "backbone",
                                                              "angle": "angle", "width": "width",
                                                              "quality": "quality"})
    config.data.fold = 3
    config.optimizer.lr = config.optimizer.lr / 10  # a fine-tune of trained modules
    return config
