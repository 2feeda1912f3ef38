"""The PlanarRecon fragment network (paper Sec. 3.1; official settings in the notes, Sec. 1.2-1.6).

Per fragment, in its gravity-aligned local frame (:func:`.data.local_frame`):

1. a 2D CNN + FPN (:mod:`.backbone`) turns every keyframe into feature maps at strides 16 / 8 / 4;
2. three coarse-to-fine sparse volumes at 16 / 8 / 4 cm (``base_voxel_m`` x 4, 2, 1): the voxel
   centres are projected into every view and the level's feature map is sampled (bilinear); the
   mean **and variance** over the views that see the voxel, the mean and variance of the colour
   (sampled at 4x the feature map's resolution: the full image at the finest level),
   the mean depth and the view count form the voxel's input (levels 1 and 2 add the parent voxel's
   feature, occupancy logit, normal-class logits and distance). Level 0 is every voxel of the
   fragment box seen by >= ``min_views`` views; at each level a sparse 3D U-Net (:mod:`.sparse`)
   predicts, per voxel:
   * occupancy (logit; the voxel lies within 3 voxels of a surface), and the survivors (logit >
     threshold) are split into their 8 children for the next level;
   * plane branch: a class over the anchor normals (2 horizontal planes, ``n_horizontal_anchors``
     vertical ones, gravity-aligned), a residual per anchor, and the distance from the voxel
     centre to its plane along the normal (in units of ``distance_scale_m``);
   * voting branch (finest level): the offset from the voxel centre to its plane's centroid, metres.

Differences from the official network, for a model that trains on a CPU: a small from-scratch
backbone instead of ImageNet MnasNet, small U-Nets instead of SPVCNN, feature variance and colour
statistics added to the back-projected mean, no GRU fusion across fragments, and at training time
the ground-truth occupied voxels always survive to the next level (with the predicted ones); beyond
the cap, a contiguous piece of the survivors is kept (``local_crop``), not a random subset.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .backbone import Backbone2D
from .data import anchor_normals
from .sparse import ConvBlock, DownConv3d, ResBlock, SparseBNReLU, SparseTensor, UpConv3d, children

N_LEVELS = 3


@dataclass
class ModelConfig:
    """Architecture and volume settings (stored in every checkpoint)."""

    #: network input size in pixels (frames are resized, intrinsics scaled)
    image_width: int = 256
    image_height: int = 192
    #: FPN channels at strides 4, 8, 16
    backbone_channels: tuple[int, int, int] = (16, 24, 32)
    #: sparse U-Net widths at levels 0, 1, 2 (16, 8, 4 cm)
    level_channels: tuple[int, int, int] = (24, 16, 16)
    #: finest voxel size, metres (levels are 4x, 2x, 1x this)
    base_voxel_m: float = 0.04
    #: depth range of the fragment box, metres
    max_depth_m: float = 3.0
    #: vertical-plane anchors (plus up and down)
    n_horizontal_anchors: int = 4
    #: occupancy logit thresholds of levels 0 and 1 (survivors go to the next level)
    occupancy_thresholds: tuple[float, float] = (0.0, 0.0)
    #: most survivors of levels 0 and 1 while training (a contiguous piece beyond, see local_crop) ...
    train_max_survivors: tuple[int, int] = (3000, 3000)
    #: ... and at inference (the most probable are kept)
    eval_max_survivors: tuple[int, int] = (20000, 30000)
    #: the distance head predicts distance / this, metres (3 voxels at 4 cm, as the official code)
    distance_scale_m: float = 0.12
    #: a voxel enters the volume when at least this many views see it
    min_views: int = 2

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        names = {f.name for f in fields(cls)}
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in names}
        return cls(**kw)

    def voxel_m(self, level: int) -> float:
        return self.base_voxel_m * 2 ** (N_LEVELS - 1 - level)

    @property
    def n_anchors(self) -> int:
        return 2 + self.n_horizontal_anchors


@dataclass
class FragmentInput:
    """One fragment ready for the network (local frame, model resolution).

    images (V, 3, H, W) float32 in [-0.5, 0.5]; K (V, 3, 3) float32 at that resolution;
    cam_to_local (V, 4, 4) float32; local_from_world (4, 4) float64; origin (3,) float32 local
    metres of the level-0 grid's lower corner; dims (3,) level-0 voxels along x, y, z.
    """

    images: torch.Tensor
    K: torch.Tensor
    cam_to_local: torch.Tensor
    local_from_world: np.ndarray
    origin: torch.Tensor
    dims: tuple[int, int, int]

    def to(self, device) -> "FragmentInput":
        return FragmentInput(self.images.to(device), self.K.to(device), self.cam_to_local.to(device),
                             self.local_from_world, self.origin.to(device), self.dims)


def prepare_input(images: np.ndarray, K: np.ndarray, poses_c2w: np.ndarray, config: ModelConfig,
                  local_from_world: np.ndarray | None = None) -> FragmentInput:
    """Resize the keyframes to the model size, move the cameras to the local frame, size the box.

    images (V, H, W, 3) uint8 RGB (or a list of differently sized ones); K (V, 3, 3) pixels;
    poses_c2w (V, 4, 4) world. The box bounds the view frusta up to ``config.max_depth_m``, on the
    level-0 grid (``4 * base_voxel_m``).
    """
    import cv2

    from ..geometry.fragments import frustum_points_world
    from .data import local_frame

    W, H = config.image_width, config.image_height
    poses = np.asarray(poses_c2w, np.float64).reshape(-1, 4, 4)
    L = local_frame(poses) if local_from_world is None else np.asarray(local_from_world, np.float64)
    imgs, Ks = [], []
    for img, k in zip(images, np.asarray(K, np.float64).reshape(-1, 3, 3)):
        h, w = img.shape[:2]
        small = cv2.resize(np.ascontiguousarray(img), (W, H), interpolation=cv2.INTER_AREA if w > W else cv2.INTER_LINEAR)
        imgs.append(small)
        s = np.diag([W / w, H / h, 1.0])
        Ks.append(s @ k)
    c2l = L[None] @ poses
    corners = np.vstack([frustum_points_world(p, k, W, H, config.max_depth_m) for p, k in zip(c2l, Ks)])
    vs0 = config.voxel_m(0)
    lo = np.floor(corners.min(0) / vs0) * vs0
    hi = np.ceil(corners.max(0) / vs0) * vs0
    dims = tuple(int(x) for x in np.maximum(1, np.round((hi - lo) / vs0)))
    x = torch.as_tensor(np.stack(imgs), dtype=torch.float32).permute(0, 3, 1, 2) / 255.0 - 0.5
    return FragmentInput(x.contiguous(), torch.as_tensor(np.stack(Ks), dtype=torch.float32),
                         torch.as_tensor(c2l, dtype=torch.float32), L, torch.as_tensor(lo, dtype=torch.float32),
                         dims)


def backproject(fmap: torch.Tensor, rgb: torch.Tensor, centres: torch.Tensor, inp: FragmentInput,
                max_depth_m: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-voxel image statistics over the views: (features (N, 2C + 8), view count (N,)).

    fmap (V, C, h, w) and rgb (V, 3, h, w) cover the whole image (any resolution); centres (N, 3)
    local metres. Features: mean and variance of fmap, mean and variance of rgb, mean depth /
    max_depth_m, view count / V.
    """
    V = fmap.shape[0]
    R = inp.cam_to_local[:, :3, :3]
    t = inp.cam_to_local[:, :3, 3]
    cam = torch.einsum("vji,vnj->vni", R, centres[None] - t[:, None])          # R^T (x - t): (V, N, 3)
    z = cam[..., 2]
    valid = z > 0.05
    zs = torch.where(valid, z, torch.ones_like(z))
    u = inp.K[:, 0, 0, None] * cam[..., 0] / zs + inp.K[:, 0, 2, None]
    v = inp.K[:, 1, 1, None] * cam[..., 1] / zs + inp.K[:, 1, 2, None]
    H, W = inp.images.shape[-2:]
    gx = 2.0 * u / W - 1.0
    gy = 2.0 * v / H - 1.0
    valid = valid & (gx.abs() <= 1.0) & (gy.abs() <= 1.0)
    grid = torch.stack([torch.where(valid, gx, torch.zeros_like(gx)), torch.where(valid, gy, torch.zeros_like(gy))],
                       -1)[:, None]                                            # (V, 1, N, 2)
    w = valid.to(fmap.dtype)[..., None]                                        # (V, N, 1)
    count = w.sum(0)                                                           # (N, 1)
    denom = count.clamp(min=1.0)

    def stats(maps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        s = F.grid_sample(maps, grid, mode="bilinear", padding_mode="border", align_corners=False)[:, :, 0]
        s = s.permute(0, 2, 1)                                                 # (V, N, C)
        mean = (s * w).sum(0) / denom
        var = (((s - mean[None]) ** 2) * w).sum(0) / denom
        return mean, var

    f_mean, f_var = stats(fmap)
    c_mean, c_var = stats(rgb)
    depth = (z * w[..., 0]).sum(0)[:, None] / denom / max_depth_m
    feats = torch.cat([f_mean, f_var, c_mean, 4.0 * c_var, depth, count / V], dim=1)
    return feats, count[:, 0]


def local_crop(centres: torch.Tensor, cap: int) -> torch.Tensor:
    """Indices of the ``cap`` points (N, 3) nearest to a random one of them: a contiguous piece of the
    volume, so the finer level's convolutions still see neighbours (a random subset would not)."""
    centre = centres[torch.randint(len(centres), (1,), device=centres.device)]
    return torch.topk((centres - centre).pow(2).sum(1), cap, largest=False).indices


class LevelNet(nn.Module):
    """A small sparse U-Net: input normalisation and a 1x1 stem, two stride-2 stages down and back up
    with skips."""

    def __init__(self, cin: int, c: int):
        super().__init__()
        # per-channel normalisation of the inputs: variances and counts live on very different scales
        self.input_norm = nn.BatchNorm1d(cin)
        self.stem = nn.Sequential(nn.Linear(cin, c, bias=False), nn.BatchNorm1d(c), nn.ReLU(inplace=True))
        self.enc1 = ResBlock(c, c)
        self.down1 = DownConv3d(c, 2 * c)
        self.act1 = SparseBNReLU(2 * c)
        self.enc2 = ResBlock(2 * c, 2 * c)
        self.down2 = DownConv3d(2 * c, 2 * c)
        self.act2 = SparseBNReLU(2 * c)
        self.mid = ResBlock(2 * c, 2 * c)
        self.up2 = UpConv3d(2 * c, 2 * c)
        self.uact2 = SparseBNReLU(2 * c)
        self.dec2 = ConvBlock(4 * c, 2 * c)
        self.up1 = UpConv3d(2 * c, c)
        self.uact1 = SparseBNReLU(c)
        self.dec1 = ConvBlock(2 * c, c)

    def forward(self, x: SparseTensor) -> SparseTensor:
        x = x.with_feats(self.stem(self.input_norm(x.feats)))
        e1 = self.enc1(x)
        e2 = self.enc2(self.act1(self.down1(e1)))
        m = self.mid(self.act2(self.down2(e2)))
        d2 = self.uact2(self.up2(m, e2))
        d2 = self.dec2(e2.with_feats(torch.cat([d2.feats, e2.feats], 1)))
        d1 = self.uact1(self.up1(d2, e1))
        return self.dec1(e1.with_feats(torch.cat([d1.feats, e1.feats], 1)))


def _mlp(c: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(c, c, bias=False), nn.BatchNorm1d(c), nn.ReLU(inplace=True), nn.Linear(c, out))


class Heads(nn.Module):
    """Occupancy, anchor class, per-anchor residual, distance and (optionally) centroid offset."""

    def __init__(self, c: int, n_anchors: int, with_offset: bool):
        super().__init__()
        self.n_anchors = n_anchors
        self.occ = nn.Linear(c, 1)
        self.cls = nn.Linear(c, n_anchors)
        self.res = _mlp(c, 3 * n_anchors)
        self.dist = _mlp(c, 1)
        self.offset = _mlp(c, 3) if with_offset else None

    def forward(self, f: torch.Tensor) -> dict[str, torch.Tensor]:
        out = {"occ": self.occ(f)[:, 0], "cls": self.cls(f), "res": self.res(f).reshape(-1, self.n_anchors, 3),
               "dist": self.dist(f)[:, 0]}
        if self.offset is not None:
            out["offset"] = self.offset(f)
        return out


@dataclass
class LevelOutput:
    """Predictions at one level: coords (N, 3) int64 level voxels; centres (N, 3) local metres;
    heads: occ (N,) logit, cls (N, A), res (N, A, 3), dist (N,) in units of distance_scale_m,
    offset (N, 3) metres (finest level only); targets (FragmentTargets.at) when training."""

    level: int
    voxel_m: float
    coords: torch.Tensor
    centres: torch.Tensor
    feats: torch.Tensor
    heads: dict[str, torch.Tensor]
    targets: dict[str, torch.Tensor] | None = None
    extra: dict = field(default_factory=dict)


class PlanarReconNet(nn.Module):
    """Backbone + three sparse levels with their heads. ``forward(inp, targets)`` -> [LevelOutput]."""

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = cfg = config or ModelConfig()
        self.backbone = Backbone2D(cfg.backbone_channels)
        self.register_buffer("anchors", torch.as_tensor(anchor_normals(cfg.n_horizontal_anchors), dtype=torch.float32))
        A = cfg.n_anchors
        bb = cfg.backbone_channels
        lc = cfg.level_channels
        self.levels = nn.ModuleList()
        self.heads = nn.ModuleList()
        for lv in range(N_LEVELS):
            cin = 2 * bb[N_LEVELS - 1 - lv] + 8
            if lv > 0:
                cin += lc[lv - 1] + 1 + A + 1
            self.levels.append(LevelNet(cin, lc[lv]))
            self.heads.append(Heads(lc[lv], A, with_offset=lv == N_LEVELS - 1))

    def forward(self, inp: FragmentInput, targets=None) -> list[LevelOutput]:
        cfg = self.config
        dev = inp.images.device
        maps = self.backbone(inp.images)                                       # strides 4, 8, 16
        # colour statistics at 4x the feature resolution (full resolution at the finest level): a
        # sharper photo-consistency cue than the features alone
        rgbs = [inp.images if k == 0 else F.avg_pool2d(inp.images, 2 ** k) for k in range(N_LEVELS)]
        gx, gy, gz = (torch.arange(n, device=dev) for n in inp.dims)
        coords = torch.stack(torch.meshgrid(gx, gy, gz, indexing="ij"), -1).reshape(-1, 3)
        extra = None
        outputs: list[LevelOutput] = []
        for lv in range(N_LEVELS):
            vs = cfg.voxel_m(lv)
            centres = inp.origin + (coords.to(torch.float32) + 0.5) * vs
            k = N_LEVELS - 1 - lv
            bp, count = backproject(maps[k], rgbs[k], centres, inp, cfg.max_depth_m)
            keep = count >= min(cfg.min_views, inp.images.shape[0])
            coords, centres, bp = coords[keep], centres[keep], bp[keep]
            if extra is not None:
                extra = extra[keep]
            if len(coords) == 0:
                break
            x = bp if extra is None else torch.cat([bp, extra], 1)
            st = SparseTensor(torch.cat([torch.zeros_like(coords[:, :1]), coords], 1), x)
            f = self.levels[lv](st).feats
            h = self.heads[lv](f)
            gt = targets.at(centres, vs) if targets is not None else None
            outputs.append(LevelOutput(lv, vs, coords, centres, f, h, gt))
            if lv == N_LEVELS - 1:
                break
            survive = h["occ"] > cfg.occupancy_thresholds[lv]
            if self.training and gt is not None:
                survive = survive | gt["occupied"].to(dev)
            idx = torch.nonzero(survive, as_tuple=True)[0]
            cap = (cfg.train_max_survivors if self.training else cfg.eval_max_survivors)[lv]
            if len(idx) > cap:
                if self.training:
                    idx = idx[local_crop(centres[idx], cap)]
                else:
                    idx = idx[torch.topk(h["occ"][idx], cap).indices]
            if len(idx) == 0:
                break
            ch, parent = children(torch.cat([torch.zeros_like(coords[idx, :1]), coords[idx]], 1))
            carry = torch.cat([f[idx], h["occ"][idx, None], h["cls"][idx], h["dist"][idx, None]], 1)
            extra = carry[parent]
            coords = ch[:, 1:]
        return outputs


def decode_voxels(out: LevelOutput, anchors: torch.Tensor, distance_scale_m: float) -> dict[str, torch.Tensor]:
    """Per-voxel planes of a level (local frame): prob (N,) occupancy probability, normal (N, 3) unit,
    distance_m (N,) signed, plane_point (N, 3) = centre + distance * normal (on the voxel's plane),
    offset (N,) of ``normal . x + offset = 0``, vote (N, 3) = centre + predicted centroid offset."""
    h = out.heads
    a = h["cls"].argmax(1)
    n = anchors[a] + h["res"][torch.arange(len(a), device=a.device), a]
    n = n / n.norm(dim=1, keepdim=True).clamp(min=1e-6)
    dist = h["dist"] * distance_scale_m
    p = out.centres + dist[:, None] * n
    vote = out.centres + h["offset"] if "offset" in h else out.centres
    return {"prob": torch.sigmoid(h["occ"]), "normal": n, "distance_m": dist, "plane_point": p,
            "offset": -(n * p).sum(1), "vote": vote}
