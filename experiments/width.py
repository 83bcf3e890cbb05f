"""Width module (stage 3): weighted CE on the 15 width bins of grasp pixels; backbone frozen.

Launch (paper setting, GraspNet offline dataset at data.path)::

    fsg-jax train --config experiments/width.py --workdir runs/width --config.data.path=/data/graspnet_offline

Quick (synthetic dataset, CPU, minutes)::

    fsg-jax train --config experiments/width.py:quick --workdir runs/width_quick
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from _common import stage_config  # noqa: E402


def get_config(arg=None):
    return stage_config(arg, "width", __file__, init={"backbone": "backbone"})[0]
