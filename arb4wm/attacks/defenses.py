"""Input defenses applied to the frame the agent sees (paper §4.7), naive and adaptive.

- ``jpeg`` (quality, default 75): JPEG encode/decode of the uint8 frame. Not differentiable:
  adaptive attacks use BPDA (identity backward, Athalye et al. 2018).
- ``median`` (kernel, default 3): median filter with reflect padding. Its gradient is sparse (one
  pixel per window) and zero almost everywhere else: adaptive attacks use BPDA as for JPEG.
- ``noise`` (sigma, default 0.05): additive Gaussian noise, clipped to [0, 1]. Random:
  adaptive attacks use EOT, averaging the objective over ``eot_samples`` (default 8) draws.

The paper gives no defense parameters; these defaults are the common choices in the
input-transformation literature (Guo et al. 2018; Xu et al. 2018) and are parameters everywhere.
"""
from __future__ import annotations

import io
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

DEFAULTS = {"jpeg": {"quality": 75}, "median": {"kernel": 3}, "noise": {"sigma": 0.05}}
EOT_SAMPLES = 8


def jpeg(x: torch.Tensor, quality: int = 75) -> torch.Tensor:
    """JPEG round trip of float images (B, 3, H, W) in [0, 1]."""
    from PIL import Image

    arr = (x.detach().clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()
    out = np.empty_like(arr)
    for i, img in enumerate(arr):
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="JPEG", quality=int(quality))
        buf.seek(0)
        out[i] = np.asarray(Image.open(buf).convert("RGB"))
    return torch.as_tensor(out, device=x.device).permute(0, 3, 1, 2).to(x.dtype) / 255.0


def median(x: torch.Tensor, kernel: int = 3) -> torch.Tensor:
    """Per-channel median filter of (B, C, H, W) with reflect padding."""
    b, c, h, w = x.shape
    pad = kernel // 2
    xp = F.pad(x, (pad, pad, pad, pad), mode="reflect")
    patches = F.unfold(xp, kernel)  # (B, C*k*k, H*W)
    patches = patches.reshape(b, c, kernel * kernel, h * w)
    return patches.median(dim=2).values.reshape(b, c, h, w)


def gaussian_noise(x: torch.Tensor, sigma: float = 0.05,
                   generator: torch.Generator | None = None) -> torch.Tensor:
    from ..agents.nets import randn

    noise = randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
    return torch.clamp(x + sigma * noise, 0.0, 1.0)


@dataclass
class Defense:
    """A named defense with its parameters. ``apply`` is what the agent sees; ``surrogate`` is
    what an adaptive attack differentiates (BPDA for jpeg/median, the noisy frame for EOT)."""

    name: str
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.name not in DEFAULTS:
            raise ValueError(f"unknown defense {self.name!r}; valid defenses: "
                             f"{', '.join(DEFAULTS)} (or None)")
        unknown = set(self.params) - set(DEFAULTS[self.name])
        if unknown:
            raise ValueError(f"unknown parameter(s) {sorted(unknown)} for defense {self.name!r}; "
                             f"valid: {sorted(DEFAULTS[self.name])}")
        self.params = {**DEFAULTS[self.name], **self.params}
        if self.name == "jpeg" and not 1 <= self.params["quality"] <= 95:
            raise ValueError(f"jpeg quality {self.params['quality']} outside [1, 95]")
        if self.name == "median" and (self.params["kernel"] < 1 or self.params["kernel"] % 2 == 0):
            raise ValueError(f"median kernel {self.params['kernel']} must be odd and >= 1")
        if self.name == "noise" and self.params["sigma"] < 0:
            raise ValueError(f"noise sigma {self.params['sigma']} must be >= 0")

    @property
    def random(self) -> bool:
        return self.name == "noise"

    def apply(self, x: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        if self.name == "jpeg":
            return jpeg(x, self.params["quality"])
        if self.name == "median":
            return median(x, self.params["kernel"])
        return gaussian_noise(x, self.params["sigma"], generator)

    def surrogate(self, x: torch.Tensor, generator: torch.Generator | None = None):
        if self.random:
            return self.apply(x, generator)  # differentiable; EOT averages over draws
        return x + (self.apply(x) - x).detach()  # BPDA: forward = defense, backward = identity


def make_defense(name: str | None, **params) -> Defense | None:
    return None if name in (None, "none") else Defense(name, params)
