"""HSM: Hierarchical Deep Stereo Matching (Yang et al., CVPR 2019), the network of the paper's Section II-B.

Structure (our own implementation of the published design):

* a U-Net feature encoder/decoder whose coarse encoder stages end in spatial-pyramid-pooling (SPP) blocks, giving
  left and right features at ``num_scales`` strides ``finest_stride * 2**m`` (HSM: 8, 16, 32, 64);
* at every stride ``s`` a feature-difference volume ``|f_L(x) - f_R(x - k)|`` over the disparity candidates
  ``d_min + k*s``;
* 3D-convolution decoders run coarse-to-fine: each one classifies its volume into a cost (one logit per candidate)
  and hands an up-sampled (x2 in disparity, height and width) feature volume to the next finer scale, where it is
  concatenated with that scale's own volume; the coarsest decoders pool over the volume (3D SPP) for context;
* soft-argmin disparity regression per scale (softmax over the candidates, expectation of the candidate
  disparities), up-sampled to the input resolution: one disparity map per scale, finest first;
* optional light 2D residual refinement of the finest map at full resolution (not part of HSM: it recovers
  sub-pixel detail lost by a coarse cost volume, which matters for a small CPU-sized model).

Any input size works: images are padded (edge replicate) to a multiple of the coarsest stride and outputs cropped
back. ``width`` multiplies all channel counts (1.0 = the published channel widths, for a GPU; 0.25-0.5 for a CPU).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class HSMArch:
    """Architecture hyper-parameters (stored in every checkpoint)."""

    width: float = 0.5  # channel multiplier: 1.0 = full HSM widths
    num_scales: int = 4  # number of cost-volume scales = number of disparity outputs
    finest_stride: int = 4  # stride of the finest cost volume (HSM: 8); coarsest = finest * 2**(num_scales-1)
    refine: bool = True  # full-resolution 2D residual refinement of the finest output


def _ch(base: int, width: float) -> int:
    return max(4, int(round(base * width)))


def conv_bn_relu(cin: int, cout: int, k: int = 3, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    pad = dilation * (k // 2)
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride, pad, dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
        nn.LeakyReLU(0.1, inplace=True),
    )


class ResBlock2d(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.c1 = conv_bn_relu(cin, cout, 3, stride)
        self.c2 = nn.Sequential(nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout))
        self.skip = (
            nn.Identity()
            if stride == 1 and cin == cout
            else nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
        )

    def forward(self, x):
        return F.leaky_relu(self.c2(self.c1(x)) + self.skip(x), 0.1)


class SPP2d(nn.Module):
    """Spatial pyramid pooling: average pools onto 1x1..8x8 grids, 1x1 conv each, up-sample, fuse with the input."""

    grids = (1, 2, 4, 8)

    def __init__(self, c: int):
        super().__init__()
        cb = max(2, c // len(self.grids))
        self.branches = nn.ModuleList(conv_bn_relu(c, cb, 1) for _ in self.grids)
        self.fuse = conv_bn_relu(c + cb * len(self.grids), c, 1)

    def forward(self, x):
        h, w = x.shape[-2:]
        outs = [x]
        for g, br in zip(self.grids, self.branches):
            p = F.adaptive_avg_pool2d(x, (min(g, h), min(g, w)))
            outs.append(F.interpolate(br(p), size=(h, w), mode="bilinear", align_corners=False))
        return self.fuse(torch.cat(outs, 1))


class FeatureUNet(nn.Module):
    """Encoder (stride 2 .. coarsest, SPP on the stages at and below the finest cost-volume stride) and decoder;
    returns one feature map per cost-volume stride, finest first."""

    def __init__(self, arch: HSMArch):
        super().__init__()
        w = arch.width
        self.strides = [arch.finest_stride * 2**m for m in range(arch.num_scales)]
        n_stages = int(math.log2(self.strides[-1]))  # stride 2 .. coarsest
        enc_ch = [_ch(min(32 * 2 ** max(0, i - 1), 128), w) for i in range(n_stages)]  # 32,32,64,128,128,128
        self.stem = nn.Sequential(conv_bn_relu(3, enc_ch[0], 3, 2), conv_bn_relu(enc_ch[0], enc_ch[0]))
        self.enc = nn.ModuleList()
        for i in range(1, n_stages):
            stride = 2 ** (i + 1)
            blocks = [ResBlock2d(enc_ch[i - 1], enc_ch[i], 2), ResBlock2d(enc_ch[i], enc_ch[i])]
            if stride >= arch.finest_stride:
                blocks.append(SPP2d(enc_ch[i]))
            self.enc.append(nn.Sequential(*blocks))
        self.enc_ch = enc_ch
        # decoder: from the coarsest stage up to the finest cost-volume stride
        self.dec = nn.ModuleList()
        n_dec = len(self.strides) - 1
        for j in range(n_dec):
            i = n_stages - 2 - j  # index of the skip stage
            cin = (enc_ch[-1] if j == 0 else enc_ch[i + 1]) + enc_ch[i]
            self.dec.append(conv_bn_relu(cin, enc_ch[i]))
        self.cf = _ch(32, w)  # volume feature channels
        heads = [enc_ch[-1]] + [enc_ch[n_stages - 2 - j] for j in range(n_dec)]  # coarsest first
        self.heads = nn.ModuleList(nn.Conv2d(c, self.cf, 3, 1, 1) for c in heads)

    def forward(self, x):
        feats = [self.stem(x)]
        for stage in self.enc:
            feats.append(stage(feats[-1]))
        y = feats[-1]
        outs = [self.heads[0](y)]
        for j, dec in enumerate(self.dec):
            skip = feats[len(feats) - 2 - j]
            y = F.interpolate(y, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            y = dec(torch.cat([y, skip], 1))
            outs.append(self.heads[j + 1](y))
        return outs[::-1]  # finest first


def conv3d_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv3d(cin, cout, 3, 1, 1, bias=False), nn.BatchNorm3d(cout), nn.LeakyReLU(0.1, inplace=True)
    )


class SPP3d(nn.Module):
    """Volume pyramid pooling (HSM's 3D SPP in the coarse decoders): pooled context added back to the volume."""

    grids = (1, 2, 4)

    def __init__(self, c: int):
        super().__init__()
        self.branches = nn.ModuleList(nn.Conv3d(c, c, 1) for _ in self.grids)

    def forward(self, v):
        d, h, w = v.shape[-3:]
        out = v
        for g, br in zip(self.grids, self.branches):
            p = F.adaptive_avg_pool3d(v, (min(g, d), min(g, h), min(g, w)))
            out = out + F.interpolate(br(p), size=(d, h, w), mode="trilinear", align_corners=False) / len(self.grids)
        return F.leaky_relu(out, 0.1)


class VolumeDecoder(nn.Module):
    """3D-conv decoder of one scale: volume -> (cost logits (B,D,H,W), feature volume for the next finer scale)."""

    def __init__(self, cin: int, c: int, nconvs: int, pool: bool, up: bool):
        super().__init__()
        self.inp = conv3d_bn_relu(cin, c)
        self.body = nn.ModuleList(conv3d_bn_relu(c, c) for _ in range(max(0, nconvs - 1)))
        self.pool = SPP3d(c) if pool else None
        self.classify = nn.Conv3d(c, 1, 3, 1, 1)
        self.up = conv3d_bn_relu(c, c) if up else None

    def forward(self, v, next_shape=None):
        y = self.inp(v)
        for i, conv in enumerate(self.body):
            y = y + conv(y) if i % 2 else conv(y)
        if self.pool is not None:
            y = self.pool(y)
        cost = self.classify(y).squeeze(1)
        nxt = None
        if self.up is not None and next_shape is not None:
            nxt = self.up(F.interpolate(y, size=next_shape, mode="trilinear", align_corners=False))
        return cost, nxt


def difference_volume(fl: torch.Tensor, fr: torch.Tensor, ndisp: int) -> torch.Tensor:
    """(B,C,H,W) x2 -> (B,C,ndisp,H,W): |f_L(x) - f_R(x-k)|, zero where x-k falls outside the right image."""
    b, c, h, w = fl.shape
    vol = fl.new_zeros(b, c, ndisp, h, w)
    for k in range(min(ndisp, w)):
        vol[:, :, k, :, k:] = (fl[..., k:] - fr[..., : w - k]).abs()
    return vol


def soft_argmin(logits: torch.Tensor, candidates: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Disparity regression: softmax over dim 1 of (B,D,H,W) logits, expectation of ``candidates`` (D,).
    Returns (disparity (B,H,W), probabilities (B,D,H,W))."""
    p = F.softmax(logits, dim=1)
    return (p * candidates.view(1, -1, 1, 1)).sum(1), p


def entropy_confidence(p: torch.Tensor) -> torch.Tensor:
    """1 - normalised entropy of a (B,D,H,W) distribution: 1 = one sharp peak, 0 = uniform."""
    d = p.shape[1]
    if d < 2:
        return torch.ones_like(p[:, 0])
    ent = -(p * torch.log(p.clamp_min(1e-12))).sum(1)
    return (1.0 - ent / math.log(d)).clamp(0.0, 1.0)


def warp_right_to_left(right: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
    """Bilinear sample right (B,C,H,W) at x - disp (B,H,W): the right image seen from the left view."""
    b, _, h, w = right.shape
    xs = torch.arange(w, device=right.device, dtype=right.dtype).view(1, 1, w).expand(b, h, w)
    ys = torch.arange(h, device=right.device, dtype=right.dtype).view(1, h, 1).expand(b, h, w)
    gx = 2.0 * (xs - disp) / max(w - 1, 1) - 1.0
    gy = 2.0 * ys / max(h - 1, 1) - 1.0
    return F.grid_sample(right, torch.stack([gx, gy], -1), mode="bilinear", padding_mode="border", align_corners=True)


class Refine2d(nn.Module):
    """Residual refinement at full resolution from the left image, the disparity and the warping error."""

    def __init__(self, width: float):
        super().__init__()
        c = _ch(16, width)
        self.net = nn.Sequential(
            conv_bn_relu(3 + 3 + 1, c),
            conv_bn_relu(c, c, dilation=2),
            conv_bn_relu(c, c, dilation=4),
            conv_bn_relu(c, c, dilation=1),
            nn.Conv2d(c, 1, 3, 1, 1),
        )

    def forward(self, left, right, disp, scale):
        err = left - warp_right_to_left(right, disp)
        x = torch.cat([left, err, (disp / scale).unsqueeze(1)], 1)
        return F.relu(disp + self.net(x).squeeze(1) * scale)


def normalise(img: torch.Tensor) -> torch.Tensor:
    """Per-image, per-channel standardisation (robust to the brightness/contrast differences of a stereo rig)."""
    m = img.mean(dim=(2, 3), keepdim=True)
    s = img.std(dim=(2, 3), keepdim=True).clamp_min(1e-3)
    return (img - m) / s


class HSMNet(nn.Module):
    def __init__(self, arch: HSMArch | None = None):
        super().__init__()
        self.arch = arch or HSMArch()
        a = self.arch
        self.features = FeatureUNet(a)
        self.strides = self.features.strides
        cf = self.features.cf
        c3 = _ch(32, a.width)
        n = a.num_scales
        self.decoders = nn.ModuleList()  # coarsest first
        for m in range(n):
            coarse = m < 2
            self.decoders.append(
                VolumeDecoder(cf if m == 0 else cf + c3, c3, nconvs=6 if coarse else 4, pool=coarse, up=m < n - 1)
            )
        self.refiner = Refine2d(a.width) if a.refine else None

    @property
    def pad_multiple(self) -> int:
        return self.strides[-1]

    def forward(self, left: torch.Tensor, right: torch.Tensor, num_disp: int, with_confidence: bool = False):
        """left, right: (B,3,H,W) float in [0,1], already shifted so that disparities lie in [0, num_disp).

        Returns a list of (B,H,W) disparity maps, finest (refined) first, one per scale; with_confidence also
        returns the (B,H,W) entropy confidence of the finest cost volume.
        """
        _, _, h, w = left.shape
        mult = self.pad_multiple
        ph, pw = (-h) % mult, (-w) % mult
        lft = F.pad(left, (0, pw, 0, ph), mode="replicate") if ph or pw else left
        rgt = F.pad(right, (0, pw, 0, ph), mode="replicate") if ph or pw else right
        n = left.shape[0]
        feats = self.features(torch.cat([normalise(lft), normalise(rgt)], 0))
        outs, probs = [], None
        nxt = None
        for m in range(len(self.strides) - 1, -1, -1):  # coarsest -> finest
            s = self.strides[m]
            f = feats[m]
            nd = max(2, int(math.ceil(num_disp / s)) + 1)
            vol = difference_volume(f[:n], f[n:], nd)
            if nxt is not None:
                vol = torch.cat(
                    [vol, F.interpolate(nxt, size=vol.shape[-3:], mode="trilinear", align_corners=False)], 1
                )
            dec = self.decoders[len(self.strides) - 1 - m]
            next_shape = None
            if m > 0:
                s2 = self.strides[m - 1]
                next_shape = (max(2, int(math.ceil(num_disp / s2)) + 1),) + tuple(feats[m - 1].shape[-2:])
            cost, nxt = dec(vol, next_shape)
            cand = torch.arange(nd, device=cost.device, dtype=cost.dtype) * s
            disp, p = soft_argmin(cost, cand)
            disp = (
                F.interpolate(disp.unsqueeze(1), size=lft.shape[-2:], mode="bilinear", align_corners=False)
                .squeeze(1)
                .clamp(0.0, float(num_disp))
            )
            outs.append(disp)
            if m == 0:
                probs = p
        outs = outs[::-1]  # finest first
        if self.refiner is not None:
            outs[0] = self.refiner(lft, rgt, outs[0], float(self.strides[0]))
        outs = [o[:, :h, :w] for o in outs]
        if not with_confidence:
            return outs
        conf = entropy_confidence(probs)
        conf = F.interpolate(conf.unsqueeze(1), size=lft.shape[-2:], mode="bilinear", align_corners=False).squeeze(1)[
            :, :h, :w
        ]
        return outs, conf

    def arch_dict(self) -> dict:
        return asdict(self.arch)
