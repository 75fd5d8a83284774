"""Network pieces of the world model and the actor-critic (``docs/design/agents.md`` §1-§3).

Shape legend used in comments: B batch, T time, S stochastic groups, K classes per group,
D deter, H hidden, E embedding (64 * depth / 16 * 4 * 4), F feature = S*K + D, A action dim,
N number of two-hot bins.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


def init_weights(module: nn.Module) -> None:
    """Truncated normal, std 1.1368 * sqrt(1 / fan_in), cut at +-2 std; biases 0 (§3)."""
    for m in module.modules():
        if isinstance(m, (nn.Linear, nn.Conv2d, BlockLinear)):
            w = m.weight
            fan_in = w[0].numel() if not isinstance(m, BlockLinear) else w.shape[1]
            std = 1.1368 * math.sqrt(1.0 / fan_in)
            nn.init.trunc_normal_(w, 0.0, std, -2 * std, 2 * std)
            if getattr(m, "bias", None) is not None:
                nn.init.zeros_(m.bias)


class RMSNorm(nn.Module):
    """RMSNorm over the last dim (or the channel dim of a (B, C, H, W) map), eps 1e-4."""

    def __init__(self, dim: int, eps: float = 1e-4, channels_first: bool = False):
        super().__init__()
        self.scale = nn.Parameter(torch.ones(dim))
        self.eps = eps
        self.channels_first = channels_first

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.channels_first:
            x = x.permute(0, 2, 3, 1)
        y = x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.scale
        return y.permute(0, 3, 1, 2) if self.channels_first else y


# Row-count invariance. The CPU matrix kernels (MKL/oneDNN sgemm) round a row's dot products
# differently depending on how many rows the call has: a row of a 1-, 5- or 20-row batch differs
# from the same row in a 24-row batch by ~1e-6 (and its input gradient too), and an attack can
# amplify that into a different episode, so an episode's score depended on the other seeds in
# its cell (issue 26). Measured on this project's CPU machines, a row's result is the same in
# every call whose row count is a multiple of 16, wherever the row sits: the dense layers pad
# their rows to the next multiple of ROW_BLOCK (zero rows, sliced off; the 1024-row training
# batches are already multiples). Convolutions were measured row-invariant as they are.
ROW_BLOCK = 16
# Elementwise kernels (exp, log, tanh, sigmoid, and the fused multiply-adds of their backward)
# run vectorised over the tensor's elements in chunks of 16 (AVX2) or 32 (AVX-512), and the
# elements left over at the end take a scalar path that rounds differently: on a (B, A) policy
# head a row's std, KL and input gradient depended on how many rows shared the call (measured:
# a zoo victim's policy-divergence gradient, 1 row alone vs the same row among 70). The heads'
# elementwise functions run through :func:`rowwise`, on rows padded to a multiple of
# LANE_BLOCK, so every element takes the vectorised path.
LANE_BLOCK = 64


def rowwise(fn, *xs: torch.Tensor):
    """``fn(*xs)`` for an elementwise ``fn`` of (.., D) tensors with the same leading dims,
    computed on their rows padded (with ones, sliced off after) to a multiple of LANE_BLOCK so
    that a row's result does not depend on how many rows there are. Returns what ``fn`` does
    (a tensor or a tuple of them), shaped like the inputs' leading dims."""
    lead = xs[0].shape[:-1]
    flat = [x.reshape(-1, x.shape[-1]) for x in xs]
    m = flat[0].shape[0]
    pad = -m % LANE_BLOCK
    if pad:
        flat = [torch.cat([f, f.new_ones((pad, f.shape[-1]))]) for f in flat]
    out = fn(*flat)

    def back(y):
        return y[:m].reshape(*lead, *y.shape[1:])

    return tuple(back(y) for y in out) if isinstance(out, tuple) else back(out)


def _padded(x: torch.Tensor) -> tuple[torch.Tensor, int]:
    """x (M, ..) padded with zero rows to a multiple of ROW_BLOCK; returns it and M."""
    m = x.shape[0]
    pad = -m % ROW_BLOCK
    if pad:
        x = torch.cat([x, x.new_zeros((pad, *x.shape[1:]))])
    return x, m


class Linear(nn.Linear):
    """``nn.Linear`` (same parameters and state-dict keys) whose rows do not depend on how
    many rows share the call (see ``ROW_BLOCK``)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-1]
        rows, m = _padded(x.reshape(-1, x.shape[-1]))
        return F.linear(rows, self.weight, self.bias)[:m].reshape(*lead, -1)


class BlockLinear(nn.Module):
    """Block-diagonal linear: G independent (in/G -> out/G) maps on a (.., G*in/G) input."""

    def __init__(self, inp: int, out: int, groups: int, bias: bool = True):
        super().__init__()
        assert inp % groups == 0 and out % groups == 0, (inp, out, groups)
        self.groups = groups
        self.weight = nn.Parameter(torch.empty(groups, inp // groups, out // groups))
        self.bias = nn.Parameter(torch.zeros(out)) if bias else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-1]
        x, m = _padded(x.reshape(-1, self.groups, x.shape[-1] // self.groups))  # (M', G, in/G)
        y = torch.einsum("mgi,gio->mgo", x, self.weight)[:m].reshape(*lead, -1)  # (.., out)
        return y + self.bias if self.bias is not None else y


def dense(inp: int, out: int) -> nn.Sequential:
    """Linear -> RMSNorm -> SiLU."""
    return nn.Sequential(Linear(inp, out), RMSNorm(out), nn.SiLU())


class MLP(nn.Module):
    """``layers`` x dense(units), then a linear output (zero-initialised when ``zero_out``)."""

    def __init__(self, inp: int, units: int, layers: int, out: int, zero_out: bool = False):
        super().__init__()
        body = []
        for i in range(layers):
            body.append(dense(inp if i == 0 else units, units))
        self.body = nn.Sequential(*body)
        self.out = Linear(units, out)
        init_weights(self)
        if zero_out:
            nn.init.zeros_(self.out.weight)
            nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.body(x))


class Encoder(nn.Module):
    """4 x [conv 5x5 s1 same -> maxpool 2 -> RMSNorm(channels) -> SiLU]; 64 -> 4; flatten (§2)."""

    def __init__(self, depth: int):
        super().__init__()
        chans = [3] + [depth * m for m in (2, 3, 4, 4)]
        layers = []
        for cin, cout in zip(chans[:-1], chans[1:]):
            layers += [nn.Conv2d(cin, cout, 5, padding=2), nn.MaxPool2d(2),
                       RMSNorm(cout, channels_first=True), nn.SiLU()]
        self.net = nn.Sequential(*layers)
        self.out_dim = chans[-1] * 4 * 4
        init_weights(self)
        # channels-last convolutions are ~1.7x faster on CPU (oneDNN); also fine on CUDA
        self.to(memory_format=torch.channels_last)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        # image (M, 3, 64, 64) floats in [0, 1]
        x = (image - 0.5).contiguous(memory_format=torch.channels_last)
        return self.net(x).flatten(1)  # (M, E)


# the decoder's last step: R2-Dreamer's sigmoid, or the linear output + 0.5 the zoo's tiny
# victims were trained with (presets.py, ``decoder_out``)
DECODER_OUTS = ("sigmoid", "offset")


class Decoder(nn.Module):
    """(z, h) -> image: block-linear of h + MLP of z to 4x4 maps, 4 x [upsample, conv 5x5]."""

    def __init__(self, deter: int, stoch_flat: int, depth: int, units: int, groups: int,
                 out: str = "sigmoid"):
        super().__init__()
        if out not in DECODER_OUTS:
            raise ValueError(f"decoder_out {out!r}; valid: {', '.join(DECODER_OUTS)}")
        self.out_fn = out
        self.minres_ch = depth * 4
        spatial = self.minres_ch * 16
        self.from_deter = BlockLinear(deter, spatial, groups)
        self.from_stoch = nn.Sequential(dense(stoch_flat, 2 * units), Linear(2 * units, spatial))
        self.norm = RMSNorm(self.minres_ch, channels_first=True)
        chans = [depth * m for m in (4, 4, 3, 2)] + [3]
        ups = []
        for i, (cin, cout) in enumerate(zip(chans[:-1], chans[1:])):
            ups += [nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(cin, cout, 5, padding=2)]
            if i < 3:
                ups += [RMSNorm(cout, channels_first=True), nn.SiLU()]
        self.ups = nn.Sequential(*ups)
        init_weights(self)
        self.to(memory_format=torch.channels_last)

    def forward(self, z_flat: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        x = self.from_deter(h) + self.from_stoch(z_flat)  # (M, 16 * C)
        x = x.reshape(-1, self.minres_ch, 4, 4).contiguous(memory_format=torch.channels_last)
        x = F.silu(self.norm(x))  # (M, C, 4, 4)
        x = self.ups(x)  # (M, 3, 64, 64)
        return torch.sigmoid(x) if self.out_fn == "sigmoid" else x + 0.5


class RSSM(nn.Module):
    """Block-GRU recurrent state-space model with S discrete groups of K classes (§2).

    h_t = GRU(z_{t-1}, h_{t-1}, a_{t-1}) does not see o_t; only the posterior z_t does.
    """

    def __init__(self, deter: int, hidden: int, stoch: int, classes: int, blocks: int,
                 action_dim: int, embed_dim: int, unimix: float):
        super().__init__()
        self.deter, self.stoch, self.classes, self.blocks = deter, stoch, classes, blocks
        self.unimix = unimix
        self.in_deter = dense(deter, hidden)
        self.in_stoch = dense(stoch * classes, hidden)
        self.in_action = dense(action_dim, hidden)
        self.gru_hidden = BlockLinear(deter + 3 * hidden * blocks, deter, blocks)
        self.gru_norm = RMSNorm(deter)
        self.gru_out = BlockLinear(deter, 3 * deter, blocks)
        self.prior = nn.Sequential(dense(deter, hidden), dense(hidden, hidden),
                                   Linear(hidden, stoch * classes))
        self.posterior = nn.Sequential(dense(deter + embed_dim, hidden),
                                       Linear(hidden, stoch * classes))
        init_weights(self)

    def transition(self, z: torch.Tensor, h: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """h' from z (B, S, K), h (B, D), a (B, A)."""
        a = a / a.abs().clamp(min=1.0).detach()
        x = torch.cat([self.in_deter(h), self.in_stoch(z.flatten(1)), self.in_action(a)], -1)
        g = self.blocks
        x = x[:, None].expand(-1, g, -1)  # (B, G, 3H)
        x = torch.cat([h.reshape(-1, g, self.deter // g), x], -1).flatten(1)  # (B, G*(D/G+3H))
        x = F.silu(self.gru_norm(self.gru_hidden(x)))  # (B, D)
        x = self.gru_out(x).reshape(-1, g, 3, self.deter // g)  # (B, G, 3, D/G)
        reset, cand, update = (x[:, :, i].flatten(1) for i in range(3))  # (B, D) each
        reset = torch.sigmoid(reset)
        cand = torch.tanh(reset * cand)
        update = torch.sigmoid(update - 1)
        return update * cand + (1 - update) * h

    def prior_logits(self, h: torch.Tensor) -> torch.Tensor:
        return self.prior(h).reshape(-1, self.stoch, self.classes)  # (B, S, K)

    def posterior_logits(self, h: torch.Tensor, embed: torch.Tensor) -> torch.Tensor:
        return self.posterior(torch.cat([h, embed], -1)).reshape(-1, self.stoch, self.classes)

    def probs(self, logits: torch.Tensor) -> torch.Tensor:
        """Class probabilities with the 1% uniform mix."""
        return (1 - self.unimix) * logits.softmax(-1) + self.unimix / self.classes

    def sample(self, logits: torch.Tensor, generator: torch.Generator | None = None):
        """Straight-through one-hot sample; returns (probs, sample) both (B, S, K).

        Gumbel-max on the mixed probabilities: the same distribution as a categorical draw,
        several times cheaper than torch.multinomial for many small categoricals.
        """
        probs = self.probs(logits)
        u = rand(probs.shape, generator=generator, device=probs.device,
                 dtype=probs.dtype).clamp_(1e-20, 1.0)
        idx = (probs.detach().log() - (-u.log()).log()).argmax(-1)
        onehot = F.one_hot(idx, self.classes).to(probs.dtype)
        return probs, onehot + probs - probs.detach()


class RowGenerators(list):
    """One ``torch.Generator`` per batch row: row i's draws come from generator i alone, so an
    episode's random numbers do not depend on its position or on which episodes share its
    batch. Accepted wherever a ``generator`` is (:func:`rand`, :func:`randn`)."""


def _draw(fn, shape, generator, device, dtype):
    if isinstance(generator, RowGenerators):
        if len(generator) != shape[0]:
            raise ValueError(f"{len(generator)} row generators for a batch of {shape[0]}")
        return torch.stack([fn(tuple(shape[1:]), generator=g, device=device, dtype=dtype)
                            for g in generator])
    return fn(tuple(shape), generator=generator, device=device, dtype=dtype)


def rand(shape, generator=None, device=None, dtype=None) -> torch.Tensor:
    """``torch.rand`` that also takes :class:`RowGenerators` (one per row of ``shape[0]``)."""
    return _draw(torch.rand, shape, generator, device, dtype)


def randn(shape, generator=None, device=None, dtype=None) -> torch.Tensor:
    """``torch.randn`` that also takes :class:`RowGenerators` (one per row of ``shape[0]``)."""
    return _draw(torch.randn, shape, generator, device, dtype)


def kl_categorical(logits_p: torch.Tensor, logits_q: torch.Tensor,
                   unimix: float = 0.0) -> torch.Tensor:
    """KL(p || q) of (.., S, K) categoricals, summed over S and K. §2 takes it on the raw
    logits (``unimix=0``); a mix > 0 gives the KL of the mixed sampling distributions."""
    k = logits_p.shape[-1]
    p = (1 - unimix) * logits_p.softmax(-1) + unimix / k
    q = (1 - unimix) * logits_q.softmax(-1) + unimix / k
    return (p * (p.log() - q.log())).sum((-2, -1))


def symlog(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.expm1(x.abs())


class TwoHot:
    """Two-hot categorical over N bins placed at symexp(linspace(-20, 20, N))."""

    def __init__(self, logits: torch.Tensor, bins: torch.Tensor):
        self.logits = logits  # (.., N)
        self.bins = bins  # (N,)

    @property
    def mean(self) -> torch.Tensor:
        # sum the mirrored halves pairwise: a plain fp32 sum over +-4.85e8 bins cancels badly
        # (a zero-initialised head would predict -0.3 instead of 0)
        p = self.logits.softmax(-1)
        n = p.shape[-1]
        half = n // 2
        wb = p * self.bins
        neg, mid, pos = wb[..., :half], wb[..., half:n - half], wb[..., n - half:]
        return (neg.flip(-1) + pos).sum(-1) + mid.sum(-1)

    def log_prob(self, target: torch.Tensor) -> torch.Tensor:
        bins = self.bins
        target = target.clamp(bins[0], bins[-1])
        above = torch.searchsorted(bins, target.contiguous(), right=True).clamp(1, len(bins) - 1)
        below = above - 1
        lo, hi = bins[below], bins[above]
        w_hi = ((target - lo) / (hi - lo)).clamp(0, 1)
        logp = self.logits.log_softmax(-1)
        return (logp.gather(-1, below[..., None])[..., 0] * (1 - w_hi)
                + logp.gather(-1, above[..., None])[..., 0] * w_hi)


def twohot_bins(n: int) -> torch.Tensor:
    """symexp(linspace(-20, 20, n)), built exactly antisymmetric."""
    half = symexp(torch.linspace(-20, 0, (n + 1) // 2))
    if n % 2:
        return torch.cat([half, -half[:-1].flip(0)])
    return torch.cat([half, -half.flip(0)])
