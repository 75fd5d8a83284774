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

:func:`arb4wm.check_victim` (in :mod:`arb4wm.evaluator`, which this module is below) runs an
object through one batched grid step (two frames, the rows a lockstep batch takes, one attack
loss and its gradient) and names what it lacks or gets wrong.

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


def shape_error(name, field, got, want) -> BadOutput:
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
            raise shape_error(name, field, getattr(v, "shape", ()),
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


def check_attributes(victim) -> list[str]:
    """The attributes every victim has (:data:`CORE_ATTRS`), and the objectives that apply to
    it (those whose parts it provides). The whole check, one batched grid step included, is
    :func:`arb4wm.check_victim` (``arb4wm.evaluator.check_victim``), which runs this first."""
    missing = [a for a in CORE_ATTRS if not hasattr(victim, a)]
    if missing:
        raise VictimError(f"{victim_name(victim)} is not a victim: it lacks {', '.join(missing)} "
                          f"(arb4wm.protocol lists what a victim provides)")
    return [o for o in NEEDS if missing_parts(victim, o) == []]


LATENT_OUTPUT = ("z_probs", "h", "post_logits", "prior_logits")
SLICEABLE = ("a dataclass, a named tuple, a types.SimpleNamespace or an object whose __dict__ "
             "holds the tensors")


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
