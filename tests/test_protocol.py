"""The plug-in protocol: any agent that follows arb4wm.protocol is evaluated, attacked with the
objectives that apply to it, run through the grid and notebook 02; the others are refused by
name (tests/plugins/pixel_actor_critic.py is a model-free pixel policy written as a user
would)."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

import arb4wm
from arb4wm import grid, reproduce, zoo
from arb4wm.protocol import NotApplicable, VictimError, check_victim
from arb4wm.train import save_checkpoint

PLUGINS = Path(__file__).parent / "plugins"
TASK = "dmc/cartpole-balance"


def pixel_ac(plugin, tmp_path):
    import torch

    torch.manual_seed(0)
    model = plugin.PixelActorCritic(action_dim=1)
    path = tmp_path / f"pixel-ac-{TASK.replace('/', '-')}.pt"
    save_checkpoint(path, model, dict(agent="pixel-ac", task=TASK, action_dim=1), [])
    return path


def test_check_victim_names_what_an_agent_provides_and_lacks(plugin, tmp_path):
    victim = arb4wm.load_victim(pixel_ac(plugin, tmp_path), device="cpu")
    assert check_victim(victim) == ["policy_divergence", "policy_entropy", "value_suppression",
                                    "random"]
    ours = zoo.load("r2dreamer", TASK, device="cpu")
    assert check_victim(ours) == list(arb4wm.protocol.NEEDS)

    class Half:
        action_dim, device = 1, "cpu"

        def initial_state(self, batch):
            return None

    with pytest.raises(VictimError, match="Half is not a victim: it lacks observe"):
        check_victim(Half())


def test_a_model_free_agent_is_evaluated_and_an_objective_it_lacks_is_refused(plugin, tmp_path):
    victim = arb4wm.load_victim(pixel_ac(plugin, tmp_path), device="cpu")
    kw = dict(seeds=[20, 21], episode_frames=8, progress=False, workers=0)
    res = arb4wm.evaluate(victim, TASK, objective="policy_divergence", optimizer="pgd", eps=0.04,
                          **kw)
    assert len(res.episodes) == 2 and np.isfinite(res.steps["policy_kl"]).all()
    assert np.isnan(res.steps["latent_drift"]).all()  # no latent state: no latent diagnostics
    assert res.steps["policy_kl"].max() > 0  # the attack moved its policy
    with pytest.raises(NotApplicable, match="objective latent_drift does not apply to pixel-ac: "
                                            "it needs out.z_probs, out.h, "
                                            "victim.rssm.transition"):
        arb4wm.evaluate(victim, TASK, objective="latent_drift", eps=0.04, **kw)


def test_the_grid_records_cells_that_do_not_apply_and_computes_the_rest(plugin, tmp_path,
                                                                        capsys):
    path = pixel_ac(plugin, tmp_path)
    exp = grid.Experiment.from_dict(dict(
        name="plug", victims=["pixel-ac"], tasks=[TASK], checkpoints=str(path),
        objectives=["latent_drift", "dynamics_consistency", "policy_divergence"],
        optimizers=["fgsm"], eps=[0.0, 0.04], seeds=[20, 21], episode_frames=8, device="cpu"))
    store = tmp_path / "store"
    assert grid.run(exp, store=store, progress=False) == 2  # clean and policy divergence
    err = capsys.readouterr().err
    assert "2 cells not applicable" in err and "latent_drift does not apply to pixel-ac" in err
    df = grid.load(exp, store=store)
    assert sorted(df.objective.unique()) == ["none", "policy_divergence"]
    assert grid.pending(exp, store) == []  # recorded: a re-run computes nothing
    assert grid.run(exp, store=store, progress=False) == 0


@pytest.mark.slow
def test_notebook_02_runs_on_a_plugged_in_agent(plugin, tmp_path):
    path = pixel_ac(plugin, tmp_path)
    shutil.copyfile(zoo.path("r2dreamer", TASK), tmp_path / f"r2dreamer-{path.name[9:]}")
    figs = tmp_path / "figs"
    reproduce.run("smoke", only=["02"], out_root=tmp_path, progress=False,
                  overrides=dict(victims=["pixel-ac", "r2dreamer"],
                                 checkpoints=str(tmp_path / "{agent}-{task_slug}.pt"),
                                 figures=str(figs), store=str(tmp_path / "store")))
    import pandas as pd

    table2 = pd.read_csv(figs / "table2_mean_nauc.csv")
    assert set(table2.victim) == {"pixel-ac", "R2-Dreamer"}  # a plugin keeps its own name
    row = table2[table2.victim == "pixel-ac"].iloc[0]
    assert np.isfinite(row["Policy div."]) and np.isfinite(row["Random"])


def test_the_testing_interface_refuses_an_objective_the_victim_lacks_before_computing(
        plugin, tmp_path):
    """An objective a plug-in agent cannot be attacked with is said in the panel at once: no
    cell is computed for it (not even the clean one)."""
    from arb4wm import ui

    cfg = ui.UIConfig(task=TASK, checkpoint=str(pixel_ac(plugin, tmp_path)),
                      objective="latent_drift", optimizer="fgsm", steps=1, seeds="20",
                      episode_frames=8)
    store = tmp_path / "store"
    with pytest.raises(NotApplicable, match="latent_drift"):
        ui.run_config(cfg, store=store)
    assert not list(store.glob("*.parquet"))
    rep, _ = ui.run_config(ui.UIConfig(**dict(vars(cfg), objective="policy_divergence")),
                           store=store)
    assert rep.computed == 3  # clean, attacked, noise of the same eps


def test_an_agent_whose_output_is_a_simple_namespace_is_attacked_in_a_batch(plugin):
    """observe may return a types.SimpleNamespace (or any object whose attributes are the
    tensors): cells run together (the grid's batched path, which slices the outputs by rows)
    give what each gives alone (to rounding)."""
    from types import SimpleNamespace

    import torch

    from arb4wm.evaluator import AttackSpec, evaluate_many, take_rows

    class Namespaced(plugin.PixelActorCritic):
        def observe(self, image, state, is_first, explore=False, generator=None):
            out, state = super().observe(image, state, is_first, explore, generator)
            return SimpleNamespace(**vars(out)), state

    ns = SimpleNamespace(mean=torch.arange(8.0).view(4, 2), value=torch.arange(4.0), k=3)
    part = take_rows(ns, slice(1, 3), 4)
    assert part.mean.tolist() == [[2.0, 3.0], [4.0, 5.0]] and part.value.tolist() == [1.0, 2.0]
    assert part.k == 3 and ns.mean.shape == (4, 2)  # the original is left as it was
    torch.manual_seed(0)
    victim = Namespaced(action_dim=1)
    assert check_victim(victim)[:3] == ["policy_divergence", "policy_entropy",
                                        "value_suppression"]
    attacks = [AttackSpec(objective=o, optimizer="pgd", eps=0.04, steps=2)
               for o in ("policy_divergence", "value_suppression")]
    kw = dict(seeds=[20, 21], episode_frames=8, progress=False, workers=0)
    many = evaluate_many(victim, TASK, attacks, **kw)
    for a, m in zip(attacks, many):  # this network rounds a row by its batch's size
        alone = arb4wm.evaluate(victim, TASK, attack=a, **kw)
        assert [e["score"] for e in m.episodes] == pytest.approx(
            [e["score"] for e in alone.episodes], abs=1e-6), a.objective


def test_an_unregistered_agent_in_a_spec_is_named_with_how_to_register_it(tmp_path, monkeypatch,
                                                                          capsys):
    """Without $ARB4WM_PLUGINS a plugin agent's name is unknown: the error says how an agent of
    one's own is made known, and which agents are registered."""
    import yaml

    from arb4wm import notebook as nb
    from arb4wm.cli import main

    monkeypatch.delenv("ARB4WM_PLUGINS", raising=False)
    monkeypatch.delitem(arb4wm.agents.PLUGINS, "pixel-ac", raising=False)  # an earlier import
    spec = tmp_path / "s.yaml"
    spec.write_text(yaml.safe_dump(dict(
        name="plug", victims=["pixel-ac"], tasks=[TASK], checkpoints=str(tmp_path / "{agent}.pt"),
        objectives=["random"], optimizers=["fgsm"], eps=[0.0], seeds=[20])))
    assert main(["evaluate", str(spec), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "unknown victim 'pixel-ac'; valid: dreamer" in err
    registered = ", ".join(arb4wm.agents.PLUGINS) or "none"  # what other tests registered
    assert ("a module that $ARB4WM_PLUGINS names (on PYTHONPATH) registers it with "
            "arb4wm.agents.register_agent: it is not set, and the registered agents are "
            f"{registered}" in err)
    with pytest.raises(ValueError, match=r"unknown \['pixel-ac'\].*\$ARB4WM_PLUGINS names"):
        nb.check_parameters(dict(victims=["pixel-ac"]), "01_clean_performance", "01",
                            complete=False)


def test_a_checkpoint_whose_config_lacks_what_loading_needs_is_refused_when_saved(plugin,
                                                                                 tmp_path):
    import torch

    torch.manual_seed(0)
    model = plugin.PixelActorCritic(action_dim=1)
    path = tmp_path / "pixel-ac.pt"
    with pytest.raises(ValueError, match=r"pixel-ac.pt: config lacks action_dim; loading the "
                                         r"victim needs agent, task and action_dim"):
        save_checkpoint(path, model, dict(agent="pixel-ac", task=TASK), [])
    assert not path.exists()
    ours = zoo.load("r2dreamer", TASK, device="cpu")
    with pytest.raises(ValueError, match="config lacks preset, preset_values; .*\\(ours also "
                                         "preset and preset_values"):
        save_checkpoint(path, ours, dict(agent="r2dreamer", task=TASK, action_dim=1), [])
    save_checkpoint(path, model, dict(agent="pixel-ac", task=TASK, action_dim=1), [])
    assert arb4wm.load_victim(path, device="cpu").action_dim == 1


class _Slots:
    """A step output whose fields live in slots: take_rows cannot slice it."""
    __slots__ = ("mean", "std", "value", "action")

    def __init__(self, **kw):
        for k, v in kw.items():
            setattr(self, k, v)


def _variant(plugin, kind):
    """The plug-in agent broken in one way that a single-frame probe does not see."""
    import dataclasses

    import torch

    base = plugin.PixelActorCritic

    class Variant(base):
        def observe(self, image, state, is_first, explore=False, generator=None):
            if kind == "global draw":  # a draw that takes only a torch.Generator
                image = image + 0 * torch.randn(image.shape, generator=generator)
            out, state = super().observe(image, state, is_first, explore, generator)
            if kind == "slots":
                out = _Slots(**vars(out))
            elif kind == "detached":
                out = dataclasses.replace(out, mean=out.mean.detach(), std=out.std.detach())
            elif kind == "flat action":
                out = dataclasses.replace(out, action=out.action[:, 0])
            return out, state

    if kind == "string device":
        Variant.device = "cpu"
    torch.manual_seed(0)
    return Variant(action_dim=1)


@pytest.mark.parametrize("kind, message", [
    ("string device", r"Variant: device is 'cpu' \(str\); expected a torch.device"),
    ("slots", r"Variant: the grid takes the rows of one cell from a batch's step output "
              r"\(arb4wm.evaluator.take_rows\), and out.mean of its _Slots does not follow: row "
              r"1 of 2 gave torch.Size\(\[2, 1\]\), expected shape \(1, 1\); return the fields "
              r"as attributes of a dataclass, a named tuple"),
    ("global draw", r"(?s)Variant: observe\(a batch of 2 frames, the grid's per-episode "
                    r"generators\) raised TypeError: .*generator=arb4wm.agents.nets.RowGenerators"),
    ("detached", r"Variant: out.mean and out.std do not depend differentiably on the frame"),
    ("flat action", r"Variant: observe\(\) returned action of shape \(2,\); expected \(B, A\)"),
])
def test_check_victim_runs_one_batched_grid_step(plugin, kind, message):
    """What passes a single blank-frame probe but not the grid's batched step (two frames with
    per-episode generators, the rows a lockstep batch takes, one attack loss and its gradient)
    is refused by check_victim, naming the attribute or field and what is expected."""
    victim = _variant(plugin, kind)
    with pytest.raises(VictimError, match=message):
        check_victim(victim)
    with pytest.raises(VictimError, match=message):  # and where evaluation starts
        arb4wm.evaluate(victim, TASK, objective="value_suppression", optimizer="fgsm", eps=0.04,
                        seeds=[20, 21], episode_frames=4, progress=False, workers=0)
