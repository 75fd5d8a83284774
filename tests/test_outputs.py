"""Victim outputs are checked where they enter the evaluator (arb4wm.protocol.BadOutput): a
broken user agent is refused by name, field, step and seed, never recorded as a robust one;
in the grid only its cells are marked, the others are stored."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import arb4wm
from arb4wm import grid
from arb4wm.protocol import BadOutput
from arb4wm.train import save_checkpoint

TASK = "dmc/cartpole-balance"
KW = dict(seeds=[20, 21], episode_frames=8, progress=False, workers=0)


def broken(plugin, change):
    """The plug-in agent with ``change(out, image)`` applied to every step output."""
    class Broken(plugin.PixelActorCritic):
        def observe(self, image, state, is_first, explore=False, generator=None):
            out, state = super().observe(image, state, is_first, explore, generator)
            return change(out, image), state

    torch.manual_seed(0)
    return Broken(action_dim=1).eval()


@pytest.mark.parametrize("change, field, what", [
    (lambda o, x: dataclasses.replace(o, value=torch.full_like(o.value, float("nan"))),
     "value", "finite"),
    (lambda o, x: dataclasses.replace(o, std=torch.full_like(o.std, float("nan"))),
     "std", "finite and > 0"),
    (lambda o, x: dataclasses.replace(o, std=-o.std), "std", "finite and > 0"),
    (lambda o, x: dataclasses.replace(o, mean=3 * torch.ones_like(o.mean)),
     "mean", r"finite and in \[-1, 1\]"),
])
def test_a_broken_output_is_refused_naming_field_step_and_seed(plugin, change, field, what):
    """A NaN value with finite actions used to run PGD value suppression without a word and
    store the clean score as "no damage"; a NaN or negative std likewise."""
    victim = broken(plugin, change)
    with pytest.raises(BadOutput, match=rf"Broken returned {field} .* at step 0 of "
                                        rf"the episode with seed 20; expected {what}") as err:
        arb4wm.evaluate(victim, TASK, objective="value_suppression", optimizer="pgd", eps=0.04,
                        **KW)
    assert (err.value.field, err.value.step, err.value.seed) == (field, 0, 20)


def test_a_wrong_shape_names_the_field_and_the_expected_shape(plugin):
    victim = broken(plugin, lambda o, x: dataclasses.replace(o, value=o.value[:, None].repeat(1, 5)))
    with pytest.raises(BadOutput, match=r"returned value of shape \(2, 5\); expected \(B,\)"):
        arb4wm.evaluate(victim, TASK, objective="random", eps=0.04, **KW)


def test_in_a_batch_only_the_misbehaving_cell_is_marked_and_the_run_fails_at_the_end(
        plugin, tmp_path):
    """A victim whose value turns NaN on perturbed frames only: in one lockstep batch the clean
    cell is stored, the attacked one marked (not stored), the run raises once it is done, and a
    second run computes nothing and says so again."""
    def nan_when_perturbed(o, x):
        off_grid = ((x * 255 - (x * 255).round()).abs().flatten(1).amax(1) > 1e-3)
        return dataclasses.replace(o, value=torch.where(off_grid, float("nan"), o.value))

    arb4wm.agents.register_agent("nan-when-perturbed",
                                 lambda cfg: broken(plugin, nan_when_perturbed))
    path = tmp_path / "nan-when-perturbed.pt"
    save_checkpoint(path, broken(plugin, nan_when_perturbed),
                    dict(agent="nan-when-perturbed", task=TASK, action_dim=1), [])
    exp = grid.Experiment.from_dict(dict(
        name="bad", victims=["nan-when-perturbed"], tasks=[TASK], checkpoints=str(path),
        objectives=["random"], eps=[0.0, 0.04], seeds=[20, 21], episode_frames=8, device="cpu"))
    store = tmp_path / "store"
    with pytest.raises(grid.CellsFailed, match=r"computed 1 cells; 1 cells were not stored "
                                               r"because their victim misbehaved") as err:
        grid.run(exp, store=store, progress=False)
    assert "returned value [nan] at step 0" in str(err.value)
    clean, noisy = sorted(exp.cells(), key=lambda c: c.eps)
    assert grid.read_shard(clean, store) is not None and grid.read_shard(noisy, store) is None
    assert (store / f"{noisy.key}.error.json").exists()
    assert grid.pending(exp, store) == []
    with pytest.raises(grid.CellsFailed, match="computed 0 cells; 1 cells were not stored"):
        grid.run(exp, store=store, progress=False)


def test_a_non_finite_episode_is_never_stored(tmp_path):
    from arb4wm.evaluator import EvalResult
    from arb4wm.grid.store import STEP_KEYS, write_shard

    cell = grid.Cell("r2dreamer", TASK, "none", "none", 0.0, "full", None, None, False, None,
                     (20,), 8, 0)
    res = EvalResult([dict(seed=20, ret=float("nan"), score=float("nan"), success=False,
                           length=4, attacked_frames=0, max_linf=0.0)],
                     {k: np.zeros((1, 4)) for k in STEP_KEYS}, {})
    with pytest.raises(ValueError, match="is not finite; a cell is never stored"):
        write_shard(cell, res, tmp_path)
    assert not list(tmp_path.iterdir())
