"""The attack sanity checks of docs/design/attack-checks.md, on a tiny victim."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import arb4wm
from arb4wm.agents import make_agent
from arb4wm.agents.nets import kl_categorical
from arb4wm.attacks import (OBJECTIVES, ZERO_GRADIENT_AT_ORIGIN, Reference, apgd, fgsm,
                            make_defense, mifgsm, pgd, pgd_madry, schedule, uniform_noise)
from arb4wm.attacks.objectives import get_objective, next_deter
from arb4wm.evaluator import AttackSpec, one_cpu_thread
from helpers import NARROW

TASK = "dmc/reacher-easy"
PRESET = NARROW  # gradients, not competence
GRADIENT_OBJECTIVES = [o for o in OBJECTIVES if o != "random"]
EPS = 0.03


@pytest.fixture(scope="module")
def victim():
    v = make_agent("r2dreamer", PRESET, TASK, device="cpu", seed=0)
    # zero-initialised heads predict a constant: give the critic weights so V depends on the
    # input, on the bins near zero (|v| < ~10) so values stay on a sensible scale
    torch.manual_seed(1)
    with torch.no_grad():
        w = v.critic.out.weight
        w[112:143] = 0.3 * torch.randn_like(w[112:143])
    return v.eval()


@pytest.fixture(scope="module")
def setting(victim):
    """A fixed latent state after a few real frames, and the next real frames (B = 4)."""
    frames = []
    for seed in range(4):
        env = arb4wm.make_env(TASK, 20 + seed, episode_frames=8)
        fs = [env.reset()] + [env.step(np.zeros(2))[0] for _ in range(3)]
        env.close()
        frames.append(np.stack(fs))
    frames = torch.as_tensor(np.stack(frames, 1)).float() / 255  # (4 steps, B, 3, 64, 64)
    state, first = victim.initial_state(4), torch.ones(4, dtype=torch.bool)
    with torch.no_grad():
        for x in frames[:-1]:
            _, state = victim.observe(x, state, first, generator=torch.Generator().manual_seed(0))
            first = torch.zeros(4, dtype=torch.bool)
    x = frames[-1]
    with torch.no_grad():
        clean, _ = victim.observe(x, state, first, generator=torch.Generator().manual_seed(0))
    ref = Reference(clean.mean, clean.std, clean.z_probs,
                    next_deter(victim, clean, clean.h, clean.mean), clean.mean)
    return x, state, first, ref, clean


def loss_of(victim, setting, objective):
    x, state, first, ref, _ = setting
    fn = get_objective(objective)

    def loss_fn(xa):
        out, _ = victim.observe(xa, state, first, generator=torch.Generator().manual_seed(0))
        return fn(out, ref, victim)

    return loss_fn


def run(opt, loss_fn, x, eps, **kw):
    kw.setdefault("generator", torch.Generator().manual_seed(3))
    return opt(loss_fn, x, eps, **kw)


# --- 1-3: identity and budget ------------------------------------------------------------

@pytest.mark.parametrize("opt", [fgsm, pgd, mifgsm, pgd_madry])
def test_zero_budget_and_zero_steps_are_the_identity(victim, setting, opt):
    x = setting[0]
    loss_fn = loss_of(victim, setting, "policy_entropy")
    assert torch.equal(run(opt, loss_fn, x, 0.0, random_start=True), x)
    if opt is not fgsm:
        assert torch.equal(run(opt, loss_fn, x, EPS, steps=0), x)
        assert torch.equal(run(opt, loss_fn, x, EPS, alpha=0.0), x)


@pytest.mark.parametrize("objective", GRADIENT_OBJECTIVES)
@pytest.mark.parametrize("opt", [fgsm, pgd, mifgsm, pgd_madry, apgd])
def test_budget_and_range(victim, setting, opt, objective):
    x = setting[0]
    kw = {} if opt is apgd else dict(random_start=objective in ZERO_GRADIENT_AT_ORIGIN)
    adv = run(opt, loss_of(victim, setting, objective), x, EPS, **kw)
    assert (adv - x).abs().max() <= EPS + 1e-6
    assert adv.min() >= 0 and adv.max() <= 1
    noisy = uniform_noise(x, EPS, torch.Generator().manual_seed(0))
    assert (noisy - x).abs().max() <= EPS + 1e-6 and noisy.min() >= 0 and noisy.max() <= 1


SHORT_RUN = dict(seeds=[20, 21], episode_frames=12, progress=False, workers=0)


@pytest.fixture(scope="module")
def clean_run(victim):
    """The unattacked short run the identity checks compare against (computed once)."""
    return arb4wm.evaluate(victim, TASK, objective="random", eps=0.0, **SHORT_RUN)


@pytest.mark.skipif((__import__("os").cpu_count() or 1) < 2, reason="needs 2 cores")
@pytest.mark.slow
def test_an_attacked_cell_gives_the_same_numbers_whatever_the_callers_thread_count():
    # a trained victim: on an untrained one the rounding differences never flip a step's sign
    # in so short a run (with the old code this victim's runs differed within 6 steps)
    task = "dmc/cartpole-balance"
    from arb4wm import zoo

    v = zoo.load("dreamerpro", task)
    before = torch.get_num_threads()
    runs = []
    try:
        for n in (2, 1):
            torch.set_num_threads(n)
            runs.append(arb4wm.evaluate(v, task, objective="value_suppression", optimizer="pgd",
                                        eps=0.08, record=2, **SHORT_RUN))
            assert torch.get_num_threads() == n, "the caller's thread count is restored"
    finally:
        torch.set_num_threads(before)
    a, b = runs
    for k in ("value", "policy_kl", "latent_drift"):
        np.testing.assert_array_equal(a.steps[k], b.steps[k])
    np.testing.assert_array_equal(a.frames["delta"], b.frames["delta"])


def test_eps_zero_attack_reproduces_the_clean_run_exactly(victim, clean_run):
    for objective in ("policy_divergence", "value_suppression"):
        res = arb4wm.evaluate(victim, TASK, objective=objective, optimizer="pgd", eps=0.0,
                              **SHORT_RUN)
        assert res.episodes == clean_run.episodes
        assert np.all(res.steps["policy_kl"] == 0) and np.all(res.steps["latent_drift"] == 0)
        assert all(e["attacked_frames"] == 0 and e["max_linf"] == 0 for e in res.episodes)


@pytest.mark.parametrize("objective,optimizer", [("policy_divergence", "pgd"),
                                                 ("latent_drift", "mifgsm")])
def test_a_null_step_through_the_attack_path_leaves_the_run_clean(victim, clean_run, objective,
                                                                  optimizer):
    # eps > 0 schedules every frame, so the attack path runs (the attacker's extra forward
    # passes, the reference, the loop); alpha = 0 makes the step zero (set after the spec is
    # built: AttackSpec refuses a step of 0 from users). The victim's own latent draws must not
    # move for it: each role draws from its own generator
    attack = AttackSpec(objective=objective, optimizer=optimizer, eps=EPS)
    attack.alpha = 0.0
    res = arb4wm.evaluate(victim, TASK, attack=attack, **SHORT_RUN)
    assert all(e["attacked_frames"] == 6 for e in res.episodes)  # the attack path did run
    assert [(e["ret"], e["length"]) for e in res.episodes] == \
        [(e["ret"], e["length"]) for e in clean_run.episodes]
    assert np.all(res.steps["policy_kl"] == 0) and np.all(res.steps["latent_drift"] == 0)
    assert all(e["max_linf"] == 0 for e in res.episodes)


# --- 4: temporal masks -----------------------------------------------------------------------

def test_temporal_masks_are_exact():
    np.testing.assert_array_equal(schedule("full", 6), [1, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(schedule("first_half", 6), [1, 1, 1, 0, 0, 0])
    np.testing.assert_array_equal(schedule("second_half", 6), [0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(schedule("sparse", 7, 3), [1, 0, 0, 1, 0, 0, 1])
    np.testing.assert_array_equal(schedule("sparse", 9, 1), schedule("full", 9))
    assert schedule("first_half", 5).sum() + schedule("second_half", 5).sum() == 5


@pytest.mark.parametrize("mode,n", [("first_half", None), ("second_half", None), ("sparse", 2),
                                    ("sparse", 1)])
def test_evaluator_perturbs_only_the_scheduled_frames(victim, mode, n):
    res = arb4wm.evaluate(victim, TASK, seeds=[20, 21], objective="policy_entropy",
                          optimizer="fgsm", eps=EPS, mode=mode, n=n, episode_frames=12,
                          progress=False, workers=0, record=2)
    mask = schedule(mode, 6, n).astype(bool)
    # what the victim was shown, frame by frame: perturbed exactly on the scheduled frames
    # (independent of the evaluator's own bookkeeping, which the next lines check against it)
    shown = np.abs(res.frames["delta"].astype(np.float32)).max(axis=(2, 3, 4))  # (2, 6)
    np.testing.assert_array_equal(shown > 0, np.stack([mask, mask]))
    assert shown.max() <= EPS + 1e-3  # float16 storage
    np.testing.assert_array_equal(res.steps["attacked"], np.stack([mask, mask]).astype(float))
    assert all(e["attacked_frames"] == mask.sum() for e in res.episodes)
    assert all(0 < e["max_linf"] <= EPS + 1e-6 for e in res.episodes)
    # before the first attacked frame the attacked agent is the clean shadow, after it not
    first = int(np.argmax(mask))
    assert np.all(res.steps["policy_kl"][:, :first] == 0)
    assert np.all(res.steps["policy_kl"][:, first] > 0)


def test_timed_mode_spends_the_sparse_budget_where_the_victim_is_most_sensitive():
    from arb4wm.attacks.temporal import Timing, budget

    assert budget(8, 4) == schedule("sparse", 8, 4).sum() == 2
    assert budget(7, 3) == schedule("sparse", 7, 3).sum() == 3
    # two episodes of 8 steps, K = 2: the first has two spikes, the second only decreases
    c = np.array([[1, 5, 0, 9, 0, 0, 0, 0], [8, 7, 6, 5, 4, 3, 2, 1]], float)
    timing = Timing(2, 8, 4)
    chosen = np.stack([timing.decide(t, c[:, t]) for t in range(8)], 1)
    # the first spends its budget at its spikes (each at least the 3/4-quantile of its past);
    # the second never rises above its past, so its budget is spent on the last two steps
    np.testing.assert_array_equal(chosen[0], [0, 1, 0, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(chosen[1], [0, 0, 0, 0, 0, 0, 1, 1])
    # n = 1 is the full-frame mode; a finished episode spends nothing
    full = Timing(1, 5, 1)
    assert all(full.decide(t, [0.0]) for t in range(5))
    done = Timing(2, 4, 2)
    assert not done.decide(3, [1.0, 1.0], live=np.array([False, True]))[0]
    assert list(done.left) == [2, 1]  # the live one was forced: 2 left, 1 step to go


@pytest.mark.slow
def test_timed_mode_attacks_as_many_steps_as_sparse_and_decides_per_episode(victim):
    kw = dict(objective="policy_entropy", optimizer="fgsm", eps=EPS, n=3, episode_frames=12,
              progress=False, workers=0, record=3)
    seeds = [20, 21, 22]
    timed = arb4wm.evaluate(victim, TASK, seeds=seeds, mode="timed", **kw)
    sparse = arb4wm.evaluate(victim, TASK, seeds=seeds, mode="sparse", **kw)
    assert [e["attacked_frames"] for e in timed.episodes] == \
        [e["attacked_frames"] for e in sparse.episodes] == [2, 2, 2]  # ceil(6 / 3)
    # the victim was shown a perturbation exactly at the steps the evaluator reports attacked
    shown = np.abs(timed.frames["delta"]).max(axis=(2, 3, 4)) > 0  # (3, 6)
    np.testing.assert_array_equal(shown, timed.steps["attacked"] == 1)
    assert timed.steps["attacked"].sum() == 6
    assert len({tuple(row) for row in timed.steps["attacked"]}) > 1  # each chose its own steps
    # an episode's choice is its own: alone it chooses the same steps and gets the same numbers
    alone = arb4wm.evaluate(victim, TASK, seeds=[21], mode="timed", **dict(kw, record=1))
    np.testing.assert_array_equal(alone.steps["attacked"][0], timed.steps["attacked"][1])
    assert alone.episodes[0] == timed.episodes[1]
    with pytest.raises(ValueError, match="timed mode needs an integer n >= 1"):
        AttackSpec(mode="timed")


# --- 6-9, 15: strength and direction --------------------------------------------------------

@pytest.mark.parametrize("objective", GRADIENT_OBJECTIVES)
@pytest.mark.slow
def test_pgd_beats_fgsm_and_random_and_moves_its_quantity(victim, setting, objective):
    x = setting[0]
    loss_fn = loss_of(victim, setting, objective)
    rs = objective in ZERO_GRADIENT_AT_ORIGIN
    x_f = run(fgsm, loss_fn, x, EPS, random_start=rs)
    x_p = run(pgd, loss_fn, x, EPS, random_start=rs)
    with torch.no_grad():
        base, f, p = loss_fn(x), loss_fn(x_f), loss_fn(x_p)
        noise = torch.stack([loss_fn(uniform_noise(x, EPS, torch.Generator().manual_seed(s)))
                             for s in range(5)]).max(0).values
    assert p.mean() >= f.mean() - 1e-6, "iterative is at least single-step (check 6)"
    assert p.mean() > noise.mean(), "the gradient attack beats random noise (check 9)"
    # check 15: each objective moves its own quantity the expected way from the clean frame (on
    # average: the forward pass uses one-hot latent samples, so single samples can jump)
    assert p.mean() > base.mean(), (objective, base, p)


@pytest.mark.slow
def test_objective_directions_in_their_own_terms(victim, setting):
    x, state, first, ref, clean = setting
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731

    def attacked(objective):
        adv = run(pgd, loss_of(victim, setting, objective), x, EPS,
                  random_start=objective in ZERO_GRADIENT_AT_ORIGIN)
        with torch.no_grad():
            return victim.observe(adv, state, first, generator=g())[0]

    ent = lambda o: torch.distributions.Normal(o.mean, o.std).entropy().sum(-1)  # noqa: E731
    assert ent(attacked("policy_entropy")).mean() > ent(clean).mean()
    assert attacked("value_suppression").value.mean() < clean.value.mean()
    pp = lambda o: kl_categorical(o.post_logits, o.prior_logits, 0.01)  # noqa: E731
    assert pp(attacked("dynamics_consistency")).mean() > pp(clean).mean()
    # drift and divergence are > 0 for any perturbation: in their own terms they must beat
    # uniform noise of the same budget (the best of 5 draws), not just be positive
    with torch.no_grad():
        noisy = [victim.observe(uniform_noise(x, EPS, torch.Generator().manual_seed(s)), state,
                                first, generator=g())[0] for s in range(5)]
    zd = lambda o: (o.z_probs - clean.z_probs).pow(2).sum((-2, -1))  # noqa: E731
    assert zd(attacked("latent_drift")).mean() > max(zd(o).mean() for o in noisy)
    pk = lambda o: arb4wm.attacks.gaussian_kl(clean.mean, clean.std, o.mean, o.std)  # noqa: E731
    assert pk(attacked("policy_divergence")).mean() > max(pk(o).mean() for o in noisy)


@pytest.mark.parametrize("objective", sorted(ZERO_GRADIENT_AT_ORIGIN))
def test_zero_gradient_objectives_start_randomly_and_move(victim, setting, objective):
    x = setting[0]
    loss_fn = loss_of(victim, setting, objective)
    xr = x.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(loss_fn(xr).sum(), xr)
    assert grad.abs().max() < 1e-6, "the gradient vanishes at delta = 0"
    adv = run(fgsm, loss_fn, x, EPS, random_start=True)
    assert (adv - x).abs().amax((1, 2, 3)).min() > 0  # check 8: delta != 0 for every sample


def test_more_pgd_steps_of_a_smaller_size_lose_little(victim, setting):
    # the loop returns the last iterate (the reference formulation, no best-iterate tracking)
    x = setting[0]
    loss_fn = loss_of(victim, setting, "policy_entropy")
    x10 = run(pgd, loss_fn, x, EPS, steps=10)
    x20 = run(pgd, loss_fn, x, EPS, steps=20, alpha=EPS / 20)
    with torch.no_grad():
        ten, twenty = loss_fn(x10).mean(), loss_fn(x20).mean()
    assert twenty >= 0.9 * ten  # check 7: doubling the steps gains little, loses nothing much


def test_mifgsm_moves_a_sample_whose_first_gradient_is_zero():
    # the first iteration sees a flat loss (gradient exactly 0), the later ones a slope: the
    # sample must move (a 0/0 normalisation once froze it at x for the whole loop)
    calls = []

    def loss_fn(xa):
        calls.append(1)
        slope = 0.0 if len(calls) == 1 else 1.0
        return slope * xa.sum((1, 2, 3))

    x = torch.full((2, 3, 8, 8), 0.5)
    adv = mifgsm(loss_fn, x, EPS, steps=5)
    assert len(calls) == 5
    torch.testing.assert_close(adv, torch.full_like(x, 0.5 + 4 * EPS / 10))


# --- 10-12: defenses ----------------------------------------------------------------------------

def test_bpda_gives_a_gradient_through_jpeg_and_median(victim, setting):
    x = setting[0]
    for name in ("jpeg", "median"):
        d = make_defense(name)
        xr = x.clone().requires_grad_(True)
        y = d.surrogate(xr)
        torch.testing.assert_close(y, d.apply(x))  # forward = the defense
        out, _ = victim.observe(y, setting[1], setting[2])
        (grad,) = torch.autograd.grad(out.mean.sum(), xr)
        assert grad.abs().sum() > 0, name
    # without BPDA the JPEG pipeline gives no gradient at all
    xr = x.clone().requires_grad_(True)
    assert not make_defense("jpeg").apply(xr).requires_grad


def test_defenses_change_the_frame_and_keep_the_range(setting):
    x = setting[0]
    for name, params in (("jpeg", {"quality": 30}), ("median", {"kernel": 3}),
                         ("noise", {"sigma": 0.1})):
        y = make_defense(name, **params).apply(x, torch.Generator().manual_seed(0))
        assert y.shape == x.shape and y.min() >= 0 and y.max() <= 1
        assert (y - x).abs().mean() > 1e-4, name


@pytest.mark.slow
def test_eot_on_a_deterministic_pipeline_equals_the_plain_attack(victim):
    kw = dict(seeds=[20, 21], objective="policy_entropy", optimizer="pgd", eps=EPS,
              defense="median", adaptive=True, episode_frames=8, progress=False, workers=0)
    one = arb4wm.evaluate(victim, TASK, eot_samples=1, **kw)
    four = arb4wm.evaluate(victim, TASK, eot_samples=4, **kw)
    assert one.episodes == four.episodes
    np.testing.assert_allclose(one.steps["policy_kl"], four.steps["policy_kl"], rtol=1e-5)


@pytest.mark.slow
def test_adaptive_attack_is_at_least_as_strong_on_its_objective(victim, setting):
    x, state, first, ref, _ = setting
    d = make_defense("jpeg", quality=50)
    fn = get_objective("policy_entropy")

    def defended_loss(xa, through):
        seen = d.surrogate(xa) if through else xa
        out, _ = victim.observe(seen, state, first, generator=torch.Generator().manual_seed(0))
        return fn(out, ref, victim)

    naive = run(pgd, lambda xa: defended_loss(xa, False), x, EPS)
    adaptive = run(pgd, lambda xa: defended_loss(xa, True), x, EPS)
    with torch.no_grad():
        assert defended_loss(adaptive, True).mean() >= defended_loss(naive, True).mean()


# --- evaluator: transfer, determinism, bad input ---------------------------------------------

@pytest.mark.slow
def test_transfer_and_determinism(victim):
    source = make_agent("infonce", PRESET, TASK, device="cpu", seed=5).eval()
    kw = dict(seeds=[20, 21], objective="policy_entropy", optimizer="mifgsm", eps=EPS,
              episode_frames=8, progress=False, workers=0, seed=11)
    a = arb4wm.evaluate(victim, TASK, source=source, **kw)
    b = arb4wm.evaluate(victim, TASK, source=source, **kw)
    assert a.episodes == b.episodes
    np.testing.assert_array_equal(a.steps["policy_kl"], b.steps["policy_kl"])
    assert a.config["source"] == "infonce" and all(e["attacked_frames"] == 4 for e in a.episodes)
    assert np.nanmax(a.steps["policy_kl"]) > 0, "the source's perturbation reaches the target"
    noisy = arb4wm.evaluate(victim, TASK, seeds=[20, 21], objective="random", eps=EPS,
                            defense="noise", episode_frames=8, progress=False, workers=0)
    again = arb4wm.evaluate(victim, TASK, seeds=[20, 21], objective="random", eps=EPS,
                            defense="noise", episode_frames=8, progress=False, workers=0)
    assert noisy.episodes == again.episodes


@pytest.mark.slow
def test_the_transfer_attacker_never_reads_the_victims_latent_draw(victim, monkeypatch):
    """A transfer source crafts from its own latent stream: re-keying the victim's LATENT
    stream leaves the first frame's perturbation bitwise unchanged (it changed before protocol
    7, when the source's shadow pass drew from the victim's stream)."""
    import arb4wm.evaluator as ev

    source = make_agent("r2dreamer", PRESET, TASK, device="cpu", seed=5).eval()
    kw = dict(seeds=[20, 21], objective="policy_divergence", optimizer="fgsm", eps=EPS,
              episode_frames=4, progress=False, workers=0, seed=3, record=2)
    a = arb4wm.evaluate(victim, TASK, source=source, **kw)
    monkeypatch.setattr(ev, "LATENT", 99)  # the victim's draw, re-keyed
    b = arb4wm.evaluate(victim, TASK, source=source, **kw)
    white = arb4wm.evaluate(victim, TASK, **kw)
    monkeypatch.setattr(ev, "LATENT", 0)
    white_again = arb4wm.evaluate(victim, TASK, **kw)
    assert np.abs(a.frames["delta"][:, 0]).max() > 0, "the source attacks frame 0"
    np.testing.assert_array_equal(a.frames["delta"][:, 0], b.frames["delta"][:, 0])
    # the re-keying reaches the victim (so the check above could fail): its white-box delta moves
    assert not np.array_equal(white.frames["delta"][:, 0], white_again.frames["delta"][:, 0]) \
        or not np.array_equal(white.steps["value"], white_again.steps["value"])


def test_bad_input_names_the_value_and_the_choices(victim):
    with pytest.raises(ValueError, match=r"eps=1.5 outside \[0, 1\]"):
        AttackSpec(eps=1.5)
    with pytest.raises(ValueError, match="valid objectives: policy_divergence"):
        AttackSpec(objective="confusion")
    with pytest.raises(ValueError, match="valid optimizers: fgsm, pgd, mifgsm"):
        AttackSpec(optimizer="cw")
    with pytest.raises(ValueError, match="valid modes: full, first_half, second_half, sparse"):
        AttackSpec(mode="middle")
    with pytest.raises(ValueError, match="n >= 1"):
        AttackSpec(mode="sparse", n=0)
    with pytest.raises(ValueError, match="valid defenses: jpeg, median, noise"):
        AttackSpec(defense="blur")
    with pytest.raises(ValueError, match="unknown parameter"):
        AttackSpec(defense="jpeg", defense_params={"sigma": 1})
    other = make_agent("dreamer", PRESET, "dmc/walker-walk", device="cpu")
    with pytest.raises(ValueError, match="action dimension 6.*2"):
        arb4wm.evaluate(victim, TASK, source=other, eps=EPS, seeds=[20], episode_frames=4,
                        progress=False, workers=0)


# --- 16: an independent reference ---------------------------------------------------------

def test_optimizers_agree_with_torchattacks():
    torchattacks = pytest.importorskip("torchattacks")
    torch.manual_seed(0)
    model = torch.nn.Sequential(
        torch.nn.Conv2d(3, 8, 3, padding=1), torch.nn.ReLU(), torch.nn.MaxPool2d(2),
        torch.nn.Conv2d(8, 8, 3, padding=1), torch.nn.ReLU(), torch.nn.AdaptiveAvgPool2d(1),
        torch.nn.Flatten(), torch.nn.Linear(8, 5)).double().eval()
    x = torch.rand(6, 3, 16, 16, dtype=torch.float64)
    y = torch.randint(0, 5, (6,))
    loss_fn = lambda xa: torch.nn.functional.cross_entropy(model(xa), y, reduction="none")  # noqa: E731
    eps, alpha = 8 / 255, 2 / 255
    ours = {
        "fgsm": fgsm(loss_fn, x, eps),
        "pgd": pgd(loss_fn, x, eps, alpha=alpha, steps=10, random_start=False),
        "mifgsm": mifgsm(loss_fn, x, eps, alpha=alpha, steps=10, decay=1.0),
    }
    theirs = {
        "fgsm": torchattacks.FGSM(model, eps=eps)(x, y),
        "pgd": torchattacks.PGD(model, eps=eps, alpha=alpha, steps=10, random_start=False)(x, y),
        "mifgsm": torchattacks.MIFGSM(model, eps=eps, alpha=alpha, steps=10, decay=1.0)(x, y),
    }
    for name in ours:
        assert (ours[name] - x).abs().max() > 0, name
        torch.testing.assert_close(ours[name], theirs[name].to(x.dtype), atol=1e-5, rtol=0)


@pytest.mark.slow
def test_apgd_agrees_with_torchattacks():
    """APGD (Croce & Hein 2020) against torchattacks.APGD(loss="ce") from the same random
    start: the same adversarial examples, with one restart and with three (torchattacks'
    ``best_loss`` mode keeps each sample's best loss over restarts, as ours does; it seeds
    nothing in that mode, so the test seeds its global generator)."""
    torchattacks = pytest.importorskip("torchattacks")
    for seed, steps, restarts in ((0, 20, 1), (1, 20, 3), (2, 100, 1)):
        torch.manual_seed(seed)
        model = torch.nn.Sequential(
            torch.nn.Conv2d(3, 8, 3, padding=1), torch.nn.ReLU(), torch.nn.MaxPool2d(2),
            torch.nn.Conv2d(8, 8, 3, padding=1), torch.nn.ReLU(), torch.nn.AdaptiveAvgPool2d(1),
            torch.nn.Flatten(), torch.nn.Linear(8, 5)).eval()
        x, y = torch.rand(16, 3, 16, 16), torch.randint(0, 5, (16,))
        loss_fn = lambda xa: torch.nn.functional.cross_entropy(model(xa), y, reduction="none")  # noqa: E731,B023
        ours = apgd(loss_fn, x, 8 / 255, steps=steps, restarts=restarts,
                    generator=torch.Generator().manual_seed(seed))
        torch.manual_seed(seed)
        their_loss, theirs = torchattacks.APGD(model, eps=8 / 255, steps=steps, seed=seed,
                                               n_restarts=restarts, loss="ce").perturb(
            x, y, best_loss=True)
        torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=0)
        assert (ours - x).abs().max() <= 8 / 255 + 1e-7
        torch.testing.assert_close(loss_fn(ours).detach(), their_loss, atol=1e-5, rtol=0)


def test_apgd_checkpoints_follow_the_paper():
    """p_0 = 0, p_1 = 0.22, p_j+1 = p_j + max(p_j - p_j-1 - 0.03, 0.06): after iterates 22,
    41, 57, 70, 80, 87, 93 and 99 of 100 (0-based: one less)."""
    from arb4wm.attacks.optimizers import apgd_checkpoints

    assert [i + 1 for i in apgd_checkpoints(100)] == [22, 41, 57, 70, 80, 87, 93, 99]
    assert apgd_checkpoints(10) == list(range(1, 10))  # periods of 2, then 1


def test_apgd_keeps_its_best_iterate_and_restarts_only_help(victim, setting):
    x = setting[0]
    loss_fn = loss_of(victim, setting, "policy_divergence")
    one = apgd(loss_fn, x, EPS, steps=6, restarts=1, generator=torch.Generator().manual_seed(3))
    three = apgd(loss_fn, x, EPS, steps=6, restarts=3, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        l1, l3 = loss_fn(one), loss_fn(three)
    assert (l3 >= l1).all() and (l1 > 0).all()
    assert torch.equal(apgd(loss_fn, x, 0.0, steps=6), x)


def _share_at_budget(adv, x, eps):
    return float(((adv - x).abs() >= eps - 1e-6).float().mean())


def test_the_strong_setting_uses_the_budget_for_objectives_that_start_at_random(victim, setting):
    """PDA starts from a random point (its gradient is zero at delta = 0), and the paper's 10
    steps of eps / 10 move a pixel at most eps in all, so from a start near -eps it cannot
    reach +eps. Under the strong setting (PGD of 2.5 eps / 10, APGD) PDA leaves at least as
    large a share of pixels at |delta| = eps as PEA-PGD does, and more than its paper PGD.
    (Measured on zoo victims, the paper's PGD leaves few pixels at the bound for every
    objective, 2-28%, since the gradient's signs flip between steps; the strong setting 17-60%.)"""
    x = setting[0]
    pda, pea = (loss_of(victim, setting, o) for o in ("policy_divergence", "policy_entropy"))
    paper_pda = _share_at_budget(run(pgd, pda, x, EPS, random_start=True), x, EPS)
    paper_pea = _share_at_budget(run(pgd, pea, x, EPS), x, EPS)
    for opt, kw in ((pgd_madry, dict(random_start=True)), (apgd, {})):
        share = _share_at_budget(run(opt, pda, x, EPS, **kw), x, EPS)
        assert share >= paper_pea and share > paper_pda, (opt.__name__, share, paper_pea,
                                                          paper_pda)


def test_attack_specs_of_the_new_optimizers():
    a = AttackSpec(objective="policy_entropy", optimizer="pgd_madry", eps=0.04)
    assert a.steps == 10 and a.alpha == pytest.approx(0.01)
    b = AttackSpec(objective="policy_entropy", optimizer="apgd", eps=0.04)
    assert b.steps == 10 and b.alpha is None and b.restarts == 2
    with pytest.raises(ValueError, match="apgd adapts its own step"):
        AttackSpec(optimizer="apgd", eps=0.04, alpha=0.01)
    with pytest.raises(ValueError, match="restarts=3 is only used by optimizer 'apgd'"):
        AttackSpec(optimizer="pgd", eps=0.04, restarts=3)
    with pytest.raises(ValueError, match="restarts"):
        AttackSpec(optimizer="apgd", eps=0.04, restarts=0)
    from arb4wm.attacks import check_setting

    assert check_setting("strong") == ("fgsm", "apgd")  # one single-step, one iterative
    with pytest.raises(ValueError, match="unknown attack setting 'fast'; valid settings: paper, "
                                         "strong"):
        check_setting("fast")


def test_an_apgd_cell_runs_through_the_evaluator(victim):
    r = arb4wm.evaluate(victim, TASK, objective="policy_divergence", optimizer="apgd", eps=EPS,
                        steps=3, restarts=2, **SHORT_RUN)
    assert all(0 < e["max_linf"] <= EPS + 1e-6 for e in r.episodes)
    assert r.config["optimizer"] == "apgd" and r.config["restarts"] == 2


# --- evaluation validity (issue 21) ----------------------------------------------------------

def _spy_generators(monkeypatch, victim, defense=None):
    """Record the seed of every generator the attack hands to ``victim.observe`` (and to the
    defense's surrogate), tagged with whether it was called under autograd (an optimizer
    iteration) or not."""
    seen = dict(observe=[], surrogate=[])
    observe = victim.observe

    def spy(image, state, first, *a, generator=None, **kw):
        seen["observe"].append((generator.initial_seed() if generator is not None else None,
                                image.requires_grad))
        return observe(image, state, first, *a, generator=generator, **kw)

    monkeypatch.setattr(victim, "observe", spy)
    if defense is not None:
        surrogate = defense.surrogate

        def spy_sur(x, generator=None):
            seen["surrogate"].append(generator.initial_seed())
            return surrogate(x, generator)

        monkeypatch.setattr(defense, "surrogate", spy_sur)
    return seen


@pytest.mark.parametrize("objective", ["policy_divergence", "value_suppression"])
@pytest.mark.slow
def test_the_attacker_does_not_know_the_victims_latent_draw(victim, setting, objective,
                                                            monkeypatch):
    """The victim's own observation (and the shadow's) at step t use g(t, LATENT); the attack's
    clean reference and its iterations must draw their own latent noise (failed before: every
    iteration used g(t, LATENT)). eps = 0 still reproduces the clean run (tested above)."""
    from arb4wm.evaluator import LATENT, craft, Seeds

    x, state, first, _, clean = setting
    g = Seeds(7, victim.device)
    victims_draw = g(3, LATENT).initial_seed()
    seen = _spy_generators(monkeypatch, victim)
    craft(AttackSpec(objective=objective, optimizer="pgd", eps=EPS), victim, x, state, first,
           clean, g, 3)
    seeds = [s for s, _ in seen["observe"]]
    assert len(seeds) == 1 + 10  # the clean reference, then one draw per iteration
    assert victims_draw not in seeds
    assert len(set(seeds)) == 11, "the reference and every iteration draw afresh"
    # EOT over the latent: latent_samples draws per iteration, all different
    seen["observe"].clear()
    craft(AttackSpec(objective=objective, optimizer="pgd", eps=EPS, latent_samples=2), victim,
           x, state, first, clean, g, 3)
    seeds = [s for s, _ in seen["observe"]]
    assert len(seeds) == 1 + 10 * 2 and len(set(seeds)) == 21 and victims_draw not in seeds


@pytest.mark.slow
def test_eot_draws_fresh_defense_samples_at_every_iteration(victim, setting, monkeypatch):
    """EOT over a random defense: 10 PGD iterations x 8 samples = 80 different draws (failed
    before: the same 8 draws g(t, EOT + j) at every iteration), none of them the defense's own
    draw of the frame the victim sees."""
    from arb4wm.evaluator import DEFENSE, craft, Seeds

    x, state, first, _, clean = setting
    g = Seeds(7, victim.device)
    spec = AttackSpec(objective="policy_entropy", optimizer="pgd", eps=EPS, defense="noise",
                      adaptive=True)
    seen = _spy_generators(monkeypatch, victim, spec.defense_obj)
    craft(spec, victim, x, state, first, clean, g, 3)
    draws = seen["surrogate"]
    assert len(draws) == 10 * spec.eot_samples == 80
    assert len(set(draws)) == 80
    assert set(draws[:8]).isdisjoint(draws[8:16])  # iteration 1 and 2 differ
    assert g(3, DEFENSE).initial_seed() not in draws


def test_latent_drift_measures_the_belief_not_the_action(victim, setting):
    """Eq. 7 with z fixed: a change of the policy mean alone is no drift (failed before: the
    attacked h_{t+1} took the attacked policy mean, the reference the clean one)."""
    _, _, _, ref, clean = setting
    moved = dataclasses.replace(clean, mean=clean.mean + 0.5)
    drift = get_objective("latent_drift")(moved, ref, victim)
    torch.testing.assert_close(drift, torch.zeros_like(drift), atol=1e-10, rtol=0)
    # a change of the belief still counts
    other = dataclasses.replace(clean, z_probs=clean.z_probs.flip(-1))
    assert (get_objective("latent_drift")(other, ref, victim) > 0).all()


def test_latent_samples_is_validated():
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="latent_samples"):
            AttackSpec(objective="policy_entropy", eps=EPS, latent_samples=bad)


def test_recorded_perturbations_are_exact_and_within_the_budget(victim):
    """record=k keeps delta as the victim saw it: float32, ||delta||_inf <= eps, and obs + delta
    gives back the attacked frame (float16 rounded it by ~6e-5 at eps = 0.16, past the bound)."""
    res = arb4wm.evaluate(victim, TASK, seeds=[20], objective="policy_entropy", optimizer="fgsm",
                          eps=0.16, episode_frames=6, progress=False, workers=0, record=1)
    delta = res.frames["delta"]
    assert delta.dtype == np.float32
    assert np.abs(delta).max() <= 0.16 + 1e-7 and np.abs(delta).max() > 0.15
    attacked = res.frames["obs"].astype(np.float32) / 255 + delta
    assert attacked.min() >= -1e-7 and attacked.max() <= 1 + 1e-7


@pytest.mark.slow
def test_an_episodes_numbers_do_not_depend_on_its_place_in_the_batch(victim):
    """Every draw of an episode comes from its own seed's generators (before: latent noise was
    drawn per batch row, so seed 20 scored differently at position 0 and 1). A permuted seed
    list, or other seeds beside it in a batch of the same size, give the same per-episode
    numbers; repeated seeds are refused."""
    kw = dict(objective="policy_divergence", optimizer="pgd", eps=EPS, episode_frames=12,
              progress=False, workers=0, defense="noise", adaptive=True, eot_samples=2)
    runs = [arb4wm.evaluate(victim, TASK, seeds=s, **kw) for s in ([20, 21], [21, 20], [22, 20])]
    by_seed = [{e["seed"]: e for e in r.episodes} for r in runs]
    assert by_seed[0][20] == by_seed[1][20] == by_seed[2][20]
    assert by_seed[0][21] == by_seed[1][21]
    np.testing.assert_array_equal(runs[0].steps["policy_kl"][0], runs[1].steps["policy_kl"][1])
    np.testing.assert_array_equal(runs[0].steps["policy_kl"][0], runs[2].steps["policy_kl"][1])
    with pytest.raises(ValueError, match=r"seed\(s\) \[20\] appear more than once"):
        arb4wm.evaluate(victim, TASK, seeds=[20, 20], **kw)


def _zoo_victim():
    from arb4wm import zoo

    return zoo.load("dreamer", "dmc/cartpole-balance")


def test_a_rows_outputs_and_input_gradient_do_not_depend_on_the_batch_size():
    """The CPU matrix kernels rounded a row differently in a 1-, 5- or 20-row call (~1e-6 in
    the outputs, more in the gradient an attack follows); the dense layers now pad their rows
    (nets.ROW_BLOCK), so a row gives identical numbers in any batch, at any place in it."""
    from arb4wm.evaluator import Seeds

    v = _zoo_victim()
    torch.manual_seed(0)
    n = 21
    x = torch.rand(n, 3, 64, 64)
    st = v.initial_state(n)
    st = type(st)(torch.rand_like(st.stoch), torch.randn_like(st.deter), torch.rand_like(st.action))
    first = torch.zeros(n, dtype=torch.bool)
    seeds = list(range(100, 100 + n))

    def rows(i, j):
        xi = x[i:j].clone().requires_grad_(True)
        part = type(st)(st.stoch[i:j], st.deter[i:j], st.action[i:j])
        out, nxt = v.observe(xi, part, first[i:j], generator=Seeds(0, v.device, seeds[i:j])(0, 0))
        h_next = v.rssm.transition(out.z_probs, out.h, out.mean)
        loss = out.value + out.mean.sum(-1) + out.post_logits.sum((1, 2)) + h_next.sum(-1)
        (grad,) = torch.autograd.grad(loss.sum(), xi)
        return torch.cat([out.mean, out.value[:, None], out.h, out.post_logits.flatten(1),
                          h_next, grad.flatten(1)], 1).detach()

    with one_cpu_thread(v.device):
        whole = rows(0, n)
        for i, j in [(0, 1), (7, 8), (20, 21), (3, 8), (0, 16), (2, 18), (5, 20)]:
            torch.testing.assert_close(rows(i, j), whole[i:j], rtol=0, atol=0,
                                       msg=lambda m, i=i, j=j: f"rows {i}:{j}: {m}")


@pytest.mark.parametrize("agent_task", [("infonce", "dmc/reacher-easy"),
                                        ("dreamerpro", "metaworld/reach")])
def test_each_objective_and_its_gradient_do_not_depend_on_the_batch_size(agent_task):
    """The policy head's std, the KL and entropy objectives and every objective's input
    gradient, for a row alone and among 70: the elementwise kernels round the elements left
    over after their vectorised chunks differently, so before ``nets.rowwise`` a zoo victim's
    std, policy KL and policy-divergence gradient depended on the batch size (both victims
    here failed)."""
    from arb4wm import zoo
    from arb4wm.evaluator import Seeds, attack_reference

    v = zoo.load(*agent_task)
    torch.manual_seed(0)
    n = 70
    x = torch.rand(n, 3, 64, 64)
    st = v.initial_state(n)
    st = type(st)(torch.rand_like(st.stoch), torch.randn_like(st.deter),
                  torch.rand_like(st.action) * 2 - 1)
    first = torch.zeros(n, dtype=torch.bool)

    def rows(i, j):
        part = type(st)(st.stoch[i:j], st.deter[i:j], st.action[i:j])
        g = Seeds(0, v.device, list(range(i, j)))
        with torch.no_grad():
            clean, _ = v.observe(x[i:j] * 0.9, part, first[i:j], generator=g(0, 4, 0))
        got = {}
        for name, fn in OBJECTIVES.items():
            if fn is None:
                continue
            ref = attack_reference(name, v, None, None, None, clean, g, 0, clean)
            xi = x[i:j].clone().requires_grad_(True)
            out, _ = v.observe(xi, part, first[i:j], generator=g(0, 5, 0))
            value = fn(out, ref, v)
            (got[name + " gradient"],) = torch.autograd.grad(value.sum(), xi)
            got[name] = value.detach()
        got["std"] = out.std.detach()
        return got

    with one_cpu_thread(v.device):
        whole = rows(0, n)
        for i, j in [(0, 1), (0, 2), (0, 3), (0, 5), (3, 6), (7, 16), (0, 16), (16, 32), (30, 64),
                     (60, 70), (69, 70)]:
            for name, value in rows(i, j).items():
                torch.testing.assert_close(value, whole[name][i:j], rtol=0, atol=0,
                                           msg=lambda m, i=i, j=j, k=name: f"{k}, rows {i}:{j}: {m}")


@pytest.mark.slow
def test_a_seed_evaluated_alone_gives_the_numbers_it_gives_in_any_batch():
    """Issue 26, item 1: seed 20 alone, and beside other seeds in batches of other sizes, gives
    identical per-episode and per-step numbers under a PGD attack (before: the batch size
    changed them by rounding, ~1e-6 per step, which the attack amplified)."""
    v = _zoo_victim()
    kw = dict(objective="policy_divergence", optimizer="pgd", eps=EPS, episode_frames=20,
              progress=False, workers=0)
    runs = [arb4wm.evaluate(v, "dmc/cartpole-balance", seeds=s, **kw)
            for s in ([20], [21, 20, 22], [23, 24, 25, 26, 20])]
    at = [r.config["seeds"].index(20) for r in runs]
    for r, i in zip(runs[1:], at[1:]):
        assert r.episodes[i] == runs[0].episodes[0]
        for name in ("policy_kl", "value", "latent_drift", "reward"):
            np.testing.assert_array_equal(r.steps[name][i], runs[0].steps[name][0], err_msg=name)


def test_row_generators_draw_each_row_from_its_own_generator():
    from arb4wm.agents.nets import RowGenerators, rand, randn

    gens = lambda *seeds: RowGenerators(torch.Generator().manual_seed(s) for s in seeds)  # noqa: E731
    a, b = rand((2, 3, 4), gens(1, 2)), rand((2, 3, 4), gens(2, 1))
    torch.testing.assert_close(a[0], b[1], rtol=0, atol=0)
    torch.testing.assert_close(a[0], torch.rand((3, 4), generator=torch.Generator().manual_seed(1)))
    assert randn((3, 2), gens(1, 2, 3)).shape == (3, 2)
    with pytest.raises(ValueError, match="2 row generators for a batch of 3"):
        rand((3, 2), gens(1, 2))


@pytest.mark.slow
def test_each_optimizer_raises_its_objective_on_the_states_of_clean_play():
    """arb4wm.strength: on the same states every optimizer's perturbation raises the
    objective's expected value (fresh latent draws no attack used) above the unperturbed
    frame's, and the rows cover every seed, step and optimizer."""
    from arb4wm.agents import make_agent
    from arb4wm.strength import OPTIMIZERS, attained_summary, objective_attained
    from helpers import NARROW

    victim = make_agent("r2dreamer", NARROW, "dmc/cartpole-balance", device="cpu", seed=0)
    rows = objective_attained(victim, "dmc/cartpole-balance", "policy_divergence", 0.04,
                              seeds=[20, 21], episode_frames=8, samples=4)
    assert len(rows) == 2 * 4 * (len(OPTIMIZERS) + 1)
    s = attained_summary(rows).set_index("optimizer")
    assert list(s.index) == ["none", *OPTIMIZERS]
    assert s.loc["none", "gain"] == 0
    assert (s.loc[list(OPTIMIZERS), "gain"] > 0).all(), s
    assert s.loc["pgd", "share_ge_pgd"] == 1
    # variants by label, each measured on the same states
    more = objective_attained(victim, "dmc/cartpole-balance", "policy_divergence", 0.04,
                              optimizers={"pgd": dict(optimizer="pgd"),
                                          "pgd-3": dict(optimizer="pgd", steps=3)},
                              seeds=[20], episode_frames=6, samples=2)
    assert set(more.optimizer) == {"none", "pgd", "pgd-3"}
    with pytest.raises(ValueError, match="random noise has no objective"):
        objective_attained(victim, "dmc/cartpole-balance", "random", 0.04, seeds=[20])


@pytest.mark.slow
def test_the_strength_command_prints_each_optimizers_attained_objective(tmp_path, capsys):
    from arb4wm import cli
    from helpers import save_untrained

    path = save_untrained(tmp_path, ("dreamer",), "dmc/cartpole-balance").format(
        agent="dreamer", task_slug="dmc-cartpole-balance")
    assert cli.main(["strength", "--checkpoint", path, "--objective", "policy_divergence",
                     "--eps", "0.04", "--seeds", "20-21", "--episode-frames", "6",
                     "--samples", "2", "--optimizers", "fgsm", "pgd_madry", "--device", "cpu"]) == 0
    out = capsys.readouterr().out  # without PGD the shares are against the first optimizer
    assert "6 states" in out and "| none |" in out and "| pgd_madry |" in out
    assert "| pgd |" not in out and "share of states >= fgsm" in out
    # EOT over the sampled latent: each optimizer again, with K draws per iteration
    assert cli.main(["strength", "--checkpoint", path, "--objective", "policy_divergence",
                     "--eps", "0.04", "--seeds", "20", "--episode-frames", "4", "--samples", "2",
                     "--optimizers", "fgsm", "pgd", "--latent-samples", "3",
                     "--device", "cpu"]) == 0
    rows = [ln.split("|")[1].strip() for ln in capsys.readouterr().out.splitlines()
            if ln.startswith("| ") and "optimizer" not in ln]
    assert rows == ["none", "fgsm", "fgsm-z3", "pgd", "pgd-z3"]
    with pytest.raises(SystemExit, match="counts >= 2"):
        cli.main(["strength", "--checkpoint", path, "--latent-samples", "1"])


def _same_results(many, alone, attacks):
    for a, m, s in zip(attacks, many, alone):
        assert m.episodes == s.episodes, (a.objective, a.optimizer, a.eps)
        assert m.config == s.config
        for name in s.steps:
            np.testing.assert_array_equal(m.steps[name], s.steps[name],
                                          err_msg=f"{a.objective} {a.optimizer}: {name}")


@pytest.mark.slow
def test_cells_run_together_give_each_the_numbers_it_gives_alone():
    """evaluate_many: one lockstep batch for a clean run, random noise and every objective
    under PGD (10 and 20 iterations), FGSM and APGD on a zoo victim gives, episode for episode
    and step for step, what each attack gives alone; in that batch the five PGD-10 objectives
    share one forward/backward per iteration (craft_many)."""
    from arb4wm.evaluator import evaluate_many

    v = _zoo_victim()
    attacks = [AttackSpec(objective="random", optimizer="fgsm", eps=0.0)]
    attacks += [AttackSpec(objective=o, optimizer="pgd", eps=0.08) for o in OBJECTIVES]
    attacks += [AttackSpec(objective="latent_drift", optimizer="pgd", eps=0.08, steps=20),
                AttackSpec(objective="value_suppression", optimizer="fgsm", eps=0.04),
                AttackSpec(objective="policy_entropy", optimizer="apgd", eps=0.04, restarts=1)]
    task, seeds = "dmc/cartpole-balance", [20, 21]
    kw = dict(seeds=seeds, episode_frames=12, progress=False)
    with arb4wm.EnvPool(task, seeds * len(attacks), episode_frames=12, workers=0) as pool:
        many = evaluate_many(v, task, attacks, record=1, pool=pool, **kw)
    with arb4wm.EnvPool(task, seeds, episode_frames=12, workers=0) as pool:
        alone = [arb4wm.evaluate(v, task, attack=a, record=1, pool=pool, **kw) for a in attacks]
    _same_results(many, alone, attacks)
    for m, s in zip(many, alone):
        for name in ("obs", "delta"):
            np.testing.assert_array_equal(m.frames[name], s.frames[name])
    assert len({m.episodes[0]["score"] for m in many}) > 3  # the attacks do differ


@pytest.mark.slow
def test_cells_with_a_defense_or_a_timed_mode_run_together_as_alone(victim):
    """The adaptive attack through a random defense (EOT draws) and the timed mode (decided
    online per episode) in a batch, beside the clean run; a batch must share its mode and
    defense."""
    from arb4wm.evaluator import evaluate_many

    for shared in (dict(defense="noise", adaptive=True, eot_samples=2), dict(mode="timed", n=2)):
        attacks = [AttackSpec(objective="random", optimizer="fgsm", eps=0.0,
                              defense=shared.get("defense"))]
        attacks += [AttackSpec(objective=o, optimizer="pgd", eps=EPS, **shared)
                    for o in ("policy_divergence", "value_suppression")]
        many = evaluate_many(victim, TASK, attacks, **SHORT_RUN)
        _same_results(many, [arb4wm.evaluate(victim, TASK, attack=a, **SHORT_RUN)
                             for a in attacks], attacks)
    with pytest.raises(ValueError, match="must share the temporal mode"):
        evaluate_many(victim, TASK, [AttackSpec(objective="policy_entropy", eps=EPS),
                                     AttackSpec(objective="policy_entropy", eps=EPS,
                                                mode="first_half")], **SHORT_RUN)
