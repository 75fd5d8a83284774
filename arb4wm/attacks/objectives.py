"""The five white-box objectives of the paper (Eq. 4-8) and the random baseline.

Each objective maps the attacked step outputs and the clean references to per-sample values
(B,) that the optimizer *maximises*.

Latent drift and the recurrent state: h_t = GRU(z_{t-1}, h_{t-1}, a_{t-1}) does not depend on o_t
(``agents.md`` §2), so ||h_t - h_t^clean||^2 has zero gradient w.r.t. the frame. We take the
recurrent term where the perturbation first reaches it: the next recurrent state
h_{t+1} = GRU(z_t, h_t, a_t), computed from the posterior probabilities of this step, against the
same quantity of the clean shadow. LDA measures the *belief*: both terms take the same action,
a_t^clean, so a perturbation that only changes the action (and
not z_t) shows no drift; the action's own change is what policy divergence measures. That
action is the clean frame's policy mean at the attacked state (``Reference.action``). The
stochastic term uses the posterior probabilities (the expectation of the one-hot sample; the
straight-through gradient of a sample is the gradient of these probabilities).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..agents.nets import kl_categorical, rowwise


@dataclass
class Reference:
    """Clean references for one step, all detached. (B, ...) each."""

    mean: torch.Tensor  # clean-frame policy at the attacked agent's latent state
    std: torch.Tensor
    z_probs: torch.Tensor  # clean shadow posterior probabilities (B, S, K)
    h_next: torch.Tensor  # clean shadow's next recurrent state (B, D)
    action: torch.Tensor | None = None  # the clean-frame policy mean (B, A): LDA's fixed action


def gaussian_kl(mu_p, std_p, mu_q, std_q) -> torch.Tensor:
    """KL(N(mu_p, std_p) || N(mu_q, std_q)) of diagonal Gaussians, summed over the last dim
    (elementwise on padded rows, ``nets.rowwise``: a row's value does not depend on the batch)."""
    return rowwise(_gaussian_kl, mu_p, std_p, mu_q, std_q).sum(-1)


def _gaussian_kl(mu_p, std_p, mu_q, std_q):
    var_p, var_q = std_p.pow(2), std_q.pow(2)
    return torch.log(std_q / std_p) + (var_p + (mu_p - mu_q).pow(2)) / (2 * var_q) - 0.5


def _normal_entropy(mean, std):
    return torch.distributions.Normal(mean, std).entropy()


def next_deter(victim, out, state_deter, action) -> torch.Tensor:
    """h_{t+1} from this step's posterior probabilities, h_t and the action (B, D)."""
    return victim.rssm.transition(out.z_probs, state_deter, action)


def policy_divergence(out, ref: Reference, victim) -> torch.Tensor:
    """Eq. 4: KL(pi_clean || pi_adv)."""
    return gaussian_kl(ref.mean, ref.std, out.mean, out.std)


def policy_entropy(out, ref: Reference, victim) -> torch.Tensor:
    """Eq. 5: H(pi_adv) of the Gaussian policy."""
    return rowwise(_normal_entropy, out.mean, out.std).sum(-1)


def value_suppression(out, ref: Reference, victim) -> torch.Tensor:
    """Eq. 6: -V(f_adv)."""
    return -out.value


def latent_drift(out, ref: Reference, victim) -> torch.Tensor:
    """Eq. 7: ||z_t - z_t^clean||^2 + ||h_{t+1} - h_{t+1}^clean||^2, both h_{t+1} with the
    clean action a_t^clean (see the module doc)."""
    if ref.action is None:
        raise ValueError("latent_drift needs the clean action in its Reference (ref.action)")
    h_next = next_deter(victim, out, out.h, ref.action)
    return (out.z_probs - ref.z_probs).pow(2).sum((-2, -1)) + (h_next - ref.h_next).pow(2).sum(-1)


def dynamics_consistency(out, ref: Reference, victim) -> torch.Tensor:
    """Eq. 8: KL(q(z_t | h_t, o_t) || p(z_t | h_t)) between posterior and prior."""
    return kl_categorical(out.post_logits, out.prior_logits, victim.preset.unimix)


OBJECTIVES = {
    "policy_divergence": policy_divergence,
    "policy_entropy": policy_entropy,
    "value_suppression": value_suppression,
    "latent_drift": latent_drift,
    "dynamics_consistency": dynamics_consistency,
    "random": None,  # uniform noise in the eps-ball: no gradient, no optimizer
}
# Their gradient is zero at delta = 0 (a minimum): the optimizer starts from a random point.
ZERO_GRADIENT_AT_ORIGIN = {"policy_divergence", "latent_drift"}
# The paper's abbreviations.
ABBREVIATIONS = {"policy_divergence": "PDA", "policy_entropy": "PEA", "value_suppression": "VSA",
                 "latent_drift": "LDA", "dynamics_consistency": "DCA", "random": "Random"}


def get_objective(name: str):
    if name not in OBJECTIVES:
        raise ValueError(f"unknown objective {name!r}; valid objectives: {', '.join(OBJECTIVES)}")
    return OBJECTIVES[name]
