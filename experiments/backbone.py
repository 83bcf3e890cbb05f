"""Backbone (stage 2): depth -> 'any grasp patch' logits, CE. Trains `backbone` only.

Launch (paper setting, GraspNet offline dataset at data.path)::

    fsg-jax train --config experiments/backbone.py --workdir runs/backbone --config.data.path=/data/graspnet_offline

Quick (synthetic dataset, CPU, minutes)::

    fsg-jax train --config experiments/backbone.py:quick --workdir runs/backbone_quick
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from _common import stage_config  # noqa: E402


def get_config(arg=None):
    return stage_config(arg, "backbone", __file__)[0]
