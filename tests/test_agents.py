"""The four victims: shapes, loss terms, learning on a fixed batch, gradients, sizes."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from arb4wm.agents import AGENTS, Victim, get_preset, make_agent
from arb4wm.bench import random_batch
from arb4wm.agents.optim import LaProp
from arb4wm.agents.nets import kl_categorical

COMMON = {"dyn", "rep", "reward", "cont", "policy", "value", "repval"}
OWN = {"dreamer": {"decoder"}, "r2dreamer": {"barlow"}, "infonce": {"infonce"},
       "dreamerpro": {"swav", "temp", "norm"}}
# agents.md §1: trained parameters at 12M, action dimension 6
REFERENCE_PARAMS = {"r2dreamer": 11.84e6, "infonce": 11.84e6, "dreamer": 10.49e6,
                    "dreamerpro": 9.42e6}
# a test-sized preset: the tiny architecture, a small batch
SMALL = dataclasses.replace(get_preset("tiny"), batch=3, seq_len=6, imag_starts=8, horizon=4)


make_batch = random_batch


def test_unknown_names_list_the_valid_ones():
    with pytest.raises(ValueError, match="valid agents: dreamer, r2dreamer, infonce, dreamerpro"):
        make_agent("planet", "tiny", "dmc/reacher-easy")
    with pytest.raises(ValueError, match="valid presets: paper, tiny"):
        make_agent("dreamer", "huge", "dmc/reacher-easy")
    with pytest.raises(ValueError, match="unknown task id"):
        make_agent("dreamer", "tiny", "dmc/nope")


@pytest.mark.parametrize("agent_name", AGENTS)
@pytest.mark.slow
def test_paper_preset_parameter_count_matches_reference(agent_name):
    v = Victim(agent_name, get_preset("paper"), 6)
    n = sum(p.numel() for p in v.trainable_parameters())
    assert abs(n - REFERENCE_PARAMS[agent_name]) / REFERENCE_PARAMS[agent_name] < 0.03, n
    # the slow critic (and Dreamer-Pro's EMA copies) are not trained
    assert all(not p.requires_grad for p in v.slow_critic.parameters())


@pytest.mark.parametrize("preset", ["tiny", "paper"])
@pytest.mark.parametrize("agent_name", AGENTS)
@pytest.mark.slow
def test_observe_shapes(agent_name, preset):
    p = get_preset(preset)
    v = make_agent(agent_name, preset, "dmc/reacher-easy", device="cpu")
    a = v.action_dim
    assert a == 2
    state = v.initial_state(2)
    image = torch.rand(2, 3, 64, 64)
    out, nxt = v.observe(image, state, torch.tensor([True, False]))
    f = p.stoch * p.classes + p.deter
    assert out.mean.shape == out.std.shape == out.action.shape == (2, a)
    assert out.value.shape == (2,)
    assert out.z.shape == out.z_probs.shape == out.post_logits.shape == out.prior_logits.shape
    assert out.z.shape == (2, p.stoch, p.classes)
    assert out.h.shape == (2, p.deter) and out.feature.shape == (2, f)
    assert ((out.std >= 0.1) & (out.std <= 1.0)).all() and (out.mean.abs() <= 1).all()
    torch.testing.assert_close(out.z.sum(-1), torch.ones(2, p.stoch))  # one-hot per group
    torch.testing.assert_close(out.z_probs.sum(-1), torch.ones(2, p.stoch))
    assert nxt.stoch.shape == (2, p.stoch, p.classes) and nxt.action.shape == (2, a)
    torch.testing.assert_close(nxt.action, out.mean.detach())


@pytest.mark.parametrize("agent_name", AGENTS)
def test_loss_terms_are_exactly_the_variants_own(agent_name):
    v = Victim(agent_name, SMALL, 2)
    total, metrics = v.loss(make_batch(3, 6, 2))
    diagnostics = {"kl", "actor_std", "return_scale", "imag_return"}
    assert set(metrics) - diagnostics == COMMON | OWN[agent_name]
    assert torch.isfinite(total)


@pytest.mark.parametrize("agent_name", AGENTS)
@pytest.mark.slow
def test_updates_on_a_fixed_batch_reduce_the_world_model_loss(agent_name):
    torch.manual_seed(0)
    p = dataclasses.replace(SMALL, lr=1e-3, warmup=1, proto_freeze_updates=0)
    v = Victim(agent_name, p, 2)
    opt = LaProp(v.trainable_parameters(), lr=p.lr, warmup=p.warmup)
    batch = make_batch(3, 6, 2)
    wm_terms = {"dyn", "rep", "reward", "cont"} | OWN[agent_name]

    def wm_loss():
        torch.manual_seed(1)  # same samples and augmentation for the before/after comparison
        _, m = v.loss(batch)
        return sum(m[k] for k in wm_terms)

    before = wm_loss()
    for _ in range(30):
        loss, _ = v.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        v.after_update()
    after = wm_loss()
    assert after < 0.9 * before, (before, after)
    assert int(v.updates) == 30


@pytest.mark.parametrize("agent_name", AGENTS)
def test_gradients_reach_the_image(agent_name):
    torch.manual_seed(0)
    v = Victim(agent_name, get_preset("tiny"), 2)
    # a non-trivial state: a few clean steps first
    state, first = v.initial_state(2), torch.ones(2, dtype=torch.bool)
    with torch.no_grad():
        for _ in range(3):
            _, state = v.observe(torch.rand(2, 3, 64, 64), state, first)
            first = torch.zeros(2, dtype=torch.bool)
    # the critic's last layer is zero-initialised (value = 0 for any input): give it weights
    torch.nn.init.normal_(v.critic.out.weight, std=0.1)
    quantities = {
        "policy mean": lambda o: o.mean.sum(),
        "value": lambda o: o.value.sum(),
        "z": lambda o: (o.z * torch.arange(o.z.shape[-1])).sum(),
        "posterior-prior KL": lambda o: kl_categorical(o.post_logits, o.prior_logits, 0.01).sum(),
    }
    for name, q in quantities.items():
        image = torch.rand(2, 3, 64, 64, requires_grad=True)
        out, _ = v.observe(image, state, first, generator=torch.Generator().manual_seed(0))
        (grad,) = torch.autograd.grad(q(out), image)
        assert torch.isfinite(grad).all(), name
        assert grad.abs().sum() > 0, f"zero gradient of the {name} w.r.t. the image"


def test_observe_is_deterministic_with_a_generator():
    v = Victim("r2dreamer", get_preset("tiny"), 2)
    image = torch.rand(4, 3, 64, 64)
    outs = [v.observe(image, v.initial_state(4), True, generator=torch.Generator().manual_seed(7))[0]
            for _ in range(2)]
    torch.testing.assert_close(outs[0].z, outs[1].z)
    torch.testing.assert_close(outs[0].mean, outs[1].mean)


@pytest.mark.parametrize("agc,seen", [(0.3, 0.3), (0.0, 1e6), (1e9, 1e6)])
def test_laprop_agc_clips_large_gradients(agc, seen):
    # LaProp's first step moves each coordinate by lr whatever the gradient's scale, so the
    # clipping shows in the second-moment state: v = (1 - b2) g_used^2. With agc 0.3 and
    # ||w|| = 2, ||g_used|| <= 0.6: each of the 4 coordinates 0.3; off (0), or a limit above
    # ||g|| (1e9), leaves g as it is
    w = torch.nn.Parameter(torch.ones(4))
    opt = LaProp([w], lr=0.1, agc=agc, warmup=0)
    w.grad = torch.full((4,), 1e6)
    opt.step()
    b2 = opt.param_groups[0]["betas"][1]
    torch.testing.assert_close(opt.state[w]["v"], torch.full((4,), (1 - b2) * seen**2))
    torch.testing.assert_close(w.detach(), torch.full((4,), 0.9))


@pytest.mark.parametrize("actor_grad", ["dynamics", "reinforce"])
def test_the_actor_loss_trains_the_actor_only(actor_grad):
    # every other loss switched off: the gradient of the policy loss must reach the actor and
    # nothing else — with "dynamics" it flows *through* the frozen world model and critic
    zero = dict(dyn_scale=0.0, rep_scale=0.0, reward_scale=0.0, cont_scale=0.0, value_scale=0.0,
                repval_scale=0.0, barlow_scale=0.0, entropy=0.0)
    p = dataclasses.replace(SMALL, actor_grad=actor_grad, **zero)
    torch.manual_seed(0)
    v = Victim("r2dreamer", p, 2)
    for m in (v.reward_head, v.critic):  # non-zero heads, so returns depend on the actions
        torch.nn.init.normal_(m.out.weight, std=0.1)
    loss, metrics = v.loss(make_batch(3, 6, 2))
    loss.backward()
    actor = [q.grad for q in v.actor.parameters()]
    assert all(g is not None for g in actor) and sum(float(g.abs().sum()) for g in actor) > 0
    for name in ("encoder", "rssm", "reward_head", "cont_head", "critic", "rep"):
        for q in getattr(v, name).parameters():
            assert q.grad is None or float(q.grad.abs().sum()) == 0.0, (actor_grad, name)


def test_actor_grad_is_validated():
    with pytest.raises(ValueError, match="unknown actor_grad 'magic'; valid: reinforce, dynamics"):
        dataclasses.replace(SMALL, actor_grad="magic")
    assert get_preset("paper").actor_grad == "reinforce"  # the paper's protocol


@pytest.mark.heavy
def test_compiled_transition_matches_eager_and_trains():
    """Victim.compile (arb4wm train --compile): same loss and gradients as eager, to float
    rounding; compiling twice is a no-op."""
    tiny = dataclasses.replace(SMALL, deter=64, hidden=32, units=32, cnn_depth=4)
    eager = make_agent("r2dreamer", tiny, "dmc/reacher-easy", device="cpu", seed=0)
    comp = make_agent("r2dreamer", tiny, "dmc/reacher-easy", device="cpu", seed=0).compile()
    fn = comp.rssm.transition
    assert comp.compile().rssm.transition is fn
    batch = make_batch(tiny.batch, tiny.seq_len, eager.action_dim, seed=3)
    losses = []
    for v in (eager, comp):
        torch.manual_seed(7)
        loss, _ = v.loss(batch)
        loss.backward()
        losses.append(loss.detach())
    torch.testing.assert_close(losses[0], losses[1], rtol=1e-4, atol=1e-5)
    for (name, a), b in zip(eager.named_parameters(), comp.parameters()):
        if a.grad is not None:
            torch.testing.assert_close(a.grad, b.grad, rtol=1e-3, atol=1e-5, msg=name)
