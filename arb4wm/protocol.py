"""What the evaluator, the objectives, saliency and the testing interface need from a victim,
so that any agent can be attacked: ours, imported ones, or a user's own (a world model or a
model-free pixel policy).

A victim is any object (no base class to derive from) with

- ``action_dim`` (an int >= 1) and ``device`` (a ``torch.device``, not a string);
- ``initial_state(batch)``: the recurrent state before an episode's first frame: any object
  with ``with_action(action) -> state`` (the evaluator tells the state which action was
  actually taken; a stateless agent uses :class:`Stateless`). When several cells run in one
  batch the evaluator takes a cell's rows of it like those of ``out`` (below), so its tensors
  are batch-first;
- ``observe(image, state, is_first, explore=False, generator=None) -> (out, next_state)``:
  one differentiable step (``out``'s tensors carry the gradient with respect to ``image``).
  ``image``: float ``(B, 3, 64, 64)`` in [0, 1]; ``is_first``: bool ``(B,)``; ``generator``:
  what every random draw of the step must come from, so that an attack's draws are
  reproducible: the evaluator passes per-episode generators
  (``arb4wm.agents.nets.RowGenerators``, a list of one ``torch.Generator`` per row, which
  ``arb4wm.agents.nets.rand`` and ``randn`` take), other callers one ``torch.Generator``.
- ``out`` has, for every agent: ``mean`` and ``std`` ``(B, A)`` (the policy's bounded-normal
  parameters; ``mean`` is the action when evaluating), ``value`` ``(B,)`` and ``action``
  ``(B, A)`` (the action taken), all tensors, as attributes: a dataclass, a named tuple, a
  ``types.SimpleNamespace`` or any object whose ``__dict__`` holds the tensors (the evaluator
  slices it by rows when it runs several cells in one batch; ``__slots__`` or properties
  cannot be sliced).

:func:`check_victim` runs an object through one batched grid step (two frames, the rows a
lockstep batch takes, one attack loss and its gradient) and names what it lacks or gets wrong.

A latent world model adds what two objectives and the per-step diagnostics read: ``z_probs``
``(B, S, K)`` and ``h`` ``(B, D)`` (its stochastic and deterministic state), ``post_logits``
and ``prior_logits`` ``(B, S, K)``; ``rssm.transition(z_probs, h, action)`` (the next h) and
``preset.unimix``. An objective whose parts a victim lacks is not applicable to it:
:func:`require` names the objective, the agent and what is missing, and the grid records such
cells as not applicable instead of failing (``arb4wm.grid``).

To load such an agent from a checkpoint file (grid specs, notebooks, the interface), register
a builder under its name (``arb4wm.agents.register_agent``) in a module that
``ARB4WM_PLUGINS`` names, and save it with ``arb4wm.io.save_checkpoint`` (config with
``agent``, ``task``, ``action_dim``). docs/guide.md, "Your own agent", has the whole example.
"""
from __future__ import annotations


class Stateless:
    """The state of an agent without memory: taking an action changes nothing."""

    def with_action(self, action) -> "Stateless":
        return self


class VictimError(ValueError):
    """An object that does not provide what every victim must."""


class BadOutput(VictimError):
    """A victim's output outside its contract at one step (a NaN value, a std <= 0, a mean
    outside [-1, 1], a wrong shape): the message names the agent, the field, the step and the
    episode seed. A cell whose victim misbehaved is never stored as a result: the grid marks it
    (``<key>.error.json``) and goes on with the others."""

    def __init__(self, message: str, agent=None, field=None, step=None, seed=None):
        super().__init__(message)
        self.agent, self.field, self.step, self.seed = agent, field, step, seed

    def __reduce__(self):  # from a worker process: the message and the fields both
        return type(self), (str(self), self.agent, self.field, self.step, self.seed)


def _shape_error(name, field, got, want) -> BadOutput:
    return BadOutput(f"{name}: observe() returned {field} of shape {tuple(got)}; expected "
                     f"{want} (B = the batch's rows, A = the action dimension)", name, field)


def output_violations(out, batch: int, action_dim: int, name: str = "the victim") -> dict:
    """Check a step output where it enters the evaluator: ``mean`` (B, A) finite in [-1, 1],
    ``std`` (B, A) finite and > 0, ``value`` (B,) finite. A wrong shape raises
    :class:`BadOutput` at once (every row is wrong); otherwise returns ``{field: (bad, what)}``
    for the fields with bad rows: ``bad`` a bool numpy array (B,), ``what`` the expectation."""
    import torch

    found = {}
    for field, shape, rule, what in (
            ("mean", (batch, action_dim), lambda v: torch.isfinite(v) & (v.abs() <= 1),
             "finite and in [-1, 1]"),
            ("std", (batch, action_dim), lambda v: torch.isfinite(v) & (v > 0),
             "finite and > 0"),
            ("value", (batch,), torch.isfinite, "finite")):
        v = getattr(out, field)
        if not torch.is_tensor(v) or tuple(v.shape) != shape:
            raise _shape_error(name, field, getattr(v, "shape", ()),
                               "(B, A)" if len(shape) == 2 else "(B,)")
        ok = rule(v.detach())
        bad = ~(ok.all(-1) if ok.dim() == 2 else ok)
        if bool(bad.any()):
            found[field] = (bad.cpu().numpy(), what)
    return found


class NotApplicable(ValueError):
    """An objective that needs parts of the victim it does not have."""


# the victim's parts each objective reads (attribute paths on the step output / the victim)
NEEDS = {
    "policy_divergence": ("out.mean", "out.std"),
    "policy_entropy": ("out.std",),
    "value_suppression": ("out.value",),
    "latent_drift": ("out.z_probs", "out.h", "victim.rssm.transition"),
    "dynamics_consistency": ("out.post_logits", "out.prior_logits", "victim.preset.unimix"),
    "random": (),
}
CORE_ATTRS = ("action_dim", "device", "initial_state", "observe")
CORE_OUTPUT = ("mean", "std", "value", "action")
_PROBED: dict = {}  # id(victim) -> (victim, set of present output fields)


def victim_name(victim) -> str:
    """How errors name a victim: its agent name, else its class name."""
    return (getattr(victim, "config", None) or {}).get("agent") or type(victim).__name__


def _has(obj, path: str) -> bool:
    for part in path.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            return False
    return True


def _fields(victim) -> set:
    """The step output's fields that are present (not None), from one observe on a blank frame
    (cached per victim object)."""
    key = id(victim)
    if key in _PROBED and _PROBED[key][0] is victim:
        return _PROBED[key][1]
    import torch

    device = victim.device
    image = torch.zeros(1, 3, 64, 64, device=device)
    with torch.no_grad():  # its own generator: the probe leaves torch's global RNG alone
        out, _ = victim.observe(image, victim.initial_state(1),
                                torch.ones(1, dtype=torch.bool, device=device),
                                generator=torch.Generator(device=device).manual_seed(0))
    present = {f for f in (*CORE_OUTPUT, "z_probs", "h", "post_logits", "prior_logits")
               if getattr(out, f, None) is not None}
    _PROBED[key] = (victim, present)
    return present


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
    missing = [a for a in CORE_ATTRS if not hasattr(victim, a)]
    if missing:
        raise VictimError(f"{victim_name(victim)} is not a victim: it lacks {', '.join(missing)} "
                          f"(arb4wm.protocol lists what a victim provides)")
    key = id(victim)
    if key not in _CHECKED or _CHECKED[key][0] is not victim:
        _grid_step(victim)
        _CHECKED[key] = (victim, True)
    return [o for o in NEEDS if missing_parts(victim, o) == []]


_CHECKED: dict = {}  # id(victim) -> (victim, True): passed check_victim
LATENT_OUTPUT = ("z_probs", "h", "post_logits", "prior_logits")
SLICEABLE = ("a dataclass, a named tuple, a types.SimpleNamespace or an object whose __dict__ "
             "holds the tensors")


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
    from .evaluator import LATENT, AttackSpec, Seeds, craft_many, take_rows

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
            raise _shape_error(name, "action", getattr(out.action, "shape", ()), "(B, A)")
        for f in LATENT_OUTPUT:
            v = getattr(out, f, None)
            if v is not None and (not torch.is_tensor(v) or v.dim() == 0 or v.shape[0] != rows):
                raise _shape_error(name, f, getattr(v, "shape", ()), "(B, ...)")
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


def missing_parts(victim, objective: str) -> list[str]:
    """What ``objective`` needs that ``victim`` lacks (empty: it applies)."""
    from .attacks.objectives import get_objective

    get_objective(objective)
    present = _fields(victim)
    return [p for p in NEEDS[objective]
            if (p.startswith("out.") and p[4:] not in present)
            or (p.startswith("victim.") and not _has(victim, p[7:]))]


def require(victim, objective: str) -> None:
    """A :class:`NotApplicable` error naming the objective, the agent and the missing parts,
    unless ``objective`` applies to ``victim``."""
    lacking = missing_parts(victim, objective)
    if lacking:
        raise NotApplicable(f"objective {objective} does not apply to {victim_name(victim)}: it needs "
                            f"{', '.join(lacking)}, which this agent does not have (a latent "
                            f"state and a prior are a world model's)")


def has_latent(victim) -> bool:
    """Whether the victim exposes a latent state (the per-step latent diagnostics need it)."""
    return {"z_probs", "h"} <= _fields(victim)
