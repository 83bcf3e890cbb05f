"""Parity of fsg_jax's few-shot modules against the *real* upstream PyTorch code, run locally on CPU.

The upstream repositories are not part of fsg_jax (never commit them). Check them out yourself, e.g.
    git clone https://github.com/Reagan1311/ASGNet        $UP/Reagan1311+ASGNet
    git clone https://github.com/dvlab-research/PFENet    $UP/dvlab-research+PFENet
    git clone https://github.com/zbf1991/SCL              $UP/zbf1991+SCL
then, from the fsg_jax checkout (one model per process: the three repos all name their package `model`):
    UPSTREAM_ROOT=$UP python tools/upstream_fewshot_parity.py asgnet|pfenet|scl1|scl5
Full-size upstream models (ResNet-50, 256-d heads) with random weights and random BatchNorm statistics,
eval mode, 57 x 57 inputs; the state_dict is loaded with `convert_state_dict(..., strict=True)`.
Patches applied to upstream at run time: `.cuda()` is a no-op, `resnet50(pretrained=False)`, and SCL's
IoU helper gets float tensors (torch.histc has no CPU kernel for integers).
"""
import os
import sys, types, time
import numpy as np, torch
torch.Tensor.cuda = lambda self, *a, **k: self  # upstream hard-codes .cuda() (default args, sp_center_iter)
which = sys.argv[1]
root = os.environ.get('UPSTREAM_ROOT', '/tmp/up')
repo = os.path.join(root, {'asgnet': 'Reagan1311+ASGNet', 'pfenet': 'dvlab-research+PFENet',
                           'scl1': 'zbf1991+SCL/SCL_PFENet', 'scl5': 'zbf1991+SCL/SCL_PFENet'}[which])
sys.path.insert(0, repo)
import model.resnet as models
_orig = models.resnet50
models.resnet50 = lambda pretrained=True, **kw: _orig(pretrained=False, **kw)
sys.path.insert(1, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import jax
from fsg_jax.models.asgnet import ASGNet
from fsg_jax.models.pfenet import PFENet
from fsg_jax.models.scl import SCLPFENet
from fsg_jax.models.torch_import import convert_state_dict
from fsg_jax.data.seeds import place_seed_points_batch
torch.manual_seed(0)
rng = np.random.default_rng(0)
H = 57
B, K = {'asgnet': (2, 3), 'pfenet': (2, 3), 'scl1': (2, 1), 'scl5': (1, 5)}[which]
scales = [8, 4, 3, 2] if which == 'scl1' else [1.0, 0.5, 0.25, 0.125]
q = rng.normal(size=(B, H, H, 3)).astype(np.float32)
s = rng.normal(size=(B, K, H, H, 3)).astype(np.float32)
sm = np.zeros((B, K, H, H), np.float32)
boxes = [(5, 50, 8, 52), (20, 30, 20, 30), (3, 40, 10, 57), (10, 45, 0, 30), (0, 57, 20, 40)]
for b in range(B):
    for k in range(K):
        r0, r1, c0, c1 = boxes[(k + b) % 5]
        sm[b, k, r0:r1, c0:c1] = 1
sm[0, 0, 10:15, 10:15] = 255
if B > 1: sm[1, 0] = rng.random((H, H)) < 0.5
seeds = place_seed_points_batch(sm, 8, avg_sp_area=8)
if which == 'asgnet':
    from model.asgnet import Model
    args = types.SimpleNamespace(layers=50, classes=2, sync_bn=False, zoom_factor=8, shot=K, train_iter=10,
                                 eval_iter=5, pyramid=True, ppm_scales=scales)
    ref = Model(args); ours = ASGNet(ppm_scales=tuple(scales))
elif which == 'pfenet':
    from model.PFENet import PFENet as Ref
    ref = Ref(shot=K, ppm_scales=scales, pretrained=False); ours = PFENet(ppm_scales=tuple(scales))
else:
    import util.util as uu
    _iou = uu.intersectionAndUnionGPU  # torch.histc has no CPU kernel for integer tensors
    uu.intersectionAndUnionGPU = lambda o, t, K, ignore_index=255: _iou(o.float(), t.float(), K, ignore_index)
    mod = __import__('model.PFENet_SCL_1shot' if which == 'scl1' else 'model.PFENet_SCL_5shot', fromlist=['PFENet'])
    ref = mod.PFENet(shot=K, ppm_scales=scales, pretrained=False); ours = SCLPFENet(ppm_scales=tuple(scales))
for m in ref.modules():
    if isinstance(m, torch.nn.BatchNorm2d):
        m.running_mean.normal_(0, 0.2); m.running_var.uniform_(0.5, 2.0)
        m.weight.data.uniform_(0.5, 1.5); m.bias.data.normal_(0, 0.2)
ref.eval()
tq = torch.from_numpy(q).permute(0, 3, 1, 2); ts = torch.from_numpy(s).permute(0, 1, 4, 2, 3); tm = torch.from_numpy(sm)
targs = (tq, ts, tm, torch.from_numpy(seeds).long()) if which == 'asgnet' else (tq, ts, tm)
with torch.no_grad():
    t32 = ref(*targs).permute(0, 2, 3, 1).numpy()
    t64 = ref.double()(*[a.double() if a.is_floating_point() else a for a in targs]).permute(0, 2, 3, 1).numpy()
ref.float()
jargs = (q, s, sm, seeds) if which == 'asgnet' else (q, s, sm)
tmpl = jax.eval_shape(ours.init, jax.random.PRNGKey(0), *jargs)
tmpl = jax.tree_util.tree_map(lambda x: np.zeros(x.shape, x.dtype), tmpl)
sd = ref.state_dict()
v = convert_state_dict(tmpl, sd, strict=True, what=which)
t = time.time()
got = np.asarray(jax.jit(ours.apply)(v, *jargs))
rel = lambda a, b: float(np.linalg.norm(a - b) / np.linalg.norm(b))
print(f"{which} B={B} K={K} upstream keys {len(sd)} loaded strictly; compile+run {time.time()-t:.1f}s; "
      f"rel L2 ours-f32 vs upstream-f32 {rel(got, t32):.2e}, vs upstream-f64 {rel(got, t64):.2e}, "
      f"upstream f32 vs f64 {rel(t32, t64):.2e}; argmax agreement {(got.argmax(-1)==t64.argmax(-1)).mean():.4f}")
