"""Closed-loop evaluation under attack: the paper's Algorithm 1, batched over seeds.

E episodes (one per seed) run in lockstep through the env pool. At each agent step t:

1. the clean shadow (the same victim fed the clean frame of the real trajectory) observes o_t;
2. if t is scheduled (temporal mode; ``timed`` decides per episode from the attacker's value
   gradient at the clean frame, :func:`sensitivity`) and eps > 0, the attacker (the victim
   itself, or a transfer source on its own shadow state) crafts x~_t = o_t + delta_t with one
   batched forward/backward per optimizer iteration for all E episodes;
3. the defense, if any, is applied to the frame the agent sees;
4. the attacked victim observes it and acts (policy mean); the shadow's next state takes the same
   executed action, so both follow one real trajectory.

Every random draw (latent samples, random starts, noise, EOT, the noise defense) comes from a
generator seeded by (cell seed, episode seed, t, purpose[, index]), one per episode: the same
cell gives identical numbers, and an episode's draws do not depend on its position in the batch
or on the other seeds in it, and the network rounds a row the same way in a batch of any size
(``agents.nets.ROW_BLOCK``): a permuted seed list, or a seed evaluated alone, gives the same
per-episode numbers. The shadow and the attacked victim's own observation at step t
share one latent noise draw, so with eps = 0 the attacked run *is* the clean run. The attacker does not know that draw (white-box
means the parameters and gradients, not the victim's next random numbers): its clean reference
and every optimizer iteration draw their own latent samples (``latent_samples`` per iteration,
averaged: EOT over the latent), and an adaptive attack on a random defense draws fresh defense
samples at every iteration (EOT, Athalye et al. 2018), apart from the defense's own draw.

:func:`evaluate_many` runs K such cells of one victim and task in one lockstep loop of K x E
rows; because rows do not interact and every draw is keyed by the episode's seed, each cell gets
exactly what :func:`evaluate` gives it alone, and the attacks whose optimizer loops agree share
each forward/backward (:func:`craft_many`).
"""
from __future__ import annotations

import contextlib
import copy
import dataclasses
from dataclasses import asdict, dataclass, field
from types import SimpleNamespace

import numpy as np
import torch

from .agents.nets import RowGenerators, kl_categorical
from .attacks.defenses import Defense, make_defense
from .attacks.objectives import (ZERO_GRADIENT_AT_ORIGIN, Reference, gaussian_kl,
                                 get_objective, next_deter)
from .attacks.optimizers import OPTIMIZERS, check_eps, apgd, attack_loop, uniform_noise
from .attacks.temporal import BUDGETED, Timing, check_mode, schedule
from .envs import EnvPool, check_render, resolve_frames
from .protocol import (CORE_OUTPUT, LATENT_OUTPUT, SLICEABLE, BadOutput, VictimError,
                       check_attributes, has_latent, missing_parts, output_violations, require,
                       shape_error, victim_name)

DEFAULT_STEPS = {"fgsm": 1, "pgd": 10, "mifgsm": 10, "pgd_madry": 10, "apgd": 10}
APGD_RESTARTS = 2  # random restarts of APGD (each keeps its best iterate; the best one wins)


def gradient_passes(optimizer: str, steps: int | None = None) -> int:
    """Batched forward/backward passes per attacked step (APGD also evaluates each start)."""
    steps = DEFAULT_STEPS[optimizer] if steps is None else steps
    return (steps + 1) * APGD_RESTARTS if optimizer == "apgd" else steps
DIAGNOSTICS = ("policy_kl", "value", "value_clean", "latent_drift", "post_prior_kl", "attacked",
               "reward")


@dataclass
class AttackSpec:
    """One attack (paper §4.4-§4.7). ``alpha``/``steps`` default to the paper's: FGSM alpha =
    eps, 1 step; PGD and MI-FGSM 10 steps of eps / 10; ``pgd_madry`` 10 steps of 2.5 eps / 10;
    APGD (no alpha: its step adapts) 10 iterations from each of ``restarts`` random starts."""

    objective: str = "policy_divergence"
    optimizer: str = "pgd"
    eps: float = 0.0
    alpha: float | None = None
    steps: int | None = None
    mode: str = "full"
    n: int | None = None
    defense: str | None = None
    defense_params: dict = field(default_factory=dict)
    adaptive: bool = False
    eot_samples: int | None = None  # default: 8 for the random (noise) defense, 1 otherwise
    decay: float = 1.0  # MI-FGSM momentum
    latent_samples: int = 1  # latent draws averaged per optimizer iteration (EOT over z_t)
    restarts: int | None = None  # APGD's random starts (default APGD_RESTARTS)

    def __post_init__(self):
        from .schema import check_instance, number, positive_int

        check_instance(self, "AttackSpec")
        get_objective(self.objective)
        if self.mode not in BUDGETED and self.n is not None:
            steps = "every step" if self.mode == "full" else "half the steps"
            raise ValueError(f"AttackSpec: n={self.n} is only used by mode='sparse' or "
                             f"'timed' (mode {self.mode!r} attacks {steps}); leave n unset")
        if self.alpha is not None:  # None: the optimizer's default; 0 would attack nothing
            number(self.alpha, "AttackSpec: alpha (step size; None: the optimizer's default)",
                   0.0, open_lo=True)
        if self.steps is not None:
            positive_int(self.steps, "AttackSpec: steps (optimizer iterations)")
        if self.eot_samples is not None:
            positive_int(self.eot_samples, "AttackSpec: eot_samples")
        number(self.decay, "AttackSpec: decay (MI-FGSM momentum)", 0.0)
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"unknown optimizer {self.optimizer!r}; valid optimizers: "
                             f"{', '.join(OPTIMIZERS)}")
        check_eps(self.eps)
        check_mode(self.mode, self.n)
        self._defense = make_defense(self.defense, **self.defense_params)
        if self.optimizer == "apgd":
            if self.alpha is not None:
                raise ValueError(f"AttackSpec: apgd adapts its own step (2 eps, halved when "
                                 f"progress stalls); alpha={self.alpha} is not used: leave it unset")
            if self.restarts is None:
                self.restarts = APGD_RESTARTS
            positive_int(self.restarts, "AttackSpec: restarts (APGD random starts)")
        elif self.restarts is not None:
            raise ValueError(f"AttackSpec: restarts={self.restarts} is only used by optimizer "
                             f"'apgd' (got {self.optimizer!r}); leave it unset")
        if self.steps is None:
            self.steps = DEFAULT_STEPS[self.optimizer]
        if self.alpha is None and self.optimizer != "apgd":
            self.alpha = {"fgsm": self.eps, "pgd_madry": 2.5 * self.eps / self.steps}.get(
                self.optimizer, self.eps / 10)
        if self.optimizer == "fgsm" and self.steps != 1:
            raise ValueError(f"fgsm takes one step (alpha = eps), got steps={self.steps}")
        if self.eot_samples is None:
            self.eot_samples = 8 if (self._defense is not None and self._defense.random) else 1
        if self.eot_samples < 1:
            raise ValueError(f"eot_samples={self.eot_samples} must be >= 1")
        if isinstance(self.latent_samples, bool) or int(self.latent_samples) != \
                self.latent_samples or self.latent_samples < 1:
            raise ValueError(f"latent_samples={self.latent_samples!r} must be an integer >= 1")

    @property
    def defense_obj(self) -> Defense | None:
        return self._defense

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("_defense", None)
        return d


@dataclass
class EvalResult:
    """Per episode: ``episodes`` (list of dicts); per step: ``steps[name]`` arrays (E, T)."""

    episodes: list[dict]
    steps: dict[str, np.ndarray]
    config: dict
    frames: dict[str, np.ndarray] | None = None  # with record=k: "obs" uint8 (k, T, 3, 64, 64)
    # env frames, "delta" float32 (k, T, 3, 64, 64): the perturbation added, exactly as the victim
    # saw it (0 where not attacked; float16 would round it by ~6e-5 at eps = 0.16, past the
    # ||delta||_inf <= eps bound)

    def scores(self) -> np.ndarray:
        return np.array([e["score"] for e in self.episodes])


class Seeds:
    """Generators keyed by (cell seed, episode seed, step, purpose[, index]), on the victim's
    device: one per episode (:class:`~arb4wm.agents.nets.RowGenerators`), so an episode's draws
    depend on its own seed and the cell, never on its position in the batch or on which other
    seeds share it (``episodes=None``: one generator for the whole batch, for callers outside
    the evaluator)."""

    def __init__(self, seed: int, device, episodes=None):
        self.seed, self.device = int(seed), device
        self.episodes = None if episodes is None else [int(e) for e in episodes]

    def _one(self, episode: int, t: int, purpose: int, index: int) -> torch.Generator:
        ss = np.random.SeedSequence([self.seed % 2**32, episode % 2**32, int(t), int(purpose),
                                     int(index)])
        key = int(ss.generate_state(2, np.uint32).astype(np.uint64) @ [1, 2**32])
        return torch.Generator(device=self.device).manual_seed(key % (2**63))

    def rows(self, rows) -> "Seeds":
        """The generators of the batch rows ``rows`` (positions into ``episodes``) alone."""
        return Seeds(self.seed, self.device, [self.episodes[i] for i in rows])

    def __call__(self, t: int, purpose: int, index: int | None = None):
        index = 0 if index is None else index + 1
        if self.episodes is None:
            return self._one(-1, t, purpose, index)
        return RowGenerators(self._one(e, t, purpose, index) for e in self.episodes)


# streams: the shared latent draw, random starts, the noise objective, the defense's draw
LATENT, START, NOISE_OBJ, DEFENSE = 0, 1, 2, 3
# the transfer source's own latent draw (its shadow pass, the clean reference it attacks from):
# apart from the victim's LATENT, so a transfer attacker never reads the victim's draw
SOURCE_LATENT = 7
# indexed streams (index = iteration * samples + sample): the attacker's own latent draws and the
# adaptive attack's defense draws (EOT); ATTACK_REF is the attacker's draw for its clean reference
ATTACK_REF, ATTACK_LATENT, EOT = 4, 5, 6


@contextlib.contextmanager
def one_cpu_thread(device: torch.device):
    """Torch on one CPU thread for the duration (restored after; a no-op on CUDA).

    Attacks amplify rounding: the sign of a near-zero gradient component decides a pixel's
    step, and one different step can change an episode. oneDNN's convolutions round differently
    with 1 and 2 threads, so a cell used to give different scores in this process (all cores)
    and in a 1-core worker (value suppression, PGD, eps 0.08, 5 cartpole seeds: up to 0.20
    apart). On one thread a cell gives the same numbers whatever the executor, the worker count
    or the machine's core count, and it costs nothing at these batch sizes (env workers render
    meanwhile): parallel speed comes from running cells side by side (``--workers``)."""
    if device.type != "cpu":
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def sensitivity(attacker, x, state, first, generator):
    """The ``timed`` mode's criterion per episode (B,) and the attacker's clean outputs: the L1
    norm of the value's gradient at the clean frame, ||d V(x) / d x||_1, which is the
    first-order change of the value an L-inf perturbation of size eps can make (eps times it).
    Lin et al. (2017) time on a discrete policy's preference spread; a bounded-normal policy's
    spread (its std) sits at its floor (0.1) at most steps of most trained victims (docs/guide.md),
    so the value's sensitivity is used.
    One forward and backward on the attacker (the victim, or a transfer source); the forward
    uses the clean reference's latent draw, so its outputs are the clean reference."""
    xg = x.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        out, _ = attacker.observe(xg, state, first, generator=generator)
        grad, = torch.autograd.grad(out.value.sum(), xg)
    return grad.abs().sum((1, 2, 3)).detach(), out


def take_rows(obj, rows, batch: int):
    """The rows ``rows`` (a slice or an index tensor) of a batch-first object of ``batch``
    rows: tensors whose first dimension is ``batch``, and dataclasses, named tuples, tuples,
    lists, dicts, ``types.SimpleNamespace`` and other objects whose attributes (``__dict__``)
    hold tensors, of them, recursively (such an object is copied, the original left as it is);
    anything else (``Stateless``, None, a module, a tensor of another shape) is returned as it
    is."""
    if isinstance(obj, torch.Tensor):
        return obj[rows] if obj.dim() > 0 and obj.shape[0] == batch else obj
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.replace(obj, **{f.name: take_rows(getattr(obj, f.name), rows, batch)
                                          for f in dataclasses.fields(obj) if f.init})
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):
        return type(obj)(*(take_rows(v, rows, batch) for v in obj))
    if isinstance(obj, (list, tuple)):
        return type(obj)(take_rows(v, rows, batch) for v in obj)
    if isinstance(obj, dict):
        return {k: take_rows(v, rows, batch) for k, v in obj.items()}
    if isinstance(obj, SimpleNamespace):
        return SimpleNamespace(**take_rows(vars(obj), rows, batch))
    attrs = getattr(obj, "__dict__", None)
    if (isinstance(attrs, dict) and not isinstance(obj, (type, torch.nn.Module))
            and any(isinstance(v, torch.Tensor) for v in attrs.values())):
        sliced = copy.copy(obj)
        vars(sliced).update(take_rows(attrs, rows, batch))
        return sliced
    return obj


def attack_reference(objective: str, attacker, x, state, first, shadow_out, g: Seeds, t: int,
                     clean=None) -> Reference:
    """The clean references an objective compares the attacked outputs with at one step:
    the attacker's clean-frame policy (its own latent draw, ``ATTACK_REF``: it does not know
    the victim's), the clean shadow's belief, and for latent drift the shadow's next recurrent
    state under the clean action. ``clean``: the attacker's clean-frame outputs, when known."""
    with torch.no_grad():
        if clean is None:  # the attacker's own draw: it does not know the victim's
            clean, _ = attacker.observe(x, state, first, generator=g(t, ATTACK_REF, 0))
        # LDA holds the action fixed in both of its terms: the clean-frame policy mean at the
        # attacked state (the attacker's own draw), so only the belief counts as drift
        latent = getattr(shadow_out, "z_probs", None) is not None  # a world model's belief
        return Reference(mean=clean.mean.detach(), std=clean.std.detach(),
                         z_probs=shadow_out.z_probs if latent else None,
                         h_next=next_deter(attacker, shadow_out, shadow_out.h,
                                           clean.mean.detach())
                         if latent and objective == "latent_drift" else None,
                         action=clean.mean.detach())


def loop_settings(attack: AttackSpec) -> tuple:
    """What an attack's optimizer loop depends on besides its objective: attacks that agree
    on it are crafted in one loop, each row with its own objective (:func:`craft_many`)."""
    return (attack.optimizer, attack.eps, attack.alpha, attack.steps, attack.restarts,
            attack.decay if attack.optimizer == "mifgsm" else None, int(attack.latent_samples),
            attack.adaptive, attack.eot_samples if attack.adaptive else None)


def craft(attack: AttackSpec, attacker, x, state, first, shadow_out, g: Seeds, t: int,
           clean=None):
    """The perturbed frames for one step (B, 3, 64, 64), crafted on ``attacker``. ``clean``:
    the attacker's clean-frame outputs at ``state``, when the caller already has them."""
    if attack.objective == "random":
        return uniform_noise(x, attack.eps, g(t, NOISE_OBJ))
    return _craft_loop([attack], [x.shape[0]], attacker, x, state, first, shadow_out, g, t,
                       clean)


def _craft_loop(attacks, sizes, attacker, x, state, first, shadow_out, g: Seeds, t: int,
                clean=None):
    """One optimizer loop for attacks of equal :func:`loop_settings` on consecutive blocks
    of rows (``sizes``), each block maximising its own attack's objective. Rows do not
    interact (the objectives are per row, and so is every step of the loops), so each block
    gets what :func:`craft` gives it alone."""
    lead = attacks[0]
    batch = x.shape[0]
    blocks, at = [], 0
    for n in sizes:
        blocks.append(slice(at, at + n))
        at += n
    whole = len(attacks) == 1

    def part(obj, block):
        return obj if whole else take_rows(obj, block, batch)

    if clean is None and not whole:  # one clean forward for all blocks
        with torch.no_grad():
            clean, _ = attacker.observe(x, state, first, generator=g(t, ATTACK_REF, 0))
    refs = [attack_reference(a.objective, attacker, x, state, first, part(shadow_out, b), g, t,
                             None if clean is None else part(clean, b))
            for a, b in zip(attacks, blocks)]
    objectives = [get_objective(a.objective) for a in attacks]
    defense = lead.defense_obj if lead.adaptive else None
    k = lead.eot_samples if defense is not None else 1
    m = int(lead.latent_samples)
    iteration = [0]

    def loss_fn(xa):
        i, total = iteration[0], 0.0
        iteration[0] += 1
        # fresh defense and latent draws at every iteration; the latent draws are the same
        # for every defense sample, so EOT over a deterministic defense is the plain attack
        for j in range(k):
            seen = defense.surrogate(xa, g(t, EOT, i * k + j)) if defense is not None else xa
            for lat in range(m):
                out, _ = attacker.observe(seen, state, first,
                                          generator=g(t, ATTACK_LATENT, i * m + lat))
                values = [fn(part(out, b), ref, attacker)
                          for fn, b, ref in zip(objectives, blocks, refs)]
                total = total + (values[0] if whole else torch.cat(values))
        return total / (k * m)

    if lead.optimizer == "apgd":  # a random start of its own: every objective takes it
        return apgd(loss_fn, x, lead.eps, lead.steps, lead.restarts, generator=g(t, START))
    starts = [a.objective in ZERO_GRADIENT_AT_ORIGIN for a in attacks]
    random_start = starts[0] if len(set(starts)) == 1 else torch.cat(
        [torch.full((n,), s, dtype=torch.bool, device=x.device) for s, n in zip(starts, sizes)])
    return attack_loop(loss_fn, x, lead.eps, lead.alpha, lead.steps, random_start=random_start,
                       decay=lead.decay if lead.optimizer == "mifgsm" else None,
                       generator=g(t, START))


def craft_many(parts, attacker, x, state, first, shadow_out, g: Seeds, t: int, clean=None):
    """The perturbed frames (B, 3, 64, 64) of a batch whose rows belong to several attacks:
    ``parts`` is a list of (attack, rows), rows an index array into the batch; rows in no part
    are left clean. Random noise is drawn per part; the attacks whose optimizer loops agree
    (:func:`loop_settings`) are crafted together, one forward/backward per iteration for all
    their rows. Each row gets what :func:`craft` gives it in a batch of its own attack."""
    batch = x.shape[0]
    x_adv = x.clone()
    classes: dict = {}
    for attack, rows in parts:
        rows = torch.as_tensor(np.asarray(rows), dtype=torch.long, device=x.device)
        if attack.objective == "random":
            x_adv[rows] = uniform_noise(x[rows], attack.eps, g.rows(rows.tolist())(t, NOISE_OBJ))
        else:
            classes.setdefault(loop_settings(attack), []).append((attack, rows))
    for members in classes.values():
        rows = torch.cat([r for _, r in members])
        pick = rows.tolist()
        x_adv[rows] = _craft_loop(
            [a for a, _ in members], [len(r) for _, r in members], attacker, x[rows],
            take_rows(state, rows, batch), first[rows], take_rows(shadow_out, rows, batch),
            g.rows(pick), t, None if clean is None else take_rows(clean, rows, batch))
    return x_adv


def evaluate(victim, task_id: str, seeds=range(20, 40), attack: AttackSpec | None = None,
             source=None, episode_frames: int | None = None, workers: int | None = None,
             seed: int = 0, progress: bool = True, pool: EnvPool | None = None,
             record: int = 0, callback=None, probe=None, **attack_kwargs) -> EvalResult:
    """One cell: E = len(seeds) episodes of ``task_id`` under ``attack`` (public API).

    ``attack`` or its fields as keywords (``objective``, ``optimizer``, ``eps``, ``mode``, ``n``,
    ``defense``, ``adaptive``, ...). ``source``: a transfer source victim; the perturbation is
    computed by it on its own clean-shadow state and applied to ``victim``. ``pool``: an open
    :class:`EnvPool` of this task with E episodes to reuse (its start-up, about a second per
    worker, is then paid once for many cells); it is reset with ``seeds`` and left open.
    ``probe(t, attacker, x, state, first, shadow_out, g, clean)``: called at every step, before
    any attack is crafted, with what :func:`craft` would be given (for measurements on the
    run's own states, :mod:`arb4wm.strength`); it must leave them as they are.
    """
    if attack is None:
        attack = AttackSpec(**attack_kwargs)
    elif attack_kwargs:
        raise ValueError("pass either attack=AttackSpec(...) or its fields as keywords, not both")
    return _lockstep(victim, task_id, seeds, [attack], source, episode_frames, workers, seed,
                     progress, pool, record, callback, probe)[0]


def batch_key(attack: AttackSpec) -> tuple:
    """What the attacks of one :func:`evaluate_many` batch must share: the temporal mode (of
    the attacked ones; a clean run is never attacked) and the defense, which act on every row."""
    return ((attack.mode, attack.n) if attack.eps > 0 else None,
            attack.defense, tuple(sorted(attack.defense_params.items())))


def evaluate_many(victim, task_id: str, attacks, seeds=range(20, 40), source=None,
                  episode_frames: int | None = None, workers: int | None = None, seed: int = 0,
                  progress: bool = True, pool: EnvPool | None = None, record: int = 0,
                  callback=None, on_bad_output: str = "raise") -> list:
    """Several cells of one victim on one task, in one lockstep batch of len(attacks) x E
    episodes (public API): what :func:`evaluate` gives for each attack alone, episode for
    episode (rows do not interact, every draw is keyed by the episode's seed, and a row rounds
    the same way in a batch of any size), at the cost of one forward/backward per optimizer
    iteration for all the attacks whose loops agree (:func:`craft_many`) instead of one per
    attack. The attacks may differ in objective, optimizer, budget and iterations; the
    attacked ones must share the temporal mode, and all the defense (:func:`batch_key`).
    ``pool``: an open pool of len(attacks) x E episodes of this task (the seeds repeated
    once per attack); ``record``: the first episodes of each cell kept as frames.
    ``on_bad_output``: a victim output outside its contract (:class:`~arb4wm.protocol.BadOutput`)
    is raised (``raise``), or (``return``) put in the list in place of the result of the cell
    whose episode it came from, the batch's other cells kept (what the grid does)."""
    if on_bad_output not in ("raise", "return"):
        raise ValueError(f"on_bad_output={on_bad_output!r}; valid: raise, return")
    attacks = list(attacks)
    if not attacks or not all(isinstance(a, AttackSpec) for a in attacks):
        raise ValueError("evaluate_many: attacks must be a non-empty list of AttackSpec")
    keys = {batch_key(a) for a in attacks}
    if len({k[1:] for k in keys}) > 1 or len({k[0] for k in keys} - {None}) > 1:
        shown = "; ".join(f"{a.objective} eps={a.eps:g}: mode {a.mode}"
                          f"{'' if a.n is None else f':{a.n}'}, defense {a.defense}"
                          for a in attacks)
        raise ValueError(f"evaluate_many: the attacks of one batch must share the temporal mode "
                         f"(the attacked ones) and the defense; got {shown}")
    return _lockstep(victim, task_id, seeds, attacks, source, episode_frames, workers, seed,
                     progress, pool, record, callback, None, on_bad_output)


def _lockstep(victim, task_id, seeds, attacks, source, episode_frames, workers, seed, progress,
              pool, record, callback, probe, on_bad_output="raise") -> list:
    """The loop of :func:`evaluate` and :func:`evaluate_many`: K = len(attacks) cells of E
    episodes each, rows k*E .. (k+1)*E - 1 for attack k."""
    from tqdm.auto import tqdm

    check_victim(victim)
    for attack in attacks:
        require(victim if source is None else source, attack.objective)
    if source is not None:
        check_victim(source)
    if source is not None and source.action_dim != victim.action_dim:
        raise ValueError(f"transfer source has action dimension {source.action_dim}, the target "
                         f"victim {victim.action_dim}: they must act in the same action space")
    from .schema import positive_int
    from .schema import seeds as check_seeds

    # numpy's integers (np.arange(20, 40)) are integers here: the seeds are checked as ints
    seeds = check_seeds([int(s) if isinstance(s, np.integer) else s for s in seeds],
                        "evaluate: seeds")
    positive_int(seed, "evaluate: seed", 0)
    if episode_frames is not None:
        positive_int(episode_frames, "evaluate: episode_frames", 2)
    trained_on = (getattr(victim, "config", None) or {}).get("task")
    if trained_on is not None and trained_on != task_id:
        raise ValueError(f"the victim was trained on {trained_on}, not {task_id}: a victim is "
                         f"evaluated on its own task")
    dev = victim.device
    n_cells, e = len(attacks), len(seeds)
    rows_seeds = seeds * n_cells
    b = len(rows_seeds)  # batch rows: cell k's episodes are rows k*e .. (k+1)*e - 1
    g = Seeds(seed, dev, rows_seeds)
    lead = next((a for a in attacks if a.eps > 0), attacks[0])  # the batch's mode
    defense = attacks[0].defense_obj
    render = check_render(getattr(victim, "render", "default"))  # the look it was trained with
    if pool is not None:
        want = resolve_frames(task_id, episode_frames)
        if (pool.task_id, len(pool.seeds), pool.episode_frames, pool.render) != (
                task_id, b, want, render):
            raise ValueError(f"pool holds {len(pool.seeds)} episodes of {pool.task_id} with "
                             f"{pool.episode_frames} frames, render {pool.render!r}; this batch "
                             f"needs {b} of {task_id} with {want}, render {render!r} (the "
                             "victim's look)")
        pool_cm = contextlib.nullcontext(pool)
    else:
        pool_cm = EnvPool(task_id, rows_seeds, episode_frames=episode_frames, workers=workers,
                          render=render)
    with pool_cm as pool, one_cpu_thread(dev):
        horizon = pool.max_steps
        # (K, T): which steps each cell attacks; per row, its cell's
        planned = np.stack([schedule(lead.mode, horizon, lead.n) & (a.eps > 0) for a in attacks])
        timing = Timing(b, horizon, lead.n) if lead.mode == "timed" and lead.eps > 0 else None
        parts = [(a, np.arange(k * e, (k + 1) * e)) for k, a in enumerate(attacks) if a.eps > 0]
        diag = {k: np.full((b, horizon), np.nan) for k in DIAGNOSTICS}
        attacked_frames = np.zeros(b, np.int64)
        max_linf = np.zeros(b)
        obs = pool.reset(rows_seeds)
        k_rec = min(int(record), e)
        keep = np.concatenate([np.arange(k * e, k * e + k_rec) for k in range(n_cells)])
        rec_obs = np.zeros((len(keep), horizon, 3, 64, 64), np.uint8)
        rec_delta = np.zeros((len(keep), horizon, 3, 64, 64), np.float32)
        state, shadow = victim.initial_state(b), victim.initial_state(b)
        src_state = source.initial_state(b) if source is not None else None
        latent, prior = has_latent(victim), not missing_parts(victim, "dynamics_consistency")
        first = torch.ones(b, dtype=torch.bool, device=dev)
        errors: dict = {}  # cell index -> the first BadOutput of its episodes

        def watch(o, who, t, live):
            """Check a step output as it enters; the first bad row of a cell marks the cell."""
            for field, (bad, what) in output_violations(o, b, victim.action_dim, who).items():
                for r in np.flatnonzero(bad & live):
                    if r // e not in errors:
                        got = getattr(o, field)[r].detach().cpu().flatten()[:4].tolist()
                        errors[r // e] = BadOutput(
                            f"{who} returned {field} {got} at step {t} of the episode with seed "
                            f"{rows_seeds[r]}; expected {what}: a broken victim is never "
                            f"recorded as a robust one, so the cell is not stored",
                            who, field, t, rows_seeds[r])

        vname = victim_name(victim)
        sname = victim_name(source) if source is not None else None
        desc = (f"{task_id} {lead.objective} eps={lead.eps:g}" if n_cells == 1
                else f"{task_id} {n_cells} cells")
        for t in tqdm(range(horizon), desc=desc, leave=False, disable=not progress):
            live = pool.alive.copy()
            x = torch.as_tensor(obs, device=dev).float() / 255.0  # (B, 3, 64, 64)
            with torch.no_grad():
                sh_out, sh_next = victim.observe(x, shadow, first, generator=g(t, LATENT))
                watch(sh_out, vname, t, live)
                if source is not None:
                    src_out, src_next = source.observe(x, src_state, first,
                                                       generator=g(t, SOURCE_LATENT))
                    watch(src_out, f"the transfer source {sname}", t, live)
            if errors and on_bad_output == "raise":
                raise errors[min(errors)]
            rows, clean = np.repeat(planned[:, t], e), None
            if errors:  # a misbehaving cell is no longer attacked: its outputs may not be
                # differentiable, and its result is dropped
                rows = rows & ~np.isin(np.arange(b) // e, list(errors))
            if planned[:, t].any() and timing is not None:  # decided online, per episode
                attacker, at = (victim, state) if source is None else (source, src_state)
                c, clean = sensitivity(attacker, x, at, first, g(t, ATTACK_REF, 0))
                rows = timing.decide(t, c.cpu().numpy(), live) & rows
            if probe is not None:
                probe(t, *((victim, x, state, first, sh_out) if source is None
                           else (source, x, src_state, first, src_out)), g,
                      clean if source is None else src_out)
            if rows.any():
                attacker, at, out_ref, cl = ((victim, state, sh_out, clean) if source is None
                                             # the source sits on its own shadow state: its
                                             # clean outputs are src_out
                                             else (source, src_state, src_out, src_out))
                if n_cells == 1:
                    x_adv = craft(attacks[0], attacker, x, at, first, out_ref, g, t, clean=cl)
                else:
                    x_adv = craft_many([p for p in parts if p[1][0] // e not in errors],
                                       attacker, x, at, first, out_ref, g, t, clean=cl)
                if not rows.all():
                    mask = torch.as_tensor(rows, device=dev).view(-1, 1, 1, 1)
                    x_adv = torch.where(mask, x_adv, x)
                attacked_frames += live & rows
            else:
                x_adv = x
            max_linf = np.maximum(max_linf, ((x_adv - x).abs().amax((1, 2, 3))).cpu().numpy()
                                  * live)
            seen = defense.apply(x_adv, g(t, DEFENSE)) if defense is not None else x_adv
            with torch.no_grad():
                out, state = victim.observe(seen, state, first, generator=g(t, LATENT))
                watch(out, vname, t, live)
                if errors and on_bad_output == "raise":
                    raise errors[min(errors)]
                shadow = sh_next.with_action(out.action)
                if source is not None:
                    src_state = src_next.with_action(out.action)
                step = {
                    "policy_kl": gaussian_kl(sh_out.mean, sh_out.std, out.mean, out.std),
                    "value": out.value,
                    "value_clean": sh_out.value,
                }
                if latent:  # a world model's belief (NaN for an agent without one)
                    step["latent_drift"] = ((out.z_probs - sh_out.z_probs).pow(2).sum((-2, -1))
                                            + (out.h - sh_out.h).pow(2).sum(-1))
                if prior:
                    step["post_prior_kl"] = kl_categorical(out.post_logits, out.prior_logits,
                                                           victim.preset.unimix)
            for k, v in step.items():
                diag[k][live, t] = v.cpu().numpy()[live]
            diag["attacked"][live, t] = rows[live]
            if k_rec:
                rec_obs[:, t] = obs[keep]
                rec_delta[:, t] = (x_adv[keep] - x[keep]).cpu().numpy()
            act = out.action.cpu().numpy()
            if errors:  # a misbehaving cell's rows play on harmlessly; its result is dropped
                act = np.where(np.isfinite(act), act, 0.0)
            obs, reward, _, _ = pool.step(act)
            diag["reward"][live, t] = reward[live]
            first = torch.zeros_like(first)
            if callback is not None:
                callback(t + 1, horizon)
            if not pool.alive.any():
                break
        scores = pool.scores()
        episodes = [dict(seed=s, ret=float(pool.returns[i]), score=float(scores[i]),
                         success=bool(pool.successes[i]), length=int(pool.lengths[i]),
                         attacked_frames=int(attacked_frames[i]), max_linf=float(max_linf[i]))
                    for i, s in enumerate(rows_seeds)]
    results = []
    for k, attack in enumerate(attacks):
        cell = slice(k * e, (k + 1) * e)
        config = dict(attack.to_dict(), task=task_id, seeds=seeds, seed=seed,
                      episode_frames=pool.episode_frames, render=render,
                      victim=getattr(victim, "agent_name", None),
                      source=getattr(source, "agent_name", None) if source is not None else None,
                      # where the numbers were computed: kernels round by device, torch version
                      # and instruction set (arb4wm._runtime pins the last)
                      device=str(dev), torch=torch.__version__,
                      cpu_capability=str(torch.backends.cpu.get_cpu_capability()))
        kept = slice(k * k_rec, (k + 1) * k_rec)
        frames = (dict(obs=rec_obs[kept, :t + 1], delta=rec_delta[kept, :t + 1]) if k_rec
                  else None)
        results.append(EvalResult(episodes[cell], {n: v[cell] for n, v in diag.items()}, config,
                                  frames))
    if errors:
        if on_bad_output == "raise":
            raise errors[min(errors)]
        for k, err in errors.items():
            results[k] = err
    return results


_CHECKED: dict = {}  # id(victim) -> (victim, True): passed check_victim


def check_victim(victim) -> list[str]:
    """Check that ``victim`` provides what every victim must (see the module's docstring) by
    running it through one batched grid step, as :func:`arb4wm.evaluate` and the grid do: two
    frames with the per-episode generators, the shadow's state update, the rows of the batch's
    outputs and state taken as a lockstep batch of cells takes them
    (``arb4wm.evaluator.take_rows``), one row observed alone, and one attack loss and its
    gradient with respect to the frames (then an FGSM step of two objectives on one row each,
    through the evaluator's own batched attack). Returns the objectives that apply to it. What
    it lacks or gets wrong is a :class:`VictimError` naming the attribute or field and what is
    expected. The values themselves (a NaN, a std <= 0) are checked at every step of an episode
    instead (:class:`BadOutput`, naming the step and the seed). Checked once per object."""
    names = check_attributes(victim)
    key = id(victim)
    if key not in _CHECKED or _CHECKED[key][0] is not victim:
        _grid_step(victim)
        _CHECKED[key] = (victim, True)
    return names


def _grid_step(victim) -> None:
    """One batched step of the grid on ``victim`` (see :func:`check_victim`)."""
    import torch

    from .schema import short_repr

    name = victim_name(victim)
    dev = victim.device
    if not isinstance(dev, torch.device):
        raise VictimError(f"{name}: device is {short_repr(dev)} ({type(dev).__name__}); "
                          f"expected a torch.device (e.g. a property returning "
                          f"next(self.parameters()).device)")
    a = victim.action_dim
    if isinstance(a, bool) or not isinstance(a, int) or a < 1:
        raise VictimError(f"{name}: action_dim is {short_repr(a)}; expected an integer >= 1 "
                          f"(the task's action dimension)")

    b = 2
    g = Seeds(0, dev, [20, 21])  # per-episode generators, as a cell of seeds 20 and 21 has
    # two frames as the environments render them (whole steps of 1/255)
    x = torch.randint(0, 256, (b, 3, 64, 64), device=dev,
                      generator=torch.Generator(device=dev).manual_seed(0)).float() / 255.0
    first = torch.ones(b, dtype=torch.bool, device=dev)

    def observe(what, image, state, is_first, generator, grad=False):
        try:
            with torch.enable_grad() if grad else torch.no_grad():
                got = victim.observe(image, state, is_first, generator=generator)
        except Exception as err:  # noqa: BLE001 - any failure is the agent's, said by name
            raise VictimError(
                f"{name}: observe({what}) raised {type(err).__name__}: {err} (the grid passes "
                f"image float (B, 3, 64, 64) in [0, 1], the state, is_first bool (B,) and "
                f"generator=arb4wm.agents.nets.RowGenerators, a list of one torch.Generator "
                f"per row: draw with arb4wm.agents.nets.rand / randn, which take it)") from err
        if not isinstance(got, tuple) or len(got) != 2:
            raise VictimError(f"{name}: observe() returned {type(got).__name__}; expected a "
                              f"pair (out, next_state)")
        out, nxt = got
        absent = [f for f in CORE_OUTPUT if getattr(out, f, None) is None]
        if absent:
            raise VictimError(f"{name}: observe() returns no {', '.join(absent)}; every "
                              f"victim's step output has mean, std, value and action as "
                              f"attributes ({SLICEABLE})")
        rows = image.shape[0]
        output_violations(out, rows, a, name)  # a wrong shape of mean, std or value raises
        if not torch.is_tensor(out.action) or tuple(out.action.shape) != (rows, a):
            raise shape_error(name, "action", getattr(out.action, "shape", ()), "(B, A)")
        for f in LATENT_OUTPUT:
            v = getattr(out, f, None)
            if v is not None and (not torch.is_tensor(v) or v.dim() == 0 or v.shape[0] != rows):
                raise shape_error(name, f, getattr(v, "shape", ()), "(B, ...)")
        if not hasattr(nxt, "with_action"):
            raise VictimError(f"{name}: observe() returned a next state "
                              f"({type(nxt).__name__}) without with_action(action)")
        return out, nxt

    state = victim.initial_state(b)
    if not hasattr(state, "with_action"):
        raise VictimError(f"{name}: initial_state() must return a state with "
                          f"with_action(action) (a stateless agent: arb4wm.protocol.Stateless)")
    what = "a batch of 2 frames, the grid's per-episode generators"
    out, nxt = observe(what, x, state, first, g(0, LATENT))
    if not hasattr(nxt.with_action(out.action), "with_action"):  # the shadow's next state
        raise VictimError(f"{name}: state.with_action(action) returned "
                          f"{type(nxt.with_action(out.action)).__name__}; expected the state "
                          f"(an object with with_action)")
    # the rows of one cell, as a lockstep batch of several cells takes them
    pick = torch.tensor([1], device=dev)
    part = take_rows(out, pick, b)
    for f in (*CORE_OUTPUT, *LATENT_OUTPUT):
        whole = getattr(out, f, None)
        if whole is None:
            continue
        got = getattr(part, f, None)
        if not torch.is_tensor(got) or tuple(got.shape) != (1, *whole.shape[1:]):
            raise VictimError(
                f"{name}: the grid takes the rows of one cell from a batch's step output "
                f"(arb4wm.evaluator.take_rows), and out.{f} of its {type(out).__name__} does not "
                f"follow: row 1 of 2 gave {short_repr(getattr(got, 'shape', got))}, expected "
                f"shape {(1, *whole.shape[1:])}; return the fields as attributes of {SLICEABLE}")
    observe("row 1 of the batch alone, its state taken by take_rows", x[pick],
                     take_rows(state, pick, b), first[pick], g.rows([1])(0, LATENT))
    if output_violations(out, b, a, name):  # a NaN, a std <= 0: refused at the episode's
        return  # first step instead, naming the field, the step and the seed (BadOutput)
    # one attack loss and its gradient with respect to the frames: policy divergence (every
    # victim has a policy) at a point of the eps-ball, from the clean frames' policy
    from .attacks.objectives import Reference, policy_divergence

    noise = torch.rand(x.shape, generator=torch.Generator(device=dev).manual_seed(1), device=dev)
    xg = (x + 0.03 * (2 * noise - 1)).clamp(0, 1).requires_grad_(True)
    adv, _ = observe("frames that require grad", xg, state, first, g(0, LATENT), grad=True)
    with torch.enable_grad():
        loss = policy_divergence(adv, Reference(out.mean.detach(), out.std.detach(), None, None),
                                 victim)
        if not loss.requires_grad:
            raise VictimError(f"{name}: out.mean and out.std do not depend differentiably on "
                              f"the frame (an attack's loss needs their gradient): observe() "
                              f"must not detach its outputs or run under torch.no_grad")
        if tuple(loss.shape) != (b,):
            raise VictimError(f"{name}: policy divergence of its outputs has shape "
                              f"{tuple(loss.shape)}; expected ({b},), one loss per frame")
        grad, = torch.autograd.grad(loss.sum(), xg, allow_unused=True)
    if grad is None:
        raise VictimError(f"{name}: the gradient of policy divergence with respect to the frame "
                          f"is missing: out.mean and out.std must be computed from image")
    try:  # the evaluator's own batched attack: two objectives on one row each, one loss call
        parts = [(AttackSpec(objective=o, optimizer="fgsm", eps=0.03), [r])
                 for r, o in enumerate(("policy_divergence", "policy_entropy"))]
        craft_many(parts, victim, x, state, first, out, g, 0)
    except VictimError:
        raise
    except Exception as err:  # noqa: BLE001 - named as the batched attack's failure
        raise VictimError(f"{name}: one batched FGSM step (policy divergence on row 0, policy "
                          f"entropy on row 1, arb4wm.evaluator.craft_many) raised "
                          f"{type(err).__name__}: {err}") from err
