"""The bundled navigation policy, after Stereo4DWalker (../shared/paper, section 3).

Read top to bottom: ``PolicyConfig`` -> the backbones (patch tokens per frame) -> depth
tokens (concatenated per patch) -> the track transformer (tracks <- image tokens, temporal
self-attention along each track, image tokens <- tracks) -> global attention over image,
trajectory and target tokens -> arrival and waypoint heads on the target token.

Shapes: B batch, N context frames, P patches per frame (grid gh x gw), M tracks, D model
width, H future waypoints. Positions are metres in the current ground plane, divided by
``pos_scale_m`` inside the model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class PolicyConfig:
    context: int = 5  # N
    horizon: int = 5  # H
    image_size: list[int] = field(default_factory=lambda: [120, 160])  # h, w the images are given at
    grid: list[int] = field(default_factory=lambda: [6, 8])  # gh, gw: patch tokens per frame
    backbone: str = "cnn"  # cnn (trainable, no weights), dinov2 (transformers, frozen)
    dinov2: str = "facebook/dinov2-small"  # hub id (local cache) or a local folder
    dinov2_size: list[int] = field(default_factory=lambda: [224, 294])  # multiples of the patch size
    cls_only: bool = False  # one token per frame (CityWalker); else all patch tokens
    depth: bool = True  # depth tokens (stereo depth from the shards)
    tracks: bool = True  # the track transformer
    stereo: bool = True  # stereo input; mono has no stereo depth, so it implies depth = False
    d_model: int = 128
    heads: int = 4
    global_layers: int = 2
    track_layers: int = 1
    dropout: float = 0.0
    pos_scale_m: float = 5.0
    # none (the paper: the head gives the waypoints), or velocity: the head gives a correction to
    # constant velocity (k times the last context step), which a small model on a CPU budget
    # otherwise spends most of its steps learning (docs/policy.md, "Training recipe")
    prior: str = "none"
    depth_width: int = 0  # depth tokens from maps max-pooled to this width (0: as the shards give them)

    def __post_init__(self):
        if not self.stereo:
            self.depth = False
        if self.prior not in ("none", "velocity"):
            raise ValueError(f"unknown prior {self.prior!r} (none, velocity)")


PRESETS = {
    "stereo4dwalker": {},  # patch tokens + depth + tracks
    "citywalker": {"cls_only": True, "depth": False, "tracks": False},
    "patch": {"depth": False, "tracks": False},
    "patch-depth": {"tracks": False},
    "mono": {"stereo": False},
}


def fourier(xy: torch.Tensor, bands: int = 8) -> torch.Tensor:
    """(..., 2) in [0, 1] -> (..., 4 * bands) sin/cos features: where a patch or track point is."""
    f = (2.0 ** torch.arange(bands, device=xy.device, dtype=xy.dtype)) * math.pi
    a = xy[..., None] * f  # (..., 2, bands)
    return torch.cat([a.sin(), a.cos()], dim=-1).flatten(-2)


def conv_stack(cin: int, widths: list[int]) -> nn.Sequential:
    layers, c = [], cin
    for w in widths:
        layers += [nn.Conv2d(c, w, 3, stride=2, padding=1), nn.GroupNorm(8 if w >= 8 else 1, w), nn.GELU()]
        c = w
    return nn.Sequential(*layers)


class CNNPatches(nn.Module):
    """A small trainable patch encoder: (B*N, 3, h, w) -> (B*N, P, D) on a gh x gw grid (+ a CLS)."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.net = conv_stack(3, [32, 64, 96, cfg.d_model])  # stride 16
        self.grid = tuple(cfg.grid)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f = F.adaptive_avg_pool2d(self.net(x), self.grid)  # (BN, D, gh, gw)
        patches = f.flatten(2).transpose(1, 2)  # (BN, P, D)
        return patches, patches.mean(1)


class DINOv2Patches(nn.Module):
    """Frozen DINOv2 from transformers (a hub id from the local cache, or a folder):
    (B*N, 3, h, w) -> patch tokens pooled to the grid, projected to D (+ its CLS)."""

    MEAN, STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)

    def __init__(self, cfg: PolicyConfig, model: nn.Module | None = None):
        super().__init__()
        if model is None:
            from transformers import Dinov2Model

            model = Dinov2Model.from_pretrained(cfg.dinov2)
        self.dino = model.eval().requires_grad_(False)
        width = self.dino.config.hidden_size
        self.patch = self.dino.config.patch_size
        self.size = tuple(cfg.dinov2_size)
        self.grid = tuple(cfg.grid)
        self.proj = nn.Linear(width, cfg.d_model)
        self.register_buffer("mean", torch.tensor(self.MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(self.STD).view(1, 3, 1, 1), persistent=False)

    def train(self, mode: bool = True):
        super().train(mode)
        self.dino.eval()  # frozen: no dropout, whatever the policy does
        return self

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = F.interpolate(x, size=self.size, mode="bilinear", align_corners=False)
        with torch.no_grad():
            h = self.dino(pixel_values=(x - self.mean) / self.std).last_hidden_state  # (BN, 1 + hp*wp, C)
        hp, wp = self.size[0] // self.patch, self.size[1] // self.patch
        grid = h[:, 1:].transpose(1, 2).reshape(len(x), -1, hp, wp)
        patches = F.adaptive_avg_pool2d(grid, self.grid).flatten(2).transpose(1, 2)  # (BN, P, C)
        return self.proj(patches), self.proj(h[:, 0])


class DepthTokens(nn.Module):
    """A small CNN over the depth map: (B*N, 1, dh, dw) metres -> (B*N, P, Dd) on the same grid.
    Input: inverse depth (1 / m; 0 = invalid) and the validity mask, so far and missing read apart."""

    def __init__(self, cfg: PolicyConfig, width: int = 32):
        super().__init__()
        self.net = conv_stack(2, [16, width, width])
        self.grid = tuple(cfg.grid)
        self.width = width
        self.max_width = cfg.depth_width

    def forward(self, depth: torch.Tensor) -> torch.Tensor:
        valid = (depth > 0).float()
        inv = torch.where(depth > 0, 1.0 / depth.clamp(min=0.1), torch.zeros_like(depth))
        k = depth.shape[-1] // self.max_width if self.max_width else 1
        if k > 1:  # the nearest surface of each k x k block (max of inverse depth): obstacles survive pooling
            inv, valid = F.max_pool2d(inv, k, ceil_mode=True), F.max_pool2d(valid, k, ceil_mode=True)
        f = F.adaptive_avg_pool2d(self.net(torch.cat([inv, valid], 1)), self.grid)
        return f.flatten(2).transpose(1, 2)


class Block(nn.Module):
    """Pre-norm attention (self or cross) + MLP."""

    def __init__(self, d: int, heads: int, dropout: float = 0.0):
        super().__init__()
        self.nq, self.nkv, self.n2 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))

    def forward(self, q: torch.Tensor, kv: torch.Tensor | None = None, mask: torch.Tensor | None = None) -> torch.Tensor:
        k = self.nq(q) if kv is None else self.nkv(kv)
        q = q + self.attn(self.nq(q), k, k, key_padding_mask=mask, need_weights=False)[0]
        return q + self.mlp(self.n2(q))


class TrackTransformer(nn.Module):
    """TrackTention-style: tracks pool image evidence, talk along time, and write back."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        d = cfg.d_model
        self.embed = nn.Sequential(nn.Linear(32 + 1, d), nn.GELU(), nn.Linear(d, d))  # fourier(xy), visibility
        self.time = nn.Parameter(torch.zeros(cfg.context, d))
        self.read = nn.ModuleList([Block(d, cfg.heads, cfg.dropout) for _ in range(cfg.track_layers)])
        self.temporal = nn.ModuleList([Block(d, cfg.heads, cfg.dropout) for _ in range(cfg.track_layers)])
        self.write = nn.ModuleList([Block(d, cfg.heads, cfg.dropout) for _ in range(cfg.track_layers)])

    def forward(self, img: torch.Tensor, tracks: torch.Tensor, vis: torch.Tensor) -> torch.Tensor:
        # img (B, N, P, D) with position embeddings; tracks (B, N, M, 2) in 0..1; vis (B, N, M)
        B, N, P, D = img.shape
        M = tracks.shape[2]
        s = self.embed(torch.cat([fourier(tracks), vis[..., None].float()], -1)) + self.time[None, :, None]  # (B,N,M,D)
        x = img.reshape(B * N, P, D)
        s = s.reshape(B * N, M, D)
        hidden = ~vis.reshape(B * N, M)
        hidden = hidden & ~hidden.all(1, keepdim=True)  # a frame with no visible track attends to all
        for read, temporal, write in zip(self.read, self.temporal, self.write):
            s = read(s, x)  # tracks <- image tokens of their frame          (BN, M, D)
            s = s.reshape(B, N, M, D).transpose(1, 2).reshape(B * M, N, D)
            s = temporal(s)  # along each track, over the N frames           (BM, N, D)
            s = s.reshape(B, M, N, D).transpose(1, 2).reshape(B * N, M, D)
            x = write(x, s, mask=hidden)  # image tokens <- visible tracks     (BN, P, D)
        return x.reshape(B, N, P, D)


class Policy(nn.Module):
    def __init__(self, cfg: PolicyConfig, backbone: nn.Module | None = None):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        if backbone is not None:
            self.backbone = backbone
        elif cfg.backbone == "cnn":
            self.backbone = CNNPatches(cfg)
        elif cfg.backbone == "dinov2":
            self.backbone = DINOv2Patches(cfg)
        else:
            raise ValueError(f"unknown backbone {cfg.backbone!r} (cnn, dinov2)")
        P = 1 if cfg.cls_only else cfg.grid[0] * cfg.grid[1]
        if cfg.depth:
            self.depth = DepthTokens(cfg)
            self.fuse = nn.Linear(d + self.depth.width, d)  # h = [x ; z] -> D
        gh, gw = cfg.grid
        ys, xs = torch.meshgrid((torch.arange(gh) + 0.5) / gh, (torch.arange(gw) + 0.5) / gw, indexing="ij")
        self.register_buffer("patch_xy", torch.stack([xs, ys], -1).reshape(-1, 2), persistent=False)  # (P, 2)
        self.patch_pos = nn.Linear(32, d)
        self.frame_pos = nn.Parameter(torch.zeros(cfg.context, d))
        if cfg.tracks and not cfg.cls_only:
            self.tracker = TrackTransformer(cfg)
        self.pos_mlp = nn.Sequential(nn.Linear(2, d), nn.GELU(), nn.Linear(d, d))  # shared: trajectory and target
        self.kind = nn.Parameter(torch.zeros(3, d))  # image, trajectory, target token types
        self.blocks = nn.ModuleList([Block(d, cfg.heads, cfg.dropout) for _ in range(cfg.global_layers)])
        self.norm = nn.LayerNorm(d)
        self.arrival_head = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, 1))
        self.waypoint_head = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, 2 * cfg.horizon))
        if cfg.prior == "velocity":  # start at constant velocity exactly: the head learns what differs
            nn.init.zeros_(self.waypoint_head[-1].weight), nn.init.zeros_(self.waypoint_head[-1].bias)
        self.tokens_per_frame = P

    def forward(self, images: torch.Tensor, past: torch.Tensor, target: torch.Tensor,
                depth: torch.Tensor | None = None, tracks: torch.Tensor | None = None,
                vis: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """images (B, N, 3, h, w) 0..1; past (B, N, 2) m; target (B, 2) m; depth (B, N, 1, dh, dw) m;
        tracks (B, N, M, 2) 0..1, vis (B, N, M). Returns waypoints (B, H, 2) m, arrival logits (B,)."""
        cfg = self.cfg
        B, N = images.shape[:2]
        patches, cls = self.backbone(images.flatten(0, 1))  # (BN, P, D), (BN, D)
        if cfg.cls_only:
            x = cls[:, None]  # (BN, 1, D)
        else:
            x = patches
            if cfg.depth:
                x = self.fuse(torch.cat([x, self.depth(depth.flatten(0, 1))], -1))  # (BN, P, D)
            x = x + self.patch_pos(fourier(self.patch_xy))[None]
        x = x.reshape(B, N, self.tokens_per_frame, -1) + self.frame_pos[None, :, None]  # (B, N, P, D)
        if cfg.tracks and not cfg.cls_only:
            x = self.tracker(x, tracks, vis)
        img = x.flatten(1, 2) + self.kind[0]  # (B, N*P, D)
        traj = self.pos_mlp(past / cfg.pos_scale_m) + self.frame_pos[None] + self.kind[1]  # (B, N, D)
        goal = self.pos_mlp(target[:, None] / cfg.pos_scale_m) + self.kind[2]  # (B, 1, D)
        h = torch.cat([img, traj, goal], 1)
        for blk in self.blocks:
            h = blk(h)
        g = self.norm(h[:, -1])  # the updated target token (B, D)
        wp = self.waypoint_head(g).view(B, cfg.horizon, 2) * cfg.pos_scale_m  # (B, H, 2)
        if cfg.prior == "velocity":
            k = torch.arange(1, cfg.horizon + 1, device=wp.device, dtype=wp.dtype)
            wp = wp + k[None, :, None] * (past[:, -1] - past[:, -2])[:, None]
        return wp, self.arrival_head(g).squeeze(-1)


@dataclass
class LossWeights:
    waypoints: float = 1.0
    arrived: float = 1.0
    direction: float = 10.0


def policy_loss(wp: torch.Tensor, arrival_logit: torch.Tensor, future: torch.Tensor, arrived: torch.Tensor,
                w: LossWeights = LossWeights(), pos_scale_m: float = 5.0) -> dict[str, torch.Tensor]:
    """L_wp (L1 on waypoints / pos_scale) + w_a * BCE(arrival) + w_d * L_dir, where L_dir is
    1 - cos between predicted and true waypoint vectors (from the current position), over the
    steps whose true waypoint is at least 0.1 m away (a standing walker has no direction)."""
    l_wp = F.l1_loss(wp / pos_scale_m, future / pos_scale_m)
    l_arr = F.binary_cross_entropy_with_logits(arrival_logit, arrived)
    moving = future.norm(dim=-1) > 0.1
    cos = F.cosine_similarity(wp, future, dim=-1, eps=1e-6)
    l_dir = ((1 - cos) * moving).sum() / moving.sum().clamp(min=1)
    total = w.waypoints * l_wp + w.arrived * l_arr + w.direction * l_dir
    return {"loss": total, "wp": l_wp, "arrived": l_arr, "dir": l_dir}
