"""PyTorch re-implementations of the upstream modules, written from their published architectures
(FSG-Net, GG-CNN / GG-CNN2, GR-ConvNet), not copied.

They are the "upstream-equivalent PyTorch forward pass" of the parity tests and the PyTorch side of
`benchmarks/inference.py`. Module attribute names reproduce upstream's state_dict keys, so a state_dict of
one of these is a stand-in for a released checkpoint. NCHW, as PyTorch. Imports torch at import time.

Deliberate generalisation: upstream hard-codes the output size 721; here outputs are resized to the input
size (equal at 721) and the internal size is an argument.
"""

from __future__ import annotations

import sys
import types
import warnings

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


def _interp(x, size, align_corners=False):
    return F.interpolate(x, size=size, mode="bilinear", align_corners=align_corners)


class DoubleConv(nn.Module):
    def __init__(self, cin, cout, mid=None):
        super().__init__()
        mid = mid or cout
        self.double_conv = nn.Sequential(
            nn.Conv2d(cin, mid, 3, padding=1, bias=False), nn.BatchNorm2d(mid), nn.ReLU(),
            nn.Conv2d(mid, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU())

    def forward(self, x):
        return self.double_conv(x)


class Down(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.maxpool_conv = nn.Sequential(nn.MaxPool2d(2), DoubleConv(cin, cout))

    def forward(self, x):
        return self.maxpool_conv(x)


class Up(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.up = nn.Upsample(scale_factor=2, mode="bilinear", align_corners=True)
        self.conv = DoubleConv(cin, cout, cin // 2)

    def forward(self, deep, skip):
        deep = self.up(deep)
        dy, dx = skip.shape[2] - deep.shape[2], skip.shape[3] - deep.shape[3]
        deep = F.pad(deep, [dx // 2, dx - dx // 2, dy // 2, dy - dy // 2])
        return self.conv(torch.cat([skip, deep], dim=1))


class OutConv(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 1)

    def forward(self, x):
        return self.conv(x)


class UNet5(nn.Module):
    """filters = upstream filters_size [in, f1..f5, n]."""

    def __init__(self, filters):
        super().__init__()
        cin, f1, f2, f3, f4, f5, n = filters
        self.inc = DoubleConv(cin, f1)
        self.down1, self.down2, self.down3 = Down(f1, f2), Down(f2, f3), Down(f3, f4)
        self.down4 = Down(f4, f5 // 2)
        self.up1, self.up2 = Up(f5, f4 // 2), Up(f4, f3 // 2)
        self.up3, self.up4 = Up(f3, f2 // 2), Up(f2, f1)
        self.outc = OutConv(f1, n)

    def unet(self, x):
        x1 = self.inc(x)
        x2 = self.down1(x1)
        x3 = self.down2(x2)
        x4 = self.down3(x3)
        x5 = self.down4(x4)
        y = self.up1(x5, x4)
        y = self.up2(y, x3)
        y = self.up3(y, x2)
        return self.outc(self.up4(y, x1))


class TorchBackbone(UNet5):
    def __init__(self, filters=(1, 8, 16, 32, 64, 128, 2), internal_size=512):
        super().__init__(filters)
        self.internal_size = internal_size

    def forward(self, depth):  # depth (B, C, H, W); channel 0 is used, as upstream
        size = depth.shape[2:]
        x = _interp(depth[:, 0:1], (self.internal_size, self.internal_size))
        return _interp(self.unet(x), size)


class TorchDepthLogitsHead(UNet5):
    """ANGLE_HEAD / WIDTH_HEAD: UNet on the 3-channel input at its own size, logits resized to it."""

    def forward(self, x):
        return _interp(self.unet(x), x.shape[2:])


class TorchQuality(nn.Module):
    def __init__(self, filters=(4, 8, 10, 12), n=1, internal_size=512):
        super().__init__()
        cin, f1, f2, f3 = filters
        self.inc = DoubleConv(cin, f1)
        self.down3 = Down(f1, f2)
        self.down4 = Down(f2, f3 // 2)
        self.up3 = Up(f2 + f3 // 2, f2 // 2)
        self.up4 = Up(f1 + f2 // 2, f1)
        self.outc = OutConv(f1, n)
        self.internal_size = internal_size

    def forward(self, features, fs_out):
        s = (self.internal_size, self.internal_size)
        x = torch.cat([_interp(features[:, 1:2], s), _interp(features[:, 0:1], s),
                       _interp(fs_out[:, 1:2], s), _interp(fs_out[:, 0:1], s)], 1)
        x1 = self.inc(x)
        x3 = self.down3(x1)
        x4 = self.down4(x3)
        y = self.up4(self.up3(x4, x3), x1)
        return _interp(self.outc(y), features.shape[2:])


class TorchGGCNN(nn.Module):
    def __init__(self, cin=1):
        super().__init__()
        f = [32, 16, 8, 8, 16, 32]
        self.conv1 = nn.Conv2d(cin, f[0], 9, stride=3, padding=3)
        self.conv2 = nn.Conv2d(f[0], f[1], 5, stride=2, padding=2)
        self.conv3 = nn.Conv2d(f[1], f[2], 3, stride=2, padding=1)
        self.convt1 = nn.ConvTranspose2d(f[2], f[3], 3, stride=2, padding=1, output_padding=1)
        self.convt2 = nn.ConvTranspose2d(f[3], f[4], 5, stride=2, padding=2, output_padding=1)
        self.convt3 = nn.ConvTranspose2d(f[4], f[5], 9, stride=3, padding=3, output_padding=1)
        for h in ("pos", "cos", "sin", "width"):
            setattr(self, f"{h}_output", nn.Conv2d(f[5], 1, 2))

    def forward(self, x):
        for m in (self.conv1, self.conv2, self.conv3, self.convt1, self.convt2, self.convt3):
            x = F.relu(m(x))
        return tuple(getattr(self, f"{h}_output")(x) for h in ("pos", "cos", "sin", "width"))


class TorchGGCNN2(nn.Module):
    """decoder 'upsample' (dougsm/ggcnn HEAD) or 'transpose' (the 2019 version)."""

    def __init__(self, cin=1, decoder="upsample"):
        super().__init__()
        a, b, c, d = 16, 16, 32, 16
        if decoder == "upsample":
            dec = [nn.UpsamplingBilinear2d(scale_factor=2), nn.Conv2d(c, d, 3, padding=1), nn.ReLU(),
                   nn.UpsamplingBilinear2d(scale_factor=2), nn.Conv2d(d, d, 3, padding=1), nn.ReLU()]
        else:
            dec = [nn.ConvTranspose2d(c, d, 3, stride=2, padding=1, output_padding=1), nn.ReLU(),
                   nn.ConvTranspose2d(d, d, 3, stride=2, padding=1, output_padding=1), nn.ReLU()]
        self.features = nn.Sequential(
            nn.Conv2d(cin, a, 11, padding=5), nn.ReLU(), nn.Conv2d(a, a, 5, padding=2), nn.ReLU(), nn.MaxPool2d(2),
            nn.Conv2d(a, b, 5, padding=2), nn.ReLU(), nn.Conv2d(b, b, 5, padding=2), nn.ReLU(), nn.MaxPool2d(2),
            nn.Conv2d(b, c, 5, dilation=2, padding=4), nn.ReLU(), nn.Conv2d(c, c, 5, dilation=4, padding=8), nn.ReLU(),
            *dec)
        for h in ("pos", "cos", "sin", "width"):
            setattr(self, f"{h}_output", nn.Conv2d(d, 1, 1))

    def forward(self, x):
        x = self.features(x)
        return tuple(getattr(self, f"{h}_output")(x) for h in ("pos", "cos", "sin", "width"))


class _Res(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.conv1, self.bn1 = nn.Conv2d(c, c, 3, padding=1), nn.BatchNorm2d(c)
        self.conv2, self.bn2 = nn.Conv2d(c, c, 3, padding=1), nn.BatchNorm2d(c)

    def forward(self, x):
        return self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x))))) + x


class TorchGRConvNet(nn.Module):
    """grconvnet3 `GenerativeResnet`; `dropout` / `prob` as upstream (a Dropout per head, used if `dropout`)."""

    def __init__(self, cin=4, c=32, out=1, dropout=False, prob=0.0):
        super().__init__()
        self.conv1, self.bn1 = nn.Conv2d(cin, c, 9, padding=4), nn.BatchNorm2d(c)
        self.conv2, self.bn2 = nn.Conv2d(c, 2 * c, 4, stride=2, padding=1), nn.BatchNorm2d(2 * c)
        self.conv3, self.bn3 = nn.Conv2d(2 * c, 4 * c, 4, stride=2, padding=1), nn.BatchNorm2d(4 * c)
        for i in range(1, 6):
            setattr(self, f"res{i}", _Res(4 * c))
        self.conv4 = nn.ConvTranspose2d(4 * c, 2 * c, 4, stride=2, padding=1, output_padding=1)
        self.bn4 = nn.BatchNorm2d(2 * c)
        self.conv5 = nn.ConvTranspose2d(2 * c, c, 4, stride=2, padding=2, output_padding=1)
        self.bn5 = nn.BatchNorm2d(c)
        self.conv6 = nn.ConvTranspose2d(c, c, 9, stride=1, padding=4)
        for h in ("pos", "cos", "sin", "width"):
            setattr(self, f"{h}_output", nn.Conv2d(c, out, 2))
        self.dropout = dropout
        for h in ("pos", "cos", "sin", "wid"):
            setattr(self, f"dropout_{h}", nn.Dropout(p=prob))

    def forward(self, x):
        x = F.relu(self.bn1(self.conv1(x)))
        x = F.relu(self.bn2(self.conv2(x)))
        x = F.relu(self.bn3(self.conv3(x)))
        for i in range(1, 6):
            x = getattr(self, f"res{i}")(x)
        x = F.relu(self.bn4(self.conv4(x)))
        x = F.relu(self.bn5(self.conv5(x)))
        x = self.conv6(x)
        drop = {h: getattr(self, f"dropout_{h[:3]}") if self.dropout else (lambda t: t)
                for h in ("pos", "cos", "sin", "width")}
        return tuple(getattr(self, f"{h}_output")(drop[h](x)) for h in ("pos", "cos", "sin", "width"))


class TorchPrototypeFSS(nn.Module):
    """PyTorch twin of `fsg_jax.models.prototype_fss.PrototypeFSS` (benchmark / episode parity)."""

    def __init__(self, c=16):
        super().__init__()
        self.layer0 = nn.Sequential(nn.Conv2d(3, c, 3, stride=2, padding=1), nn.ReLU(), nn.Conv2d(c, c, 3, padding=1),
                                    nn.ReLU())
        self.cls = nn.Conv2d(c + 1, 2, 1)

    def encode_support(self, supports, masks):  # (B,K,3,H,W), (B,K,H,W)
        b, k = supports.shape[:2]
        f = self.layer0(supports.flatten(0, 1))
        m = _interp((masks.flatten(0, 1)[:, None] == 1).to(f.dtype), f.shape[2:], True)
        proto = (f * m).sum((2, 3)) / (m.sum((2, 3)) + 5e-4)
        return proto.view(b, k, -1).mean(1)

    def decode(self, query, proto):
        f = self.layer0(query)
        cos = F.cosine_similarity(f, proto[:, :, None, None], dim=1, eps=1e-7)[:, None]
        return _interp(self.cls(torch.cat([f, cos], 1)), query.shape[2:], True)

    def forward(self, query, supports, masks):
        return self.decode(query, self.encode_support(supports, masks))


class TorchFSGNet(nn.Module):
    """The E2E wiring (§2.6) of the reference modules around a few-shot module with encode/decode."""

    def __init__(self, fss, backbone, angle, width, quality):
        super().__init__()
        self.fss, self.backbone, self.angle, self.width, self.quality = fss, backbone, angle, width, quality

    def heads(self, depth, fs):
        back = self.backbone(depth)
        x3 = torch.cat([depth[:, 0:1], back], 1)
        return self.quality(back, fs), self.angle(x3), self.width(x3)

    def forward(self, rgb, depth, *support_args):
        """support_args: (supports, masks) or, for ASGNet, (supports, masks, seeds)."""
        return self.heads(depth, self.fss(rgb, *support_args))

    def predict_with_support(self, rgb, depth, proto):
        return self.heads(depth, self.fss.decode(rgb, proto))


# The classes a released whole-module file of each anchor pickles, by this module's stand-in class name.
UPSTREAM_CLASSES = {
    "TorchGRConvNet": "inference.models.grconvnet3.GenerativeResnet",
    "_Res": "inference.models.grconvnet3.ResidualBlock",
    "TorchGGCNN": "models.ggcnn.GGCNN",
    "TorchGGCNN2": "models.ggcnn2.GGCNN2",
    "TorchBackbone": "model.backbone_pos_angle_width.BACKBONE",
    "TorchDepthLogitsHead": "model.backbone_pos_angle_width.ANGLE_HEAD",
    "TorchQuality": "model.backbone_pos_angle_width.POS_HEAD",
    "DoubleConv": "model.model_unet.unet_grasping.DoubleConv",
    "Down": "model.model_unet.unet_grasping.Down",
    "Up": "model.model_unet.unet_grasping.Up",
    "OutConv": "model.model_unet.unet_grasping.OutConv",
    "ASGNetRef": "model.ASGNet.Model",
    "PFENetRef": "model.PFENet.OneModel",
    "SCLRef": "model.SCL.OneModel",
    "Block": "model.resnet.Bottleneck",
}


def save_as_upstream(module: nn.Module, path, legacy: bool = False, classes: dict[str, str] | None = None) -> None:
    """``torch.save(module)`` as the upstream release would write it: each of our classes in the tree is
    pickled under its upstream path (`UPSTREAM_CLASSES`), e.g. ``inference.models.grconvnet3.GenerativeResnet``.

    For the duration of the save, each upstream module path is a fake entry of `sys.modules` and each
    instance's class a same-named subclass living there; afterwards both are undone, so a later load
    cannot use any of this code. `legacy` writes PyTorch's pre-1.6 (non-zip) format.
    """
    classes = {**UPSTREAM_CLASSES, **(classes or {})}
    created, swapped = [], []
    try:
        for sub in module.modules():
            cls = type(sub)
            if cls.__module__.startswith("torch."):
                continue
            if cls.__name__ not in classes:
                raise ValueError(f"save_as_upstream: no upstream name for {cls.__name__}")
            mod_name, cls_name = classes[cls.__name__].rsplit(".", 1)
            parts = mod_name.split(".")
            for i in range(1, len(parts) + 1):  # the package and its parents, as an import would leave them
                name = ".".join(parts[:i])
                if name not in sys.modules:
                    sys.modules[name] = types.ModuleType(name)
                    created.append(name)
            fake = getattr(sys.modules[mod_name], cls_name, None)
            if fake is None:
                fake = type(cls_name, (cls,), {"__module__": mod_name, "__qualname__": cls_name})
                setattr(sys.modules[mod_name], cls_name, fake)
            swapped.append((sub, cls))
            sub.__class__ = fake
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the legacy format's "couldn't retrieve source code" of our classes
            torch.save(module, path, _use_new_zipfile_serialization=not legacy)
    finally:
        for sub, cls in swapped:
            sub.__class__ = cls
        for name in created:
            del sys.modules[name]


def randomize_(module: nn.Module, seed: int = 0, scale: float = 0.3) -> nn.Module:
    """Random weights and random BatchNorm statistics (so eval-mode BN is not the identity), in place."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            if name.endswith("bias"):
                p.copy_(torch.randn(p.shape, generator=g) * 0.1)
            elif p.ndim == 1:  # BN scale
                p.copy_(torch.rand(p.shape, generator=g) + 0.5)
            else:
                fan_in = np.prod(p.shape[1:])
                p.copy_(torch.randn(p.shape, generator=g) * (scale * 3.0 / np.sqrt(fan_in)))
        for name, b in module.named_buffers():
            if name.endswith("running_mean"):
                b.copy_(torch.randn(b.shape, generator=g) * 0.2)
            elif name.endswith("running_var"):
                b.copy_(torch.rand(b.shape, generator=g) + 0.5)
    return module.eval()


def state_dict_numpy(module: nn.Module) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy() for k, v in module.state_dict().items()}


def nchw(x: np.ndarray) -> torch.Tensor:
    """NHWC numpy -> NCHW torch float32."""
    return torch.from_numpy(np.ascontiguousarray(np.moveaxis(np.asarray(x, np.float32), -1, 1)))


def nhwc(t: torch.Tensor) -> np.ndarray:
    return np.moveaxis(t.detach().cpu().numpy(), 1, -1)


def relative_l2(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))
