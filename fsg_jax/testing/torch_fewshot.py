"""Small PyTorch re-implementations of ASGNet / PFENet / SCL-PFENet, for parity tests and benchmarks.

PFENet and SCL are eval forwards only. ASGNet also has a training mode (`ASGNetRef.train()`: training SGC
iterations, active dropout, auxiliary logits, optionally a frozen trunk), the PyTorch side of the fss stage
in `benchmarks/train_step.py`.

Written for fsg_jax from the published ASGNet / PFENet / SCL architectures (not copied
from upstream). The module names reproduce upstream's state_dict keys (layer0 Sequential, ModuleLists of
Sequentials), so that `convert_state_dict(flax_template, ref.state_dict())` exercises the real naming.
Loops over batch, shots and ROI pixels are kept deliberately naive (data-dependent sizes, Python branches)
so they check the static-shape JAX versions against the straightforward formulation.
"""

from __future__ import annotations

import contextlib

import torch
import torch.nn.functional as F
from torch import nn


def interp(x, size):
    return F.interpolate(x, size=size, mode="bilinear", align_corners=True)


def gap(feat, mask):
    """Masked average pooling, (B, C, h, w), (B, 1, h, w) -> (B, C, 1, 1)."""
    return (feat * mask).sum((2, 3), keepdim=True) / (mask.sum((2, 3), keepdim=True) + 0.0005)


# ----------------------------------------------------------------------------------------------- trunk
class Block(nn.Module):
    def __init__(self, cin, planes, stride, dilation, downsample):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, padding=dilation, dilation=dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.downsample = nn.Sequential(nn.Conv2d(cin, planes * 4, 1, stride, bias=False),
                                        nn.BatchNorm2d(planes * 4)) if downsample else None

    def forward(self, x):
        out = F.relu(self.bn1(self.conv1(x)))
        out = F.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return F.relu(out + (self.downsample(x) if self.downsample is not None else x))


def make_trunk(mod, layers, width, stem_width, with_layer4=True):
    sw = stem_width
    mod.layer0 = nn.Sequential(
        nn.Conv2d(3, sw, 3, 2, 1, bias=False), nn.BatchNorm2d(sw), nn.ReLU(),
        nn.Conv2d(sw, sw, 3, 1, 1, bias=False), nn.BatchNorm2d(sw), nn.ReLU(),
        nn.Conv2d(sw, 2 * sw, 3, 1, 1, bias=False), nn.BatchNorm2d(2 * sw), nn.ReLU(),
        nn.MaxPool2d(3, 2, 1))
    cin = 2 * sw
    for i, (stride, dil) in enumerate([(1, 1), (2, 1), (1, 2), (1, 4)]):
        planes = width * 2 ** i
        blocks = [Block(cin if j == 0 else planes * 4, planes, stride if j == 0 else 1, dil,
                        j == 0 and (stride != 1 or cin != planes * 4)) for j in range(layers[i])]
        setattr(mod, f"layer{i + 1}", nn.Sequential(*blocks))
        cin = planes * 4


def trunk_feats(mod, x, upto=3):
    f0 = mod.layer0(x)
    f1 = mod.layer1(f0)
    f2 = mod.layer2(f1)
    f3 = mod.layer3(f2)
    return f2, f3


# ------------------------------------------------------------------------------------------------- FEM
def seq_conv_relu(cin, cout):
    return nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False), nn.ReLU())


def seq_double(c):
    return nn.Sequential(nn.Conv2d(c, c, 3, padding=1, bias=False), nn.ReLU(),
                         nn.Conv2d(c, c, 3, padding=1, bias=False), nn.ReLU())


def seq_cls(c, classes):
    return nn.Sequential(nn.Conv2d(c, c, 3, padding=1, bias=False), nn.ReLU(), nn.Dropout2d(0.1),
                         nn.Conv2d(c, classes, 1))


def add_fem(mod, rd, classes, nbins, merges):
    """merges: {ModuleList name: input channels}."""
    for name, cin in merges.items():
        setattr(mod, name, nn.ModuleList([seq_conv_relu(cin, rd) for _ in range(nbins)]))
    mod.alpha_conv = nn.ModuleList([seq_conv_relu(2 * rd, rd) for _ in range(nbins - 1)])
    mod.beta_conv = nn.ModuleList([seq_double(rd) for _ in range(nbins)])
    mod.inner_cls = nn.ModuleList([seq_cls(rd, classes) for _ in range(nbins)])
    mod.res1 = seq_conv_relu(rd * nbins, rd)
    mod.res2 = seq_double(rd)
    mod.cls = seq_cls(rd, classes)


def fem_pyramid(mod, feat, vecs, maps, scales, merge, alpha_from=None):
    """The FEM's per-bin features, fine to coarse: (list at bin size b x b, the same list at feature size)."""
    h, w = feat.shape[2:]
    bins, pyr = [], []
    for idx, s in enumerate(scales):
        b = int(h * s) if s <= 1.0 else int(s)
        parts = [nn.AdaptiveAvgPool2d(b)(feat)] + [v.expand(-1, -1, b, b) for v in vecs]
        parts += [interp(m, (b, b)) for m in maps]
        m = getattr(mod, merge)[idx](torch.cat(parts, 1))
        if idx >= 1:
            prev = interp((alpha_from if alpha_from is not None else pyr)[idx - 1], (b, b))
            m = mod.alpha_conv[idx - 1](torch.cat([m, prev], 1)) + m
        m = mod.beta_conv[idx](m) + m
        bins.append(m)
        pyr.append(interp(m, (h, w)))
    return bins, pyr


def fem_classify(mod, pyr):
    """res1 over the concatenated per-scale features, res2 (residual), cls: logits at feature size."""
    x = mod.res1(torch.cat(pyr, 1))
    x = mod.res2(x) + x
    return mod.cls(x)


def run_fem(mod, feat, vecs, maps, scales, merge, alpha_from=None):
    """Returns (logits at feature size, list of per-scale features at feature size)."""
    _, pyr = fem_pyramid(mod, feat, vecs, maps, scales, merge, alpha_from)
    return fem_classify(mod, pyr), pyr


# ---------------------------------------------------------------------------------------------- ASGNet
def cluster(feat, mask, seeds, n_iter):
    """feat (C, h, w), mask (h, w), seeds (S, 2) long -> list of prototypes (C,)."""
    num_sp = max(int((seeds[:, 0] != 0).sum()), int((seeds[:, 1] != 0).sum()))
    if num_sp <= 1:
        return [gap(feat[None], mask[None, None])[0, :, 0, 0]]
    c, h, w = feat.shape
    rows = torch.arange(h, dtype=feat.dtype, device=feat.device)[:, None].expand(h, w)
    cols = torch.arange(w, dtype=feat.dtype, device=feat.device)[None, :].expand(h, w)
    full = torch.cat([feat, rows[None], cols[None]], 0)
    roi = full[:, mask == 1]  # (C + 2, N)
    seeds = seeds[:num_sp]
    centres = torch.cat([feat[:, seeds[:, 0], seeds[:, 1]], seeds.t().to(feat.dtype)], 0)  # (C + 2, S)
    for _ in range(n_iter):
        d = (roi[:, :, None] - centres[:, None, :]) ** 2
        dist = torch.sqrt(d[:-2].sum(0) + d[-2:].sum(0) / 100)
        q = torch.exp(-dist)
        q = q / q.sum(0, keepdim=True)
        centres = (roi[:, :, None] * q[None]).sum(1)
    return [centres[:-2, i] for i in range(num_sp)]


TRUNK = ("layer0", "layer1", "layer2", "layer3", "layer4")


class ASGNetRef(nn.Module):
    """ASGNet with upstream's state_dict names; `fsg_jax.models.asgnet.ASGNet` in PyTorch.

    Eval mode: `eval_iter` SGC iterations, no dropout, BatchNorm on running averages. Training mode, as the
    JAX module with `train=True`: `train_iter` SGC iterations, Dropout2d(`feat_dropout`) after down_conv
    (upstream 0.5; the JAX field `feat_dropout_rate`) and Dropout2d(0.1) in every classifier. In both
    modes the prototypes are constants (upstream clusters under no_grad, the JAX module stop_gradients the
    support features), and `forward(..., return_aux=True)` returns (logits, [per-bin auxiliary logits]),
    each `inner_cls[idx]` output upsampled to the input size as the aux loss uses it.

    `frozen_trunk=True` (the fss fine-tune; the JAX `frozen_trunk`): layer0-layer4 have requires_grad
    False, stay in eval mode (BatchNorm on running averages) under `.train()` and run under no_grad;
    `head_parameters()` are what the fine-tune trains.
    """

    def __init__(self, layers, width, stem_width, rd=256, classes=2, scales=(1.0, 0.5, 0.25, 0.125), eval_iter=5,
                 train_iter=10, feat_dropout=0.5, frozen_trunk=False):
        super().__init__()
        make_trunk(self, layers, width, stem_width)
        self.scales, self.eval_iter, self.train_iter, self.frozen_trunk = scales, eval_iter, train_iter, frozen_trunk
        self.down_conv = nn.Sequential(nn.Conv2d(width * 24, rd, 1, bias=False), nn.Dropout2d(feat_dropout))
        add_fem(self, rd, classes, len(scales), {"corr_conv": 2 * rd + 1})
        if frozen_trunk:
            for name in TRUNK:
                getattr(self, name).requires_grad_(False)
            self.train(self.training)  # modules start in training mode: put the trunk in eval mode now

    def train(self, mode: bool = True):
        super().train(mode)
        if self.frozen_trunk:
            for name in TRUNK:
                getattr(self, name).eval()
        return self

    def head_parameters(self) -> list:
        """down_conv and the FEM: every parameter outside the trunk (layer0-layer4), in registration order."""
        return [p for name, p in self.named_parameters() if name.split(".")[0] not in TRUNK]

    def feats(self, x):
        with torch.no_grad() if self.frozen_trunk else contextlib.nullcontext():
            f2, f3 = trunk_feats(self, x)
        return self.down_conv(torch.cat([f3, f2], 1))

    def encode_support(self, s_x, s_y, s_seed):
        """Per episode, the (C, P) prototypes of its K shots (P varies: upstream's data-dependent shapes).

        Under no_grad: no gradient reaches the prototypes (upstream's no_grad clustering)."""
        n_iter = self.train_iter if self.training else self.eval_iter
        with torch.no_grad():
            shots = []
            for k in range(s_x.shape[1]):
                fs = self.feats(s_x[:, k])
                shots.append((fs, interp((s_y[:, k] == 1).to(fs.dtype)[:, None], fs.shape[2:])))
            out = []
            for b in range(s_x.shape[0]):
                protos = []
                for k, (fs, m) in enumerate(shots):
                    protos += cluster(fs[b], m[b, 0], s_seed[b, k], n_iter)
                out.append(torch.stack(protos, 1))
        return out

    def forward(self, x, s_x, s_y, s_seed, return_aux=False):
        return self.decode(x, self.encode_support(s_x, s_y, s_seed), return_aux)

    def decode(self, x, prototypes, return_aux=False):
        fq = self.feats(x)
        guides, probs = [], []
        for b in range(x.shape[0]):
            p = prototypes[b]  # (C, P)
            cos = F.cosine_similarity(p[:, :, None, None], fq[b][:, None], dim=0, eps=1e-7)  # (P, h, w)
            probs.append(cos.sum(0, keepdim=True))
            guides.append(torch.cat([fq[b], p[:, cos.max(0)[1]]], 0))
        bins, pyr = fem_pyramid(self, torch.stack(guides), [], [torch.stack(probs)], self.scales, "corr_conv")
        logits = interp(fem_classify(self, pyr), x.shape[2:])
        if not return_aux:
            return logits
        return logits, [interp(self.inner_cls[idx](m), x.shape[2:]) for idx, m in enumerate(bins)]


# ---------------------------------------------------------------------------------------------- PFENet
def prior(q4, s4, mask):
    """Max cosine over support pixels, min-max normalised: (B, C, h, w) x2, (B, 1, h, w) -> (B, 1, h, w)."""
    s4 = s4 * mask
    b, c, h, w = q4.shape
    q = q4.reshape(b, c, -1)
    s = s4.reshape(b, c, -1).permute(0, 2, 1)
    sim = torch.bmm(s, q) / (torch.bmm(s.norm(dim=2, keepdim=True), q.norm(dim=1, keepdim=True)) + 1e-7)
    sim = sim.max(1)[0]
    lo, hi = sim.min(1, keepdim=True)[0], sim.max(1, keepdim=True)[0]
    return ((sim - lo) / (hi - lo + 1e-7)).reshape(b, 1, h, w)


class PFENetRef(nn.Module):
    merges_extra = 1

    def __init__(self, layers, width, stem_width, rd=256, classes=2, scales=(1.0, 0.5, 0.25, 0.125)):
        super().__init__()
        make_trunk(self, layers, width, stem_width)
        self.scales = scales
        self.down_query = nn.Sequential(nn.Conv2d(width * 24, rd, 1, bias=False), nn.ReLU(), nn.Dropout2d(0.5))
        self.down_supp = nn.Sequential(nn.Conv2d(width * 24, rd, 1, bias=False), nn.ReLU(), nn.Dropout2d(0.5))
        self.add_heads(rd, classes)

    def add_heads(self, rd, classes):
        add_fem(self, rd, classes, len(self.scales), {"init_merge": 2 * rd + 1})

    def query(self, x):
        f2, f3 = trunk_feats(self, x)
        return self.down_query(torch.cat([f3, f2], 1)), self.layer4(f3)

    def support(self, sx, sy, h, w):
        f2, f3 = trunk_feats(self, sx)
        m = interp((sy == 1).float()[:, None], (h, w))
        return self.down_supp(torch.cat([f3, f2], 1)), self.layer4(f3 * m), m

    def forward(self, x, s_x, s_y):
        fq, q4 = self.query(x)
        h, w = fq.shape[2:]
        protos, priors = [], []
        for k in range(s_x.shape[1]):
            fs, s4, m = self.support(s_x[:, k], s_y[:, k], h, w)
            protos.append(gap(fs, m))
            priors.append(prior(q4, s4, m))
        proto = sum(protos) / len(protos)
        pr = torch.cat(priors, 1).mean(1, keepdim=True)
        logits, _ = run_fem(self, fq, [proto], [pr], self.scales, "init_merge")
        return interp(logits, x.shape[2:])


class SCLRef(PFENetRef):
    def add_heads(self, rd, classes):
        add_fem(self, rd, classes, len(self.scales), {"supp_init_merge": 3 * rd, "init_merge": 3 * rd + 1})

    @staticmethod
    def split_gap(fs, m, pred):
        covered = ((pred == 1) & (m == 1)).float()
        missed = ((pred == 0) & (m == 1)).float()
        return gap(fs, covered), gap(fs, missed)

    def forward(self, x, s_x, s_y):
        fq, q4 = self.query(x)
        h, w = fq.shape[2:]
        size = x.shape[2:]
        shots = []
        for k in range(s_x.shape[1]):
            fs, s4, m = self.support(s_x[:, k], s_y[:, k], h, w)
            v = gap(fs, m)
            out1, pyr1 = run_fem(self, fs, [v, v], [], self.scales, "supp_init_merge")
            pred = out1.argmax(1, keepdim=True)
            shots.append((fs, m, self.split_gap(fs, m, pred), pyr1, prior(q4, s4, m)))
        outs = []
        for (fs, m, (v1, v2), pyr1, pr) in shots:
            logits, _ = run_fem(self, fq, [v1, v2], [pr], self.scales, "init_merge")
            outs.append(interp(logits, size))
        if len(shots) == 1:
            return outs[0]
        # Cross-guided fusion: weight of shot i = mean over shots j of the 2-class IoU of the support
        # prediction of j made with i's vectors (labels 255 ignored); output = sum_i w_i * O_i / K.
        total = 0
        for i, (_, _, (v1, v2), _, _) in enumerate(shots):
            ious = []
            for j, (fsj, _, _, pyr1j, _) in enumerate(shots):
                o, _ = run_fem(self, fsj, [v1, v2], [], self.scales, "supp_init_merge", alpha_from=pyr1j)
                pred = interp(o, size).argmax(1)
                ious.append(two_class_iou(pred, s_y[:, j]))
            total = total + torch.stack(ious).mean(0)[:, None, None, None] * outs[i]
        return total / len(shots)


def two_class_iou(pred, label):
    """Per-sample mean over {bg, fg} of intersection / union, label 255 ignored. (B,) float."""
    out = []
    for p, t in zip(pred, label):
        keep = t != 255
        p, t = p[keep], t[keep].long()
        ious = []
        for c in (0, 1):
            inter = ((p == c) & (t == c)).sum().float()
            union = ((p == c) | (t == c)).sum().float()
            if union > 0:
                ious.append(inter / union)
        out.append(torch.stack(ious).mean() if ious else torch.tensor(0.0))
    return torch.stack(out)


PSPNET_STEM = {"layer0.0": "conv1", "layer0.1": "bn1", "layer0.3": "conv2", "layer0.4": "bn2",
               "layer0.6": "conv3", "layer0.7": "bn3"}


def pspnet_state_dict(model: nn.Module, fc_classes: int = 10) -> dict:
    """A `resnet50_v2.pth`-style state_dict of a reference model's trunk: stem keys conv1/bn1/..., layer1..4,
    plus PSPNet's ImageNet classifier `fc.*` (the released file has it)."""
    out = {}
    for key, v in model.state_dict().items():
        if not key.startswith("layer"):
            continue
        head = key.rsplit(".", 1)[0]
        out[key.replace(head, PSPNET_STEM[head], 1) if head in PSPNET_STEM else key] = v
    width = out["layer4.0.conv3.weight"].shape[0]
    out["fc.weight"], out["fc.bias"] = torch.zeros(fc_classes, width), torch.zeros(fc_classes)
    return out
