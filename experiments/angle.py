"""Angle module (stage 3): weighted CE on the 18 angle bins of grasp pixels; backbone frozen.

Launch (paper setting, GraspNet offline dataset at data.path)::

    fsg-jax train --config experiments/angle.py --workdir runs/angle --config.data.path=/data/graspnet_offline

Quick (synthetic dataset, CPU, minutes)::

    fsg-jax train --config experiments/angle.py:quick --workdir runs/angle_quick
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from _common import stage_config  # noqa: E402


def get_config(arg=None):
    return stage_config(arg, "angle", __file__, init={"backbone": "backbone"})[0]
