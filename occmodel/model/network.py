"""The occupancy network of Sze & Kunze: a generative sparse completion U-Net, then a semantic U-Net.

Read top to bottom, the layers are (L = len(enc_channels) levels, c_l = enc_channels[l]):

Completion U-Net
  stem      SubM3(in, c0) BN ReLU
  encoder   level l:  [Conv3d k2 stride step_l  BN ReLU]  (l > 0)
                      SubM3 BN ReLU SubM3 BN ReLU SE
            step_l = (2,2,2) while the z stride stays <= max_z_stride (16 z cells: z strides 1,2,4,8),
            then (2,2,1) (anisotropic: z is not halved any more)
  dilation  (bottleneck_dilation) add every 3x3x3 neighbour of each bottleneck site (zero features),
            SubM3 BN ReLU: spreads features one coarse cell outwards, so completion can reach
            structure in coarse cells the scan never hit (a generative 3x3x3 convolution; on the
            synthetic set it lifts the share of reachable GT voxels from ~0.9 to ~1.0)
  decoder   level l = L-1 .. 1 (coarse to fine), producing stride s_{l-1}:
                      GenerativeConvTranspose3d k2 stride step_l  BN ReLU SE   (all children of every site)
                      + skip (union add) from encoder level l-1
                      SubM3 BN ReLU
                      occupancy classifier SubM1(c, 1) -> logit; prune logit <= 0
                      (training: the level's target voxels are always kept = teacher forcing)
Semantic U-Net (MinkUNet-like, on the completed stride-1 tensor, k_l = sem_channels[l], bottleneck k_{L-1})
  stem      SubM3(c0, k0) BN ReLU
  encoder   level l > 0: Conv3d k2 stride step_l BN ReLU, SubM3 BN ReLU
  decoder   level l = L-1 .. 1: ConvTranspose3d k2 (onto encoder level l-1's coordinates) BN ReLU,
            + encoder level l-1 (add: half the weights of a concat, keeps the checkpoint < 20 MB),
            SubM3(k, k) BN ReLU
  head      SubM1(k0, 18): logits of all 18 classes, free included, so it can overrule completion.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Callable

import torch
from torch import nn

from occmodel.classes import NUM_CLASSES
from occmodel.geometry import GRID_SHAPE
from occmodel.model.fusion import BASE_CHANNELS, CHANNELS, FRONT_ONLY, TinyImageEncoder, input_channels
from occmodel.sparse import SparseTensor
from occmodel.sparse import functional as spf
from occmodel.sparse import nn as spnn
from occmodel.sparse.fold import fold_into, folded_copy

LOSSES = ("cb", "ce", "focal")
IMAGE_ENCODER_CHANNELS = (8, 16, 32)


@dataclass
class ModelConfig:
    """Architecture and the ablation switches (stored in every checkpoint's JSON)."""

    in_channels: int = BASE_CHANNELS
    enc_channels: list[int] = field(default_factory=lambda: [16, 32, 64, 128])
    sem_channels: list[int] = field(default_factory=lambda: [32, 48, 96, 256])
    max_z_stride: int = 8
    use_se: bool = True
    bottleneck_dilation: bool = True
    loss: str = "cb"  # cb | ce | focal
    lam: float = 0.5  # weight of the semantic loss
    cb_beta: float = 0.9
    focal_gamma: float = 2.0
    image_features: bool = False
    # Input setting (what the fusion feeds the network): the paper's CAM_FRONT only, or several cameras;
    # 1 LiDAR sweep, or the keyframe plus its previous sweeps-1. Checkpoints without these keys are
    # front-only single-sweep models (all checkpoints written before these switches existed).
    cameras: list[str] = field(default_factory=lambda: list(FRONT_ONLY))
    sweeps: int = 1
    # Full-resolution (stride 1) layers, the bulk of the cost (they run on the completed volume, not on the
    # input): kernel of the completion decoder's finest convolution and of the semantic U-Net's stride-1
    # convolutions (stem and last decoder conv); 1 = pointwise, the neighbourhood then comes from the coarser
    # levels. fine_se: squeeze-excite after the finest generative upsampling (with use_se). The defaults are
    # the paper's network (every checkpoint written before these switches existed).
    dec_fine_kernel: int = 3
    sem_fine_kernel: int = 3
    fine_se: bool = True

    def __post_init__(self) -> None:
        self.cameras = [str(c) for c in self.cameras]
        unknown = [c for c in self.cameras if c not in CHANNELS]
        if unknown or not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras {self.cameras}: expected distinct names from {', '.join(CHANNELS)}")
        if int(self.sweeps) < 1:
            raise ValueError(f"sweeps must be >= 1 (got {self.sweeps})")
        self.sweeps = int(self.sweeps)
        if self.in_channels != input_channels(self.cameras, self.sweeps):
            raise ValueError(
                f"in_channels {self.in_channels} does not match the input setting (cameras {self.cameras}, "
                f"sweeps {self.sweeps}: {input_channels(self.cameras, self.sweeps)} channels)"
            )
        if self.image_features and tuple(self.cameras) != FRONT_ONLY:
            raise ValueError("image features are only defined for the front-only input (cameras CAM_FRONT)")
        if self.loss not in LOSSES:
            raise ValueError(f"unknown loss {self.loss!r}; expected one of: {', '.join(LOSSES)}")
        if len(self.enc_channels) != len(self.sem_channels) or len(self.enc_channels) < 2:
            raise ValueError(
                f"enc_channels {self.enc_channels} and sem_channels {self.sem_channels} must have the same "
                "length (>= 2): both U-Nets use the same strides"
            )
        self.enc_channels = [int(c) for c in self.enc_channels]
        self.sem_channels = [int(c) for c in self.sem_channels]
        for name in ("dec_fine_kernel", "sem_fine_kernel"):
            if getattr(self, name) not in (1, 3):
                raise ValueError(f"{name} must be 1 or 3 (got {getattr(self, name)})")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def for_input(cls, cameras=FRONT_ONLY, sweeps: int = 1, **kw) -> "ModelConfig":
        """A config whose ``in_channels`` follows from the input setting."""
        return cls(in_channels=input_channels(cameras, sweeps), cameras=list(cameras), sweeps=sweeps, **kw)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown model config keys {unknown}; this occmodel knows {sorted(known)}")
        return cls(**d)

    @property
    def input_channels(self) -> int:
        """Channels of the fused input: 4 base features, plus the image encoder's when switched on."""
        return self.in_channels + (sum(IMAGE_ENCODER_CHANNELS) if self.image_features else 0)

    def steps(self) -> list[tuple[int, int, int]]:
        """Downsampling step of each level l >= 1 (see the module docstring)."""
        out, z = [], 1
        for _ in range(1, len(self.enc_channels)):
            if z * 2 <= self.max_z_stride:
                out.append((2, 2, 2))
                z *= 2
            else:
                out.append((2, 2, 1))
        return out

    def strides(self) -> list[tuple[int, int, int]]:
        """Tensor stride of each level, finest first."""
        s = [(1, 1, 1)]
        for st in self.steps():
            s.append(tuple(a * b for a, b in zip(s[-1], st)))
        return s


# Named architectures (``occmodel train --arch``): field values over the ModelConfig defaults.
# paper: the paper-shaped network (the defaults; the bundled 360-degree model); fast: the speed study's
# pick (docs/speed-study.md): half the channels, a pointwise semantic U-Net at stride 1, no SE after the
# finest upsampling.
ARCHS: dict[str, dict] = {
    "paper": {},
    "fast": {"enc_channels": [8, 16, 32, 64], "sem_channels": [16, 24, 48, 128], "sem_fine_kernel": 1,
             "fine_se": False},
}


def _bn_relu(c: int) -> list[nn.Module]:
    return [spnn.BatchNorm(c), spnn.ReLU()]


def _enc_block(c: int, use_se: bool) -> nn.Sequential:
    layers = [spnn.SubMConv3d(c, c, 3), *_bn_relu(c), spnn.SubMConv3d(c, c, 3), *_bn_relu(c)]
    if use_se:
        layers.append(spnn.SqueezeExcite(c, reduction=4))
    return nn.Sequential(*layers)


@dataclass
class LevelOutput:
    """One completion decoder level: the generated tensor (before pruning), its logits, what was kept."""

    stride: tuple[int, int, int]
    tensor: SparseTensor
    logits: torch.Tensor  # (M,)
    kept: torch.Tensor  # (M,) bool


@dataclass
class NetworkOutput:
    completed: SparseTensor  # stride-1 voxels that survived the last pruning
    semantic_logits: torch.Tensor  # (N, 18) on completed.coords
    levels: list[LevelOutput]  # coarse to fine


def dilate(x: SparseTensor, grid=GRID_SHAPE) -> SparseTensor:
    """``x`` plus every 3x3x3 neighbour site (at x's stride) inside the grid, with zero features."""
    return spf.dilate(x, bounds=grid)


class CompletionUNet(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c = cfg.enc_channels
        steps = cfg.steps()
        self.strides = cfg.strides()
        self.stem = nn.Sequential(spnn.SubMConv3d(cfg.input_channels, c[0], 3), *_bn_relu(c[0]))
        self.down = nn.ModuleList(
            nn.Sequential(spnn.Conv3d(c[l - 1], c[l], kernel_size=2, stride=steps[l - 1]), *_bn_relu(c[l]))
            for l in range(1, len(c))
        )
        self.enc = nn.ModuleList(_enc_block(ch, cfg.use_se) for ch in c)
        self.dilation = (
            nn.Sequential(spnn.SubMConv3d(c[-1], c[-1], 3), *_bn_relu(c[-1])) if cfg.bottleneck_dilation else None
        )
        ups, decs, clss = [], [], []
        for l in range(len(c) - 1, 0, -1):  # coarse to fine
            up = [spnn.GenerativeConvTranspose3d(c[l], c[l - 1], kernel_size=2, stride=steps[l - 1]), *_bn_relu(c[l - 1])]
            if cfg.use_se and (l > 1 or cfg.fine_se):
                up.append(spnn.SqueezeExcite(c[l - 1], reduction=4))
            ups.append(nn.Sequential(*up))
            k = cfg.dec_fine_kernel if l == 1 else 3
            decs.append(nn.Sequential(spnn.SubMConv3d(c[l - 1], c[l - 1], k), *_bn_relu(c[l - 1])))
            clss.append(spnn.SubMConv3d(c[l - 1], 1, kernel_size=1, bias=True))
        self.up, self.dec, self.cls = nn.ModuleList(ups), nn.ModuleList(decs), nn.ModuleList(clss)
        self.prune = spnn.Prune()

    @property
    def depth(self) -> int:
        return len(self.up)

    def forward(self, x: SparseTensor, target_coords: torch.Tensor | None = None):
        x = self.enc[0](self.stem(x))
        skips = [x]
        for down, enc in zip(self.down, self.enc[1:]):
            x = enc(down(x))
            skips.append(x)
        y = skips[-1]
        if self.dilation is not None and len(y):
            y = self.dilation(dilate(y))
        levels: list[LevelOutput] = []
        for i, (up, dec, cls) in enumerate(zip(self.up, self.dec, self.cls)):
            l = len(skips) - 1 - i  # decoding from level l to level l-1
            y = dec(spf.add(up(y), skips[l - 1]))
            logits = cls(y).feats[:, 0]
            kept = logits > 0
            if target_coords is not None:
                kept = kept | spf.target_lookup(y, target_coords)  # teacher forcing
            levels.append(LevelOutput(self.strides[l - 1], y, logits, kept))
            y = self.prune(y, kept)
        return y, levels


class SemanticUNet(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        k, c0 = cfg.sem_channels, cfg.enc_channels[0]
        steps = cfg.steps()
        fk = cfg.sem_fine_kernel
        self.stem = nn.Sequential(spnn.SubMConv3d(c0, k[0], fk), *_bn_relu(k[0]))
        self.enc = nn.ModuleList(
            nn.Sequential(
                spnn.Conv3d(k[l - 1], k[l], kernel_size=2, stride=steps[l - 1]), *_bn_relu(k[l]),
                spnn.SubMConv3d(k[l], k[l], 3), *_bn_relu(k[l]),
            )
            for l in range(1, len(k))
        )
        self.up = nn.ModuleList(spnn.ConvTranspose3d(k[l], k[l - 1], kernel_size=2, stride=steps[l - 1])
                                for l in range(len(k) - 1, 0, -1))
        self.up_post = nn.ModuleList(nn.Sequential(*_bn_relu(k[l - 1])) for l in range(len(k) - 1, 0, -1))
        self.dec = nn.ModuleList(
            nn.Sequential(spnn.SubMConv3d(k[l - 1], k[l - 1], fk if l == 1 else 3), *_bn_relu(k[l - 1]))
            for l in range(len(k) - 1, 0, -1)
        )
        self.head = spnn.SubMConv3d(k[0], NUM_CLASSES, kernel_size=1, bias=True)

    def forward(self, x: SparseTensor) -> torch.Tensor:
        x = self.stem(x)
        skips = [x]
        for enc in self.enc:
            x = enc(x)
            skips.append(x)
        y = skips[-1]
        for i, (up, post, dec) in enumerate(zip(self.up, self.up_post, self.dec)):
            skip = skips[len(skips) - 2 - i]
            y = dec(spf.add(post(up(y, skip)), skip))  # same coordinate set: a plain sum
        return self.head(y).feats


class OccupancyNet(nn.Module):
    """Completion U-Net + semantic U-Net; ``forward(x, target_coords=None) -> NetworkOutput``.

    ``target_coords`` (M,4) long [b,x,y,z]: GT occupied voxels, given in training only (teacher forcing).
    """

    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        self.cfg = cfg or ModelConfig()
        self.completion = CompletionUNet(self.cfg)
        self.semantic = SemanticUNet(self.cfg)
        # optional 2D features (paper's ablation): a fixed, untrained encoder whose weights travel in the
        # checkpoint so that training and inference sample the same features
        self.image_encoder = TinyImageEncoder(IMAGE_ENCODER_CHANNELS) if self.cfg.image_features else None
        if self.image_encoder is not None:
            self.image_encoder.requires_grad_(False)

    @property
    def decoder_depth(self) -> int:
        return self.completion.depth

    def for_inference(self) -> "OccupancyNet":
        """An eval-mode copy with every BatchNorm folded into the convolution before it
        (:mod:`occmodel.sparse.fold`): the same outputs up to rounding, fewer passes over the features."""
        net = folded_copy(self)
        for up, post in zip(net.semantic.up, net.semantic.up_post):  # the conv and its BN sit in two containers
            fold_into(up, post[0])
            post[0], post[1] = nn.Identity(), spnn.ReLU(inplace=True)
        return net

    def forward(self, x: SparseTensor, target_coords: torch.Tensor | None = None,
                on_stage: Callable[[str], None] | None = None) -> NetworkOutput:
        """``on_stage(name)`` is called when a stage is done ("completion", then "semantic"), for timing
        (the predictor synchronises the device there). Without completed sites the semantic U-Net does
        not run and its logits are (0, 18)."""
        completed, levels = self.completion(x, target_coords)
        if on_stage is not None:
            on_stage("completion")
        if len(completed) == 0:
            logits = completed.feats.new_zeros((0, NUM_CLASSES))
        else:
            logits = self.semantic(completed)
        if on_stage is not None:
            on_stage("semantic")
        return NetworkOutput(completed, logits, levels)
