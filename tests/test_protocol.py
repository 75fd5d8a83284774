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
from arb4wm.evaluator import check_victim
from arb4wm.protocol import NotApplicable, VictimError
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


def _own(plugin, tmp_path, stem, seed):
    import torch

    torch.manual_seed(seed)
    path = tmp_path / f"{stem}.pt"
    save_checkpoint(path, plugin.PixelActorCritic(action_dim=1),
                    dict(agent="pixel-ac", task=TASK, action_dim=1), [])
    return path


def test_a_spec_holds_agents_of_ones_own_beside_zoo_victims(plugin, tmp_path):
    """victims: [{name, checkpoint, agent}, ...] beside zoo names: two checkpoints of the
    plug-in agent under names of their own and a zoo victim run in one grid; the zoo victim's
    cells keep the keys they have in a spec of zoo names alone; the checkpoint check compares
    the agent type, not the name."""
    from arb4wm.grid.executors import check_checkpoints

    a, b = _own(plugin, tmp_path, "mine-a", 0), _own(plugin, tmp_path, "mine-b", 1)
    attack = dict(tasks=[TASK], objectives=["policy_divergence"], optimizers=["fgsm"],
                  eps=[0.0, 0.04], seeds=[20, 21], episode_frames=10, device="cpu")
    exp = grid.Experiment.from_dict(dict(name="own", victims=[
        {"name": "mine-a", "checkpoint": str(a), "agent": "pixel-ac"},
        {"name": "mine-b", "checkpoint": str(b), "agent": "pixel-ac"}, "r2dreamer"], **attack))
    zoo_only = grid.Experiment.from_dict(dict(name="zoo", victims=["r2dreamer"], **attack))
    assert {c.key for c in exp.cells() if c.victim == "r2dreamer"} == {
        c.key for c in zoo_only.cells()}
    assert {(c.victim, c.victim_agent) for c in exp.cells()} == {
        ("mine-a", "pixel-ac"), ("mine-b", "pixel-ac"), ("r2dreamer", None)}
    store = tmp_path / "store"
    assert grid.run(exp, store=store, progress=False) == 6
    df = grid.load(exp, store=store)
    assert set(df.victim) == {"mine-a", "mine-b", "r2dreamer"} and len(df) == 12
    clean = df[df.eps == 0].groupby("victim").score.mean()
    assert clean["mine-a"] != clean["mine-b"]  # two checkpoints, two victims
    assert set(df[df.victim == "mine-a"].victim_agent) == {"pixel-ac"}
    assert grid.run(exp, store=store, progress=False) == 0  # stored under their own keys
    wrong = grid.Experiment.from_dict(dict(name="wrong", victims=[
        {"name": "mine-a", "checkpoint": str(a), "agent": "dreamer"}], **attack))
    with pytest.raises(ValueError, match=r"mine-a.pt holds a pixel-ac agent, and victim mine-a "
                                         r"is a dreamer agent \(its spec entry's agent\)"):
        check_checkpoints(wrong, wrong.cells())


def test_an_entry_of_ones_own_is_refused_naming_it_and_the_valid_forms(plugin, tmp_path):
    path = _own(plugin, tmp_path, "mine", 0)
    mine = {"name": "mine", "checkpoint": str(path), "agent": "pixel-ac"}
    base = dict(name="e", tasks=[TASK], objectives=["random"], eps=[0.0], seeds=[20])
    forms = r"an entry is an agent name \(its checkpoint from checkpoints\) or a mapping \{name, "
    for victims, message in [
        ([{"name": "mine", "checkpoint": str(path)}], r"entry 1 .*: lacks 'agent'; " + forms),
        # (other tests may have registered plug-ins of their own before this one)
        ([dict(mine, agent="nope")], r"entry 1 .*: unknown agent 'nope'; valid: dreamer, "
                                     r"r2dreamer, infonce, dreamerpro, (.*, )?pixel-ac"),
        ([dict(mine, checkpoint=str(tmp_path / "gone.pt"))],
         r"entry 1 .*: its checkpoint for dmc/cartpole-balance, .*gone.pt, does not exist"),
        (["r2dreamer", mine, dict(mine, checkpoint=str(tmp_path / "{task_slug}.pt"))],
         r"key 'victims', entry 3 .*: the name 'mine' is given to another checkpoint"),
        ([mine, "mine"], r"entry 2 \('mine'\): the name 'mine' is in victims twice"),
        ([dict(mine, name="dreamer")], r"name 'dreamer' is the agent type dreamer's, and this "
                                       r"entry holds a pixel-ac agent"),
    ]:
        with pytest.raises(ValueError, match=message):
            grid.Experiment.from_dict(dict(base, victims=victims), source="spec.yaml")
    # a missing file under pairs: available leaves the pair out; a source names a victim entry
    gone = dict(mine, name="gone", checkpoint=str(tmp_path / "gone-{task_slug}.pt"))
    exp = grid.Experiment.from_dict(dict(base, victims=[mine, gone, "r2dreamer"],
                                         pairs="available", sources=[None, "mine"],
                                         objectives=["policy_divergence"], eps=[0.0, 0.04]))
    assert exp.left_out() == [("gone", TASK)]
    moved = [c for c in exp.cells() if c.source is not None]
    assert {(c.victim, c.source, c.source_agent) for c in moved} == {
        ("r2dreamer", "mine", "pixel-ac")}


def test_notebook_parameters_take_entries_of_ones_own(plugin, tmp_path):
    """A notebook's victims take the same entries; a relative checkpoint is from the repository
    root, as checkpoints is, in victims and in notebook 05's sources alike."""
    from types import SimpleNamespace

    from arb4wm import notebook as nb

    entry = {"name": "mine", "checkpoint": "runs/mine.pt", "agent": "pixel-ac"}
    assert nb.check_parameters(dict(victims=[entry, "r2dreamer"]), "05_transfer", "05",
                               complete=False)
    with pytest.raises(ValueError, match=r"05: parameter 'victims', entry 1 .*: lacks 'name'"):
        nb.check_parameters(dict(victims=[{"checkpoint": "x.pt", "agent": "pixel-ac"}]),
                            "05_transfer", "05", complete=False)
    assert nb.own_paths([entry, "dreamer"]) == [dict(entry, checkpoint=str(
        nb.REPO / "runs" / "mine.pt")), "dreamer"]
    path = _own(plugin, tmp_path, "mine", 0)
    q = SimpleNamespace(**dict(nb.load_params("smoke", "05_transfer"), tasks=[TASK],
                               victims=[dict(entry, checkpoint=str(path)), "r2dreamer"]))
    exp = nb.notebook_experiment("05_transfer", q)
    assert exp.victim_names == ["mine", "r2dreamer"]
    assert {(c.victim, c.source) for c in exp.cells() if c.source} == {
        ("mine", "r2dreamer"), ("r2dreamer", "mine")}
