"""A PyTorch peer of the DNet (Monodepth2-style) trainer, for throughput and differential checks.

Written independently from the published architecture description (DNet / Monodepth2 papers and the
project's own notes in dnet_jax/ and shared/design.md); it is NOT the reference code. NCHW, float32.
Module attribute names are chosen so that ``state_dict()`` keys equal those of the reference
checkpoints (``encoder.pth``: ``encoder.<torchvision resnet name>``; ``depth.pth``: ``decoder.K.…``;
``pose.pth``: ``net.0..3``), so they load with ``strict=True``.

Not part of the dnet_jax package or its tests.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

NUM_CH_ENC = (64, 64, 128, 256, 512)  # ResNet-18
NUM_CH_DEC = (16, 32, 64, 128, 256)
DCP_CHANNELS = 8
SCALES = (0, 1, 2, 3)
IMAGE_MEAN, IMAGE_STD = 0.45, 0.225
SSIM_C1, SSIM_C2 = 0.01**2, 0.03**2
AUTOMASK_NOISE = 1e-5


# ----------------------------------------------------------------------------- encoder (ResNet-18)


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out)
            )

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + identity)


class ResNet18(nn.Module):
    """torchvision-layout ResNet-18 trunk (conv1, bn1, layer1..4, fc) with 3·n input channels."""

    def __init__(self, num_input_images: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(3 * num_input_images, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        chans = (64, 64, 128, 256, 512)
        for i in range(1, 5):
            stride = 1 if i == 1 else 2
            setattr(
                self,
                f"layer{i}",
                nn.Sequential(
                    BasicBlock(chans[i - 1], chans[i], stride), BasicBlock(chans[i], chans[i], 1)
                ),
            )
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(512, 1000)  # unused; present so checkpoints load strictly
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.constant_(m.weight, 1.0)
                nn.init.constant_(m.bias, 0.0)


class ResnetEncoder(nn.Module):
    """images (B, 3n, H, W) in [0, 1] -> 5 features at strides 2, 4, 8, 16, 32."""

    def __init__(self, num_input_images: int = 1):
        super().__init__()
        self.num_ch_enc = NUM_CH_ENC
        self.encoder = ResNet18(num_input_images)

    def forward(self, x):
        e = self.encoder
        x = (x - IMAGE_MEAN) / IMAGE_STD
        f0 = e.relu(e.bn1(e.conv1(x)))
        f1 = e.layer1(e.maxpool(f0))
        f2 = e.layer2(f1)
        f3 = e.layer3(f2)
        f4 = e.layer4(f3)
        return [f0, f1, f2, f3, f4]


# ----------------------------------------------------------------------------- DCP depth decoder


class Conv3x3(nn.Module):
    """Reflection pad 1 then 3x3 conv with bias (keys ``conv.weight``/``conv.bias``)."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(c_in, c_out, 3)

    def forward(self, x):
        return self.conv(self.pad(x))


class ConvBlock(nn.Module):
    """Conv3x3 then ELU (keys ``conv.conv.weight``/``conv.conv.bias``)."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.conv = Conv3x3(c_in, c_out)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x):
        return self.nonlin(self.conv(x))


def up2(x):
    return F.interpolate(x, scale_factor=2, mode="nearest")


class DepthDecoder(nn.Module):
    """DNet's dense connected prediction decoder: features -> {s: sigmoid disp (B,1,H/2^s,W/2^s)}.

    ``decoder`` index K (creation order): K = 2(4 − i) + j for trunk block (i, j); for s = 0..3 the
    8-channel reduction conv is K = 10 + 2s and the disparity conv K = 11 + 2s, whose input is the
    coarse→fine stack [r_3, …, r_s] (nearest-upsampled to scale s), (4 − s)·8 channels.
    """

    def __init__(self, num_ch_enc=NUM_CH_ENC):
        super().__init__()
        mods = []
        for i in range(4, -1, -1):
            c_in = num_ch_enc[-1] if i == 4 else NUM_CH_DEC[i + 1]
            mods.append(ConvBlock(c_in, NUM_CH_DEC[i]))  # (i, 0)
            c_in = NUM_CH_DEC[i] + (num_ch_enc[i - 1] if i > 0 else 0)
            mods.append(ConvBlock(c_in, NUM_CH_DEC[i]))  # (i, 1)
        for s in SCALES:
            mods.append(Conv3x3(NUM_CH_DEC[s], DCP_CHANNELS))  # r_s
            mods.append(Conv3x3((4 - s) * DCP_CHANNELS, 1))  # disp_s
        self.decoder = nn.ModuleList(mods)

    def forward(self, features):
        x = features[-1]
        trunk = {}
        for i in range(4, -1, -1):
            k = 2 * (4 - i)
            x = up2(self.decoder[k](x))
            if i > 0:
                x = torch.cat([x, features[i - 1]], 1)
            x = self.decoder[k + 1](x)
            trunk[i] = x
        disps = {}
        stack = None
        for s in sorted(SCALES, reverse=True):
            r = self.decoder[10 + 2 * s](trunk[s])
            stack = r if stack is None else torch.cat([up2(stack), r], 1)
            disps[s] = torch.sigmoid(self.decoder[11 + 2 * s](stack))
        return disps


# ----------------------------------------------------------------------------- pose decoder


class PoseDecoder(nn.Module):
    """last encoder features (B, 512, h, w) -> axisangle, translation (B, F, 3) each (F = 2)."""

    def __init__(self, c_enc: int = 512, num_input_features: int = 1, frames: int = 2):
        super().__init__()
        self.frames = frames
        self.net = nn.ModuleList(
            [
                nn.Conv2d(c_enc, 256, 1),  # squeeze
                nn.Conv2d(256 * num_input_features, 256, 3, 1, 1),  # pose_0
                nn.Conv2d(256, 256, 3, 1, 1),  # pose_1
                nn.Conv2d(256, 6 * frames, 1),  # pose_2
            ]
        )

    def forward(self, last_features):
        x = torch.cat([F.relu(self.net[0](f)) for f in last_features], 1)
        x = F.relu(self.net[1](x))
        x = F.relu(self.net[2](x))
        x = self.net[3](x)
        p = 0.01 * x.mean((2, 3)).view(-1, self.frames, 6)
        return p[..., :3], p[..., 3:]


# ----------------------------------------------------------------------------- geometry


def disp_to_depth(disp, min_depth=0.1, max_depth=100.0):
    lo, hi = 1.0 / max_depth, 1.0 / min_depth
    scaled = lo + (hi - lo) * disp
    return scaled, 1.0 / scaled


def rot_from_axisangle(vec):
    """(B, 3) axis-angle -> (B, 4, 4) homogeneous rotation (Rodrigues)."""
    angle = torch.linalg.norm(vec, dim=-1, keepdim=True)
    axis = vec / (angle + 1e-7)
    ca, sa = torch.cos(angle)[:, 0], torch.sin(angle)[:, 0]
    c1 = 1.0 - ca
    x, y, z = axis[:, 0], axis[:, 1], axis[:, 2]
    R = torch.stack(
        [
            ca + x * x * c1,
            x * y * c1 - z * sa,
            x * z * c1 + y * sa,
            y * x * c1 + z * sa,
            ca + y * y * c1,
            y * z * c1 - x * sa,
            z * x * c1 - y * sa,
            z * y * c1 + x * sa,
            ca + z * z * c1,
        ],
        -1,
    ).view(-1, 3, 3)
    out = torch.zeros(vec.shape[0], 4, 4, dtype=vec.dtype, device=vec.device)
    out[:, :3, :3] = R
    out[:, 3, 3] = 1.0
    return out


def translation_matrix(t):
    T = torch.eye(4, dtype=t.dtype, device=t.device).repeat(t.shape[0], 1, 1)
    T[:, :3, 3] = t
    return T


def transformation_from_parameters(axisangle, translation, invert=False):
    """(B, 3), (B, 3) -> (B, 4, 4): [R | t], or its inverse [Rᵀ | −Rᵀ t] when ``invert``."""
    R = rot_from_axisangle(axisangle)
    if invert:
        return R.transpose(1, 2) @ translation_matrix(-translation)
    return translation_matrix(translation) @ R


def pixel_grid(h, w, dtype=torch.float32):
    """Homogeneous pixel coordinates (3, H·W): rows u (column), v (row), 1."""
    v, u = torch.meshgrid(torch.arange(h, dtype=dtype), torch.arange(w, dtype=dtype), indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(h * w, dtype=dtype)], 0)


def backproject(depth, inv_K, pix):
    """depth (B,1,H,W), inv_K (B,4,4), pix (3, H·W) -> homogeneous points (B, 4, H·W)."""
    b = depth.shape[0]
    rays = inv_K[:, :3, :3] @ pix.unsqueeze(0)
    pts = depth.view(b, 1, -1) * rays
    return torch.cat([pts, torch.ones_like(pts[:, :1])], 1)


def project(points, K, T, h, w):
    """points (B,4,N) -> grid (B,H,W,2) in [-1, 1] for grid_sample(align_corners=True)."""
    P = (K @ T)[:, :3, :]
    cam = P @ points
    pix = cam[:, :2] / (cam[:, 2:3] + 1e-7)
    pix = pix.view(-1, 2, h, w).permute(0, 2, 3, 1)
    scale = torch.tensor([w - 1.0, h - 1.0], dtype=pix.dtype)
    return pix / scale * 2.0 - 1.0


def warp(source, depth, T, K, inv_K, pix):
    h, w = depth.shape[2:]
    grid = project(backproject(depth, inv_K, pix), K, T, h, w)
    return F.grid_sample(source, grid, mode="bilinear", padding_mode="border", align_corners=True)


# ----------------------------------------------------------------------------- losses

_pool3 = nn.AvgPool2d(3, 1)
_refl1 = nn.ReflectionPad2d(1)


def ssim(x, y):
    x, y = _refl1(x), _refl1(y)
    mu_x, mu_y = _pool3(x), _pool3(y)
    sigma_x = _pool3(x * x) - mu_x**2
    sigma_y = _pool3(y * y) - mu_y**2
    sigma_xy = _pool3(x * y) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x**2 + mu_y**2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return torch.clamp((1 - num / den) / 2, 0, 1)


def photometric_error(pred, target, alpha=0.85):
    l1 = (pred - target).abs().mean(1, keepdim=True)
    return alpha * ssim(pred, target).mean(1, keepdim=True) + (1 - alpha) * l1


def smoothness(disp, img):
    d = disp / (disp.mean((2, 3), keepdim=True) + 1e-7)
    dx = (d[:, :, :, :-1] - d[:, :, :, 1:]).abs()
    dy = (d[:, :, :-1] - d[:, :, 1:]).abs()
    ix = (img[:, :, :, :-1] - img[:, :, :, 1:]).abs().mean(1, keepdim=True)
    iy = (img[:, :, :-1] - img[:, :, 1:]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def scale_K(K, s):
    """K (B,4,4) in full-resolution pixels -> K at scale s (rows 0 and 1 divided by 2^s)."""
    f = torch.tensor([1.0 / 2**s, 1.0 / 2**s, 1.0, 1.0], dtype=K.dtype).view(1, 4, 1)
    return K * f


def dnet_loss(
    disps,
    colors,
    poses,
    K,
    smooth_weight=1e-3,
    min_depth=0.1,
    max_depth=100.0,
    noise=None,
    identity_on=True,
    return_terms=False,
    select=None,
):
    """DNet's multi-scale loss: (1/N) Σ_s (1/2^s)·(L_p,s + λ·L_s,s), every term at scale s's size.

    The sum over the N scales is divided by N, as the reference trainer's ``total_loss /=
    num_scales`` (under Adam the factor leaves the updates unchanged).

    disps {s: (B,1,H_s,W_s)}; colors {(frame, s): (B,3,H_s,W_s)} for frames 0, -1, 1;
    poses {frame: (B,4,4) target->source}; K (B,4,4) at full resolution (scale s divides rows 0-1
    by 2^s) or a dict {s: (B,4,4)} already in pixels of each scale.
    noise: the auto-mask tie-breaking noise added to the identity errors: None draws
    N(0, 1e-5²) with ``torch.randn_like``; a dict {s: (B,2,H_s,W_s)} is added as given (frames
    -1, +1 on the channel axis); 0 adds none. ``identity_on=False`` drops the identity
    candidates (the per-pixel minimum over the reprojections only, i.e. no auto-masking).
    return_terms: also return {"per_scale", "photometric", "smoothness"} (lists over scales,
    ``per_scale`` before the 1/N), "automask_0" ((B,1,H,W) 1 where a reprojection wins) and
    "index_0" ((B,H,W) the winning candidate at scale 0: identity -1, +1, then reprojection),
    "index" (the same at every scale).
    select: {s: (B,H_s,W_s) int64} candidate indices to use instead of the per-pixel argmin (to
    take the minimum's branch of another run, e.g. float32's in a float64 copy).
    """
    total = 0.0
    terms = {"per_scale": [], "photometric": [], "smoothness": [], "automask_0": None, "index": {}}
    for s in SCALES:
        disp = disps[s]
        h, w = disp.shape[2:]
        _, depth = disp_to_depth(disp, min_depth, max_depth)
        Ks = K[s] if isinstance(K, dict) else scale_K(K, s)
        inv_K = torch.linalg.inv(Ks)
        pix = pixel_grid(h, w, disp.dtype)
        target = colors[(0, s)]
        reproj, ident = [], []
        for f in (-1, 1):
            src = colors[(f, s)]
            reproj.append(photometric_error(warp(src, depth, poses[f], Ks, inv_K, pix), target))
            ident.append(photometric_error(src, target))
        reproj = torch.cat(reproj, 1)
        if identity_on:
            ident = torch.cat(ident, 1)
            if noise is None:
                ident = ident + torch.randn_like(ident) * AUTOMASK_NOISE
            elif isinstance(noise, dict):
                ident = ident + noise[s].to(ident.dtype)
            combined = torch.cat([ident, reproj], 1)
        else:
            combined = reproj
        if select is None:
            lp_pix, index = combined.min(1)
        else:
            index = select[s]
            lp_pix = combined.gather(1, index.unsqueeze(1)).squeeze(1)
        lp = lp_pix.mean()
        ls = smoothness(disp, target)
        scale_total = (lp + smooth_weight * ls) / 2**s
        total = total + scale_total
        if return_terms:
            terms["index"][s] = index
            terms["per_scale"].append(scale_total.detach())
            terms["photometric"].append(lp.detach())
            terms["smoothness"].append(ls.detach())
            if s == 0:
                n_ident = 2 if identity_on else 0
                terms["automask_0"] = (index >= n_ident).unsqueeze(1).to(disp.dtype)
                terms["index_0"] = index
    total = total / len(SCALES)
    return (total, terms) if return_terms else total


# ----------------------------------------------------------------------------- trainer pieces


class DNetPeer(nn.Module):
    """Depth net (encoder + DCP decoder) and separate-ResNet pose net (encoder + decoder)."""

    def __init__(self):
        super().__init__()
        self.depth_encoder = ResnetEncoder(1)
        self.depth_decoder = DepthDecoder(NUM_CH_ENC)
        self.pose_encoder = ResnetEncoder(2)
        self.pose_decoder = PoseDecoder(NUM_CH_ENC[-1], 1, 2)

    def forward(self, colors, inputs=None):
        """Disparities {s} and poses {-1, 1} (target->source).

        The networks see ``inputs`` {frame: (B,3,H,W)} (the colour-augmented frames, as
        Monodepth2's ``color_aug``), or ``colors[(frame, 0)]`` when ``inputs`` is None. The pose
        net gets (I_-1, I_0) for frame -1, whose pose is inverted, and (I_0, I_+1) for +1.
        """
        x = {f: colors[(f, 0)] for f in (0, -1, 1)} if inputs is None else inputs
        disps = self.depth_decoder(self.depth_encoder(x[0]))
        poses = {}
        for f in (-1, 1):
            pair = [x[f], x[0]] if f < 0 else [x[0], x[f]]
            aa, t = self.pose_decoder([self.pose_encoder(torch.cat(pair, 1))[-1]])
            poses[f] = transformation_from_parameters(aa[:, 0], t[:, 0], invert=f < 0)
        return disps, poses


def make_optimizer(model: DNetPeer, lr: float = 1e-4, betas=(0.9, 0.999), eps: float = 1e-8):
    """One Adam over the depth and pose nets (torch's defaults: betas 0.9/0.999, eps 1e-8)."""
    return torch.optim.Adam(model.parameters(), lr=lr, betas=betas, eps=eps)


def train_step(
    model, opt, colors, K, inputs=None, noise=None, identity_on=True, return_terms=False
):
    """One Adam step on ``dnet_loss``; the step's gradients stay in each ``p.grad`` afterwards.

    ``inputs``, ``noise``, ``identity_on``: see :meth:`DNetPeer.forward` and :func:`dnet_loss`.
    Returns the loss (detached), and with ``return_terms`` also the per-scale terms.
    """
    disps, poses = model(colors, inputs)
    loss, terms = dnet_loss(
        disps, colors, poses, K, noise=noise, identity_on=identity_on, return_terms=True
    )
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return (loss.detach(), terms) if return_terms else loss.detach()
