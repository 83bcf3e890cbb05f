"""Table II and the few-shot table: which work dirs make each row (`fsg-jax tables`).

    fsg-jax tables --config experiments/table2.py --out results/table2 --config.data_path=/data/graspnet_offline
    fsg-jax tables --config experiments/table2.py:quick --out runs/tables_quick
    fsg-jax tables --config experiments/table2.py:quick,runs=demo_out/runs --out demo_out/tables \\
        --config.data_path=demo_out/dataset

Rows (kind -> `fsg_jax.eval.runners.make_runner`): modules are taken from the listed work dirs in order,
later ones overriding earlier ones. FSG-Net = the Quality stage's work dir (it holds the frozen FSS and
Backbone it was trained with, plus Quality) + the Angle and Width stages. The baselines use the same FSS
(from the Quality stage's fss work dir) so that only the grasp part differs.

`runs=DIR` puts every work dir under DIR (default 'runs'); the quick variant's work dirs end in `_quick`,
as `make quick-train` writes them.
"""

import os

import ml_collections

from fsg_jax.train.config import parse_arg


def get_config(arg=None):
    arg = parse_arg(arg, quick=False, runs="runs")
    sfx = "_quick" if arg.quick else ""

    def w(name):  # a stage's work dir
        return os.path.join(arg.runs, name + sfx)

    c = ml_collections.ConfigDict()
    c.data_path = "graspnet_offline"
    c.splits = ["test_similar", "test_novel"]
    # fss_shots: the few-shot table's protocol for every module (SCL trains 1-shot, is tested 5-shot)
    c.eval = dict(episodes=1000, fss_episodes=1000, fss_shots=5, seed=1234, batch_size=4, image_size=None,
                  crop_size=None, min_support_frames=None)
    # episodes whose target has no GT rect in the view: 'fail' (count as misses of A_Sem / A_Loc / A_SemGR, as
    # before) or 'exclude' (leave those denominators); every row reports how many there were
    c.eval.unscorable = "fail"
    c.rows = dict(
        ggcnn_fss=dict(kind="ggcnn_fss", workdirs=[w("fss_fold3"), w("ggcnn")]),
        grconvnet_fss=dict(kind="grconvnet_fss", workdirs=[w("fss_fold3"), w("grconvnet")]),
        backbone_fss=dict(kind="backbone_fss", workdirs=[w("quality"), w("angle"), w("width")]),
        fsgnet=dict(kind="fsgnet", workdirs=[w("quality"), w("angle"), w("width")]),
    )
    # FSS table: module -> {fold: work dir of that fold's fss stage}; evaluated on test_seen, fold's classes.
    # Configs: experiments/fss_asgnet.py, fss_pfenet.py, fss_scl.py with ':[quick,]fold=N'.
    c.fss = dict(asgnet={str(f): w(f"fss_fold{f}") for f in range(4)},
                 pfenet={str(f): w(f"fss_pfenet_fold{f}") for f in range(4)},
                 scl_pfenet={str(f): w(f"fss_scl_fold{f}") for f in range(4)})
    c.fss_split = "test_seen"
    c.pictures = 6
    c.oracle = True  # also score the GT maps through the same path (meta: oracle_* upper bounds)

    if arg.quick:  # the quick stages' work dirs and dataset, fewer episodes
        c.data_path = "synthetic_out"
        c.eval.episodes, c.eval.fss_episodes = 96, 48
    return c
