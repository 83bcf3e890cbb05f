"""Quality module (stage 4): smooth L1 vs the blurred 1/0.25/0 target; backbone and FSS (fold 3) frozen.

Trains on the classes the fold-3 FSS fine-tune never saw (everything but folds 0-2).

Launch (paper setting, GraspNet offline dataset at data.path)::

    fsg-jax train --config experiments/quality.py --workdir runs/quality --config.data.path=/data/graspnet_offline

Quick (synthetic dataset, CPU, minutes)::

    fsg-jax train --config experiments/quality.py:quick --workdir runs/quality_quick
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from _common import stage_config  # noqa: E402


def get_config(arg=None):
    config, variant, _ = stage_config(arg, "quality", __file__, init={"backbone": "backbone", "fss": "fss_fold3"})
    if variant == "quick":
        config.train.num_steps = 1000  # 150 steps left the quality map's maximum on border artefacts (demo)
    return config
