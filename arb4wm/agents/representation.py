"""The four representation variants (``docs/design/agents.md`` §4): each adds only its own
loss terms.

Every variant sees the replayed observations ``obs`` (M, 3, 64, 64) with M = B*T, the encoder
embedding ``embed`` (M, E) and the world-model feature ``feat`` (M, F) = [z, h] of the same steps.
"""
from __future__ import annotations

import copy

import torch
import torch.nn as nn
import torch.nn.functional as F

from .nets import Decoder, init_weights


class Representation(nn.Module):
    """Base: no extra terms. ``augment`` may enlarge the batch (Dreamer-Pro's two views)."""

    terms: tuple[str, ...] = ()
    views = 1

    def augment(self, obs: torch.Tensor) -> torch.Tensor:
        return obs  # (B, T, 3, 64, 64)

    def losses(self, obs, embed, feat, z_flat, h, updates: int) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def after_update(self, encoder: nn.Module) -> None:
        pass


class Reconstruction(Representation):
    """Dreamer: conv decoder from (z, h) to the image; MSE summed over pixels."""

    terms = ("decoder",)

    def __init__(self, p, feat_dim, embed_dim, stoch_flat):
        super().__init__()
        self.decoder = Decoder(p.deter, stoch_flat, p.cnn_depth, p.units, p.blocks,
                               out=p.decoder_out)
        self.scale = p.decoder_scale

    def losses(self, obs, embed, feat, z_flat, h, updates):
        recon = self.decoder(z_flat, h)  # (M, 3, 64, 64)
        return {"decoder": self.scale * (recon - obs).pow(2).sum((1, 2, 3)).mean()}


class BarlowTwins(Representation):
    """R2-Dreamer: projected feature vs the detached embedding, Barlow Twins redundancy reduction."""

    terms = ("barlow",)

    def __init__(self, p, feat_dim, embed_dim, stoch_flat):
        super().__init__()
        self.projector = nn.Linear(feat_dim, embed_dim, bias=False)
        init_weights(self)
        self.scale, self.offdiag = p.barlow_scale, p.barlow_offdiag

    def losses(self, obs, embed, feat, z_flat, h, updates):
        a = self.projector(feat)  # (M, E)
        b = embed.detach()  # (M, E)
        a = (a - a.mean(0)) / (a.std(0) + 1e-5)
        b = (b - b.mean(0)) / (b.std(0) + 1e-5)
        c = a.T @ b / a.shape[0]  # (E, E) cross-correlation
        diag = torch.diagonal(c)
        on = (diag - 1).pow(2).sum()
        off = c.pow(2).sum() - diag.pow(2).sum()
        return {"barlow": self.scale * (on + self.offdiag * off)}


class InfoNCE(Representation):
    """Dreamer-InfoNCE: logits = projected feature . detached embedding over the batch."""

    terms = ("infonce",)

    def __init__(self, p, feat_dim, embed_dim, stoch_flat):
        super().__init__()
        self.projector = nn.Linear(feat_dim, embed_dim, bias=False)
        init_weights(self)
        self.scale = p.infonce_scale

    def losses(self, obs, embed, feat, z_flat, h, updates):
        logits = self.projector(feat) @ embed.detach().T  # (M, M), temperature 1
        labels = torch.arange(logits.shape[0], device=logits.device)
        return {"infonce": self.scale * F.cross_entropy(logits, labels)}


@torch.no_grad()
def sinkhorn(scores: torch.Tensor, eps: float, iters: int) -> torch.Tensor:
    """Balanced soft assignments (SwAV) of (N, P) scores; rows sum to 1."""
    q = torch.exp((scores - scores.max()) / eps).T  # (P, N)
    q /= q.sum()
    p, n = q.shape
    for _ in range(iters):
        q /= q.sum(1, keepdim=True)
        q /= p
        q /= q.sum(0, keepdim=True)
        q /= n
    return (q * n).T  # (N, P)


class Prototypes(Representation):
    """Dreamer-Pro: prototypes with Sinkhorn targets from an EMA encoder, on two shifted views.

    swav: each view's embedding predicts the other view's assignment; temp: the world-model feature
    predicts its own view's assignment; norm: keeps the raw projections near unit length (our
    reading of the reference's ``norm`` term, which regularises the projection norms before they
    are L2-normalised).
    """

    terms = ("swav", "temp", "norm")
    views = 2

    def __init__(self, p, feat_dim, embed_dim, stoch_flat):
        super().__init__()
        self.p = p
        self.prototypes = nn.Parameter(F.normalize(torch.randn(p.proto_count, p.proto_dim), dim=1))
        self.obs_proj = nn.Linear(embed_dim, p.proto_dim)
        self.feat_proj = nn.Linear(feat_dim, p.proto_dim)
        init_weights(self.obs_proj)
        init_weights(self.feat_proj)
        self.ema_encoder = None  # a frozen copy of the online encoder, set by bind_encoder
        self.ema_obs_proj = copy.deepcopy(self.obs_proj).requires_grad_(False)

    def augment(self, obs):
        # obs (B, T, 3, 64, 64) -> (2B, T, 3, 64, 64): two random shifts, same shift over time
        b, t = obs.shape[:2]
        pad = self.p.proto_shift
        views = obs.repeat(2, 1, 1, 1, 1)
        padded = F.pad(views.flatten(0, 1), (pad,) * 4, mode="replicate")
        padded = padded.reshape(2 * b, t, 3, 64 + 2 * pad, 64 + 2 * pad)
        shifts = torch.randint(0, 2 * pad + 1, (2 * b, 2), device=obs.device)
        out = torch.stack([padded[i, :, :, dy:dy + 64, dx:dx + 64]
                           for i, (dy, dx) in enumerate(shifts.tolist())])
        return out

    def bind_encoder(self, encoder: nn.Module) -> None:
        self.ema_encoder = copy.deepcopy(encoder).requires_grad_(False)

    def losses(self, obs, embed, feat, z_flat, h, updates):
        p = self.p
        with torch.no_grad():
            self.prototypes.data = F.normalize(self.prototypes.data, dim=1)
        protos = self.prototypes if updates >= p.proto_freeze_updates else self.prototypes.detach()
        raw_obs = self.obs_proj(embed)  # (2N, d)
        raw_feat = self.feat_proj(feat)  # (2N, d)
        obs_scores = F.normalize(raw_obs, dim=1) @ protos.T  # (2N, P)
        feat_scores = F.normalize(raw_feat, dim=1) @ protos.T  # (2N, P)
        with torch.no_grad():
            ema = F.normalize(self.ema_obs_proj(self.ema_encoder(obs)), dim=1)
            targets = sinkhorn(ema @ protos.T, p.sinkhorn_eps, p.sinkhorn_iters)  # (2N, P)
        n = obs_scores.shape[0] // 2
        swapped = torch.cat([targets[n:], targets[:n]])  # the other view's assignment
        logp_obs = (obs_scores / p.proto_temperature).log_softmax(-1)
        logp_feat = (feat_scores / p.proto_temperature).log_softmax(-1)
        swav = -(swapped * logp_obs).sum(-1).mean()
        temp = -(targets * logp_feat).sum(-1).mean()
        norm = ((raw_obs.norm(dim=1) - 1).pow(2).mean() + (raw_feat.norm(dim=1) - 1).pow(2).mean())
        return {"swav": p.swav_scale * swav, "temp": p.temp_scale * temp,
                "norm": p.norm_scale * norm}

    @torch.no_grad()
    def after_update(self, encoder: nn.Module) -> None:
        f = self.p.proto_ema
        for ema, online in ((self.ema_encoder, encoder), (self.ema_obs_proj, self.obs_proj)):
            for pe, po in zip(ema.parameters(), online.parameters()):
                pe.lerp_(po, f)


VARIANTS: dict[str, type[Representation]] = {
    "dreamer": Reconstruction,
    "r2dreamer": BarlowTwins,
    "infonce": InfoNCE,
    "dreamerpro": Prototypes,
}
