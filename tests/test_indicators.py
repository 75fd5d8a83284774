"""arb4wm.indicators: each indicator of attack failure fires on a constructed failure and stays
quiet on the working case, on a small untrained victim and tiny episodes."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from arb4wm import indicators as ind
from arb4wm.agents import make_agent
from arb4wm.agents.nets import randn
from helpers import NARROW

TASK = "dmc/cartpole-balance"
SMALL = dict(seeds=[60, 61], episode_frames=12, every=3, samples=4)


class Wrapped:
    """A victim that delegates everything to ``inner`` but ``observe``."""

    def __init__(self, inner):
        self.inner = inner

    def __getattr__(self, name):
        return getattr(self.inner, name)


class Quantised(Wrapped):
    """Its frame is rounded to whole steps of 1/255 before the encoder sees it: the input
    gradient of every output is zero (no straight-through estimator), the classic masked
    gradient."""

    def observe(self, image, state, is_first, explore=False, generator=None):
        return self.inner.observe(torch.round(image * 255) / 255, state, is_first, explore,
                                  generator)


class Jittery(Wrapped):
    """Its belief carries noise from the step's generator: an objective of the belief (latent
    drift) varies from one latent draw to the next."""

    def observe(self, image, state, is_first, explore=False, generator=None):
        out, nxt = self.inner.observe(image, state, is_first, explore, generator)
        noise = randn(out.z_probs.shape, generator=generator, device=out.z_probs.device,
                      dtype=out.z_probs.dtype)
        return dataclasses.replace(out, z_probs=out.z_probs + 0.5 * noise), nxt


@pytest.fixture(scope="module")
def victim():
    return make_agent("r2dreamer", NARROW, TASK, device="cpu", seed=0).eval()


def test_thresholds_and_the_tail_of_a_curve():
    # a run that keeps rising linearly gains its last fifth's share; a converged one nothing
    line = np.arange(11.0)
    tail, total = ind.tail_share(line)
    assert total == pytest.approx(10) and tail / total == pytest.approx(0.2)
    assert tail / total > ind.INCOMPLETE_THRESHOLD
    flat = 1 - 0.5 ** np.arange(11.0)
    tail, total = ind.tail_share(flat)
    assert tail / total < ind.INCOMPLETE_THRESHOLD
    # an oscillating plateau is not a rise (a two-point difference would say 0.1 of 1)
    plateau = np.r_[np.linspace(0, 1, 31), 1 + 0.1 * (np.arange(10) % 2)]
    tail, total = ind.tail_share(plateau)
    assert abs(tail) / total < ind.INCOMPLETE_THRESHOLD
    # one step: the whole gain is the tail's
    assert ind.tail_share(np.array([0.0, 0.3])) == pytest.approx((0.3, 0.3))
    assert ind.upper_bound([0.5]) == 0.5
    assert ind.upper_bound([0.4, 0.6]) > 0.6  # few seeds: a loose bound
    for name in ("GRADIENT_THRESHOLD", "UNSTABLE_THRESHOLD", "INCOMPLETE_THRESHOLD"):
        assert 0 < getattr(ind, name) < 1


def test_a_masked_gradient_is_unavailable_and_a_normal_victims_is_not(victim):
    kw = dict(SMALL, checks=("gradients_unavailable",))
    good = ind.indicators(victim, TASK, "policy_divergence", 0.03, **kw)
    assert list(good.indicator) == ["gradients_unavailable"]
    r = good.iloc[0]
    # measured at a random point of the ball: policy divergence's zero gradient at the clean
    # frame is not counted
    assert r.value == 0 and not r.failed and r.states == 2 * 2
    masked = ind.indicators(Quantised(victim), TASK, "policy_divergence", 0.03, **kw).iloc[0]
    assert masked.value == 1 and masked.failed
    assert masked.threshold == ind.GRADIENT_THRESHOLD
    text = ind.indicators_markdown(masked.to_frame().T)
    assert "⚠ attack may be failing: gradients unavailable" in text


@pytest.mark.slow
def test_an_optimizer_stopped_early_is_incomplete_and_a_converged_one_is_not(victim):
    kw = dict(SMALL, checks=("incomplete_optimization",))
    # latent drift does not depend on the latent draw: the curves are the iterates' own
    one = ind.indicators(victim, TASK, "latent_drift", 0.03, steps=1, **kw).iloc[0]
    assert one.failed and one.value == pytest.approx(1.0)
    assert "single-step" in one.detail
    done = ind.indicators(victim, TASK, "latent_drift", 0.03, steps=30, alpha=0.03 / 4,
                          **kw).iloc[0]
    assert not done.failed and done.value < ind.INCOMPLETE_THRESHOLD, done.detail


def test_recording_leaves_the_attack_as_it_is(victim):
    """The iterates are read from the loss function: the crafted frames are the evaluator's."""
    from arb4wm import evaluator as ev

    x = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    state, first = victim.initial_state(2), torch.ones(2, dtype=torch.bool)
    g = ev.Seeds(0, victim.device, [60, 61])
    with torch.no_grad():
        shadow, _ = victim.observe(x, state, first, generator=g(0, ev.LATENT))
    spec = ev.AttackSpec(objective="latent_drift", optimizer="pgd", eps=0.03, steps=4)
    plain = ev.craft(spec, victim, x, state, first, shadow, g, 0)
    iterates: list = []
    with ind.recording(iterates):
        seen = ev.craft(spec, victim, x, state, first, shadow, g, 0)
    assert torch.equal(plain, seen)
    assert len(iterates) == 4 and ev.attack_loop.__name__ == "attack_loop"


@pytest.mark.slow
def test_an_objective_that_varies_across_latent_draws_is_unstable(victim):
    kw = dict(SMALL, checks=("unstable_objective",), steps=3)
    steady = ind.indicators(victim, TASK, "latent_drift", 0.03, **kw).iloc[0]
    assert not steady.failed and steady.value < ind.UNSTABLE_THRESHOLD, steady.detail
    noisy = ind.indicators(Jittery(victim), TASK, "latent_drift", 0.03, **kw).iloc[0]
    assert noisy.failed and noisy.value > ind.UNSTABLE_THRESHOLD, noisy.detail


@pytest.mark.slow
def test_an_unbounded_attack_above_the_blind_floor_fails(victim, monkeypatch):
    kw = dict(seeds=[60, 61], episode_frames=10, checks=("unbounded_floor",),
              unbounded_steps=3)
    measured = ind.indicators(victim, TASK, "latent_drift", 0.03, **kw).iloc[0]
    floor = ind.blind_floor(TASK, [60, 61], 10)
    assert measured.threshold == pytest.approx(floor["bound"])
    assert measured.failed == (measured.value > floor["bound"])
    assert measured.states == 2 and "eps 0.5" in measured.detail
    # a floor no score can reach: the attacked score stays above it
    monkeypatch.setattr(ind, "blind_floor", lambda *a, **k: dict(
        policy="zero", mean=-1.0, bound=-1.0, scores=[-1.0, -1.0], measured="here"))
    above = ind.indicators(victim, TASK, "latent_drift", 0.03, **kw)
    assert above.iloc[0].failed
    assert "⚠ attack may be failing: unbounded attack does not reach the floor" in \
        ind.indicators_markdown(above)


def test_the_markdown_warns_only_when_an_indicator_fails():
    import pandas as pd

    base = dict(victim="v", task=TASK, objective="latent_drift", eps=0.03, optimizer="pgd",
                states=4, detail="d")
    ok = pd.DataFrame([dict(base, indicator=i, value=0.0, threshold=0.1, failed=False)
                       for i in ind.INDICATORS], columns=ind.COLUMNS)
    assert "⚠" not in ind.indicators_markdown(ok)
    assert "No indicator of attack failure fired" in ind.indicators_markdown(ok)
    bad = ok.copy()
    bad.loc[bad.indicator == "unstable_objective", ["value", "failed"]] = [float("inf"), True]
    text = ind.indicators_markdown(bad)
    assert "⚠ attack may be failing: unstable objective (v on dmc/cartpole-balance" in text
    assert "∞" in text and ind.failing(bad) == ["unstable objective"]


def test_bad_arguments_are_refused(victim):
    with pytest.raises(ValueError, match="random noise has no objective"):
        ind.indicators(victim, TASK, "random", 0.03)
    with pytest.raises(ValueError, match="unknown checks"):
        ind.indicators(victim, TASK, "latent_drift", 0.03, checks=("nope",))
    with pytest.raises(ValueError, match="eps must be > 0"):
        ind.indicators(victim, TASK, "latent_drift", 0.0)


def test_the_indicators_command_prints_the_table(tmp_path, capsys):
    from arb4wm import cli
    from helpers import save_untrained

    path = save_untrained(tmp_path, ("dreamer",), TASK).format(
        agent="dreamer", task_slug="dmc-cartpole-balance")
    assert cli.main(["indicators", "--checkpoint", path, "--objective", "policy_divergence",
                     "--eps", "0.03", "--seeds", "60", "--episode-frames", "6", "--every", "2",
                     "--checks", "gradients_unavailable", "--strict", "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    assert "| gradients unavailable | 0 | 0.1 | no |" in out
    assert "No indicator of attack failure fired" in out
