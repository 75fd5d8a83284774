"""Every preset's numbers, in one place (``docs/design/agents.md`` §1, §3, §5).

``paper`` is the 12M configuration the paper trains (R2-Dreamer protocol). ``tiny`` is the CPU
preset: the same architecture and losses, scaled down for cost on 2 cores (see the training
table in docs/performance.md for what it measures and ``arb4wm bench train`` for the command
that measures it).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace


ACTOR_GRADS = ("reinforce", "dynamics")


@dataclass(frozen=True)
class Preset:
    # --- network sizes (agents.md §1)
    deter: int = 2048  # GRU state h
    hidden: int = 256  # RSSM projection width
    stoch: int = 32  # stochastic groups
    classes: int = 16  # classes per group
    blocks: int = 8  # GRU blocks
    cnn_depth: int = 16  # encoder channels = depth x [2, 3, 4, 4]
    units: int = 256  # MLP width of the heads
    bins: int = 255  # two-hot bins over symexp(linspace(-20, 20, bins))
    # --- behaviour learning (§3)
    horizon: int = 15
    discount: float = 1 - 1 / 333
    lam: float = 0.95
    entropy: float = 3e-4
    # actor gradient: "reinforce" (the paper's protocol) or "dynamics" (backpropagate the
    # lambda-return through the frozen world model into the actor, as Dreamer v1/v2 do for
    # continuous control)
    actor_grad: str = "reinforce"
    slow_critic_fraction: float = 0.02
    return_ema_rate: float = 0.01
    imag_starts: int = 0  # posterior states imagination starts from; 0 = all of B x T
    free_bits: float = 1.0
    unimix: float = 0.01
    # loss scales
    dyn_scale: float = 1.0
    rep_scale: float = 0.1
    reward_scale: float = 1.0
    cont_scale: float = 1.0
    policy_scale: float = 1.0
    value_scale: float = 1.0
    repval_scale: float = 0.3
    # --- representation variants (§4)
    decoder_scale: float = 1.0
    barlow_scale: float = 0.05
    barlow_offdiag: float = 5e-4
    infonce_scale: float = 1.0
    proto_count: int = 2500
    proto_dim: int = 32
    proto_temperature: float = 0.1
    proto_freeze_updates: int = 10_000
    sinkhorn_eps: float = 0.05
    sinkhorn_iters: int = 3
    proto_ema: float = 0.05
    proto_shift: int = 3
    swav_scale: float = 1.0
    temp_scale: float = 1.0
    norm_scale: float = 1.0
    # --- optimisation and data (§5)
    lr: float = 4e-5
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-20
    agc: float = 0.3
    agc_pmin: float = 1e-3
    warmup: int = 1000
    # a step schedule: after ``lr_decay_at`` updates the learning rate becomes ``lr_decay_to``
    # (0 = constant lr, the paper's protocol); the trainer records the change like a --retune
    lr_decay_at: int = 0
    lr_decay_to: float = 0.0
    # the dreamer decoder's output: "sigmoid" (R2-Dreamer's) or "offset" (linear + 0.5, what
    # the zoo's tiny victims were trained with; a checkpoint that does not record it is one)
    decoder_out: str = "sigmoid"
    batch: int = 16
    seq_len: int = 64
    train_ratio: float = 512.0  # replayed steps per environment step
    envs: int = 16  # collection environments
    prefill: int = 2500  # random-policy agent steps before the first update
    eval_every: int = 5000  # agent steps (= 10k frames)
    eval_episodes: int = 5

    def __post_init__(self):
        import math

        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "betas":
                if len(v) != 2 or not all(0 <= b < 1 for b in v):
                    raise ValueError(f"preset field betas={v!r}: expected two numbers in [0, 1)")
                continue
            if isinstance(f.default, (int, float)) and not isinstance(f.default, bool) \
                    and (isinstance(v, bool) or not isinstance(v, (int, float))):
                raise ValueError(f"preset field {f.name}={v!r}: expected a number")
            if not isinstance(v, (int, float)) or isinstance(v, bool):
                continue
            if not math.isfinite(v) or v < 0 or (f.name in _POSITIVE and v <= 0) \
                    or (f.name in _UNIT and v > 1) or (f.name == "bins" and v < 2):
                rule = ("> 0" if f.name in _POSITIVE else ">= 0") + (" and <= 1" if f.name in _UNIT
                                                                    else "")
                raise ValueError(f"preset field {f.name}={v!r}: expected a number {rule}"
                                 + (" (at least 2)" if f.name == "bins" else ""))
        if self.decoder_out not in ("sigmoid", "offset"):
            raise ValueError(f"unknown decoder_out {self.decoder_out!r}; valid: sigmoid, offset")
        if self.actor_grad not in ACTOR_GRADS:
            raise ValueError(f"unknown actor_grad {self.actor_grad!r}; valid: {', '.join(ACTOR_GRADS)}")
        if self.lr_decay_at < 0 or (self.lr_decay_at and self.lr_decay_to <= 0):
            raise ValueError(f"lr_decay_at={self.lr_decay_at}, lr_decay_to={self.lr_decay_to}: "
                             "lr_decay_at must be >= 0 (0 = no decay), and lr_decay_to > 0 with it")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["betas"] = list(self.betas)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Preset":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown preset fields {sorted(unknown)}; valid: {sorted(known)}")
        d = dict(d)
        d.setdefault("decoder_out", "offset")  # recorded values from before the field: offset
        if "betas" in d:
            d["betas"] = tuple(float(b) for b in d["betas"])
        defaults = cls()
        for k, v in d.items():  # "6e-4" from a command line is a float field's value too
            want = type(getattr(defaults, k))
            if want in (int, float) and not isinstance(v, bool):
                try:
                    cast = want(float(v)) if want is int else float(v)
                except (TypeError, ValueError):
                    raise ValueError(f"preset field {k}={v!r}: expected a number") from None
                if want is int and cast != float(v):
                    raise ValueError(f"preset field {k}={v!r}: expected an integer")
                d[k] = cast
        return cls(**d)


# fields that must be > 0 (every other number must be >= 0), and those that are at most 1
_POSITIVE = frozenset(("deter", "hidden", "stoch", "classes", "blocks", "cnn_depth", "units",
                       "bins", "horizon", "proto_count", "proto_dim", "proto_temperature",
                       "sinkhorn_eps", "sinkhorn_iters", "lr", "eps", "batch", "seq_len",
                       "train_ratio", "envs", "eval_every", "eval_episodes"))
_UNIT = frozenset(("discount", "lam", "unimix", "slow_critic_fraction", "return_ema_rate",
                   "proto_ema", "agc_pmin"))

PAPER = Preset()

# The CPU preset: the same architecture and losses, scaled for 2 cores (docs/design/agents.md
# §5; the measured training cost: docs/guide.md, "Victims").
# Widths scaled down; CNN depth 4 (encoder forward+backward 0.11 s vs 0.30 s at depth 8 on 256
# frames); 2 collection envs (one per core); a short batch of short sequences; imagination from
# a random subset of posterior states; a learning rate for ~10^4 updates rather than the paper's
# 2.5 x 10^5, with a short warm-up. Departures from the paper's protocol, all for learning
# speed on a CPU budget: the actor backpropagates the lambda-return through the frozen world
# model ("dynamics", as Dreamer v1/v2 do for continuous control) instead of REINFORCE, whose
# variance with 64 imagination starts left the first probes flat; discount 0.99 (horizon ~100
# steps) instead of 1 - 1/333, and lr 6e-4 dropped to 2e-4 after 4500 updates: the recipe of the
# run that made the zoo's Dreamer competent on cartpole-balance (0.98 after 5.6k updates, 2.2 h;
# it was retuned by hand at 4461 updates), where discount 1 - 1/333 and a constant 3e-4 had
# left R2-Dreamer oscillating at 0.6-0.9 through 11k updates (docs/zoo.md). The attack
# surface (observe) is unchanged.
TINY = replace(
    PAPER,
    deter=256,
    hidden=128,
    classes=16,
    cnn_depth=4,
    units=128,
    batch=8,
    seq_len=32,
    imag_starts=64,
    actor_grad="dynamics",
    discount=0.99,
    lr=6e-4,
    lr_decay_at=4500,
    lr_decay_to=2e-4,
    warmup=100,
    train_ratio=32.0,
    envs=2,
    prefill=1000,
    eval_every=2500,
    eval_episodes=4,
    proto_count=500,
    proto_freeze_updates=1000,
    decoder_out="offset",  # not for speed: the zoo's dreamer victims were trained with it, and
    # the zoo stays one recipe (the paper preset has R2-Dreamer's sigmoid)
)

PRESETS: dict[str, Preset] = {"paper": PAPER, "tiny": TINY}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; valid presets: {', '.join(PRESETS)}") from None
