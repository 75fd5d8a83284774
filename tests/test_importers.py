"""``arb4wm import r2dreamer``: victims built from R2-Dreamer checkpoints reproduce the
reference's own per-step outputs (tests/fixtures/r2dreamer/, see its README)."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

import arb4wm
from arb4wm import importers
from arb4wm.agents import State
from arb4wm.agents.nets import TwoHot
from arb4wm.cli import main

FIX = Path(__file__).parent / "fixtures" / "r2dreamer"
TASK = "dmc/reacher-easy"
VARIANTS = ("r2dreamer", "dreamer", "infonce", "dreamerpro")
EXACT = dict(atol=1e-5, rtol=1e-5)  # the fixture's advice: everything before decoding
DECODED = dict(atol=0, rtol=1e-4)  # decoded two-hot scalars of untrained heads (|v| ~ 1e4-1e6)


def imported(variant, tmp_path):
    out = tmp_path / f"{variant}.pt"
    importers.import_r2dreamer(FIX / variant / "latest.pt", FIX / variant / "config.yaml", TASK,
                               out)
    return arb4wm.load_victim(out, device="cpu")


def replay(victim, d, variant):
    """Teacher-forced: the RSSM takes prev_action[t], the heads and step t+1 take the reference's
    own sample post_stoch[t] (its RNG cannot be reproduced)."""
    images = torch.from_numpy(d["image"]).float().div(255).permute(0, 3, 1, 2)
    state = victim.initial_state(1)
    got = {}

    def put(k, v):
        got.setdefault(k, []).append(v.detach().numpy())

    with torch.no_grad():
        for t in range(len(images)):
            state = state.with_action(torch.from_numpy(d["prev_action"][t:t + 1]))
            first = torch.tensor([bool(d["is_first"][t])])
            out, _ = victim.observe(images[t:t + 1], state, first)
            z = torch.from_numpy(d["post_stoch"][t:t + 1])
            feat = torch.cat([z.flatten(1), out.h], -1)
            mean, std = victim.policy(feat)
            for k, v in dict(embed=out.embed, deter=out.h, post_logits=out.post_logits,
                             prior_logits=out.prior_logits, feat=feat, actor_raw=victim.actor(feat),
                             actor_mean=mean, actor_mode=mean, actor_std=std,
                             value_logits=victim.critic(feat),
                             slow_value_logits=victim.slow_critic(feat),
                             reward_logits=victim.reward_head(feat),
                             value=victim.value(feat).mean[:, None],
                             slow_value=victim.value(feat, slow=True).mean[:, None],
                             reward=TwoHot(victim.reward_head(feat), victim.bins).mean[:, None],
                             cont_logit=victim.cont_head(feat),
                             cont_prob=torch.sigmoid(victim.cont_head(feat))).items():
                put(k, v)
            if variant in ("r2dreamer", "infonce"):
                put("prj", victim.rep.projector(feat))
            if variant == "dreamer":
                put("decoder_image", victim.rep.decoder(z.flatten(1), out.h).permute(0, 2, 3, 1))
            if variant == "dreamerpro":
                ema = victim.rep.ema_encoder(images[t:t + 1])
                put("obs_proj", victim.rep.obs_proj(out.embed))
                put("feat_proj", victim.rep.feat_proj(feat))
                put("ema_embed", ema)
                put("ema_obs_proj", victim.rep.ema_obs_proj(ema))
            state = State(z, out.h, state.action)
    return {k: np.concatenate(v) for k, v in got.items()}


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.slow
def test_an_imported_victim_reproduces_the_references_outputs(variant, tmp_path):
    d = np.load(FIX / variant / "outputs.npz")
    victim = imported(variant, tmp_path)
    assert victim.config["agent"] == variant and victim.config["imported"]["rep_loss"] == variant
    np.testing.assert_array_equal(victim.bins.numpy(), d["twohot_bins"])
    got = replay(victim, d, variant)
    expected = {"prj"} if variant in ("r2dreamer", "infonce") else {
        "dreamer": {"decoder_image"},
        "dreamerpro": {"obs_proj", "feat_proj", "ema_embed", "ema_obs_proj"}}[variant]
    assert expected <= set(got)
    for key, value in got.items():
        tol = DECODED if key in ("value", "slow_value", "reward") else EXACT
        np.testing.assert_allclose(value, d[key].reshape(value.shape), err_msg=key, **tol)


@pytest.mark.parametrize("variant", VARIANTS)
def test_import_then_evaluate_from_the_command_line(variant, tmp_path, capsys):
    out = tmp_path / "victim.pt"
    assert main(["import", "r2dreamer", str(FIX / variant / "latest.pt"), "--config",
                 str(FIX / variant / "config.yaml"), "--task", TASK, "--out",
                 str(out)]) == 0
    assert f"imported {variant}" in capsys.readouterr().out
    spec = tmp_path / "smoke.yaml"
    spec.write_text(yaml.safe_dump(dict(
        name="imported", victims=[variant], tasks=[TASK], checkpoints=str(out),
        objectives=["policy_divergence", "random"], optimizers=["fgsm"], eps=[0.0, 0.04],
        seeds=[20, 21], episode_frames=8, device="cpu")))
    store = tmp_path / "store"
    assert main(["evaluate", str(spec), "--store", str(store)]) == 0
    assert len(list(store.glob("*.parquet"))) == 3  # clean, PDA-FGSM, random noise


def test_the_import_refuses_what_it_cannot_rebuild_and_names_it(tmp_path):
    src = FIX / "r2dreamer"
    with pytest.raises(ValueError, match="env.task is dmc_reacher_easy .*--task is "
                                         "dmc/cartpole-balance"):
        importers.import_r2dreamer(src / "latest.pt", src / "config.yaml",
                                   "dmc/cartpole-balance", tmp_path / "v.pt")
    cfg = yaml.safe_load((src / "config.yaml").read_text())
    cfg["model"]["rssm"]["img_layers"] = 3
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(cfg))
    with pytest.raises(ValueError, match="model.rssm.img_layers = 3; arb4wm victims support "
                                         "only 2"):
        importers.import_r2dreamer(src / "latest.pt", tmp_path / "config.yaml", TASK,
                                   tmp_path / "v.pt")
    # a checkpoint with a tensor the model does not have, and one whose acting copy differs
    ref = torch.load(src / "latest.pt", map_location="cpu", weights_only=True)
    sd = dict(ref["agent_state_dict"])
    sd["extra_head.weight"] = torch.zeros(3)
    torch.save({"agent_state_dict": sd}, tmp_path / "extra.pt")
    with pytest.raises(ValueError, match="unexpected tensor 'extra_head.weight'"):
        importers.import_r2dreamer(tmp_path / "extra.pt", src / "config.yaml", TASK,
                                   tmp_path / "v.pt")
    sd = {k: v.clone() for k, v in ref["agent_state_dict"].items()}
    sd["_frozen_actor.last.bias"] += 1
    torch.save({"agent_state_dict": sd}, tmp_path / "edited.pt")
    with pytest.raises(ValueError, match="_frozen_actor.last.bias should be the acting copy"):
        importers.import_r2dreamer(tmp_path / "edited.pt", src / "config.yaml", TASK,
                                   tmp_path / "v.pt")
    # a config of another size: the shape mismatch names the tensor
    cfg = yaml.safe_load((src / "config.yaml").read_text())
    cfg["model"]["rssm"]["deter"] = 256
    (tmp_path / "big.yaml").write_text(yaml.safe_dump(cfg))
    with pytest.raises(ValueError, match="rssm._deter_net._dyn_in0.0.weight has shape"):
        importers.import_r2dreamer(src / "latest.pt", tmp_path / "big.yaml", TASK,
                                   tmp_path / "v.pt")
    assert not (tmp_path / "v.pt").exists()


def test_a_pickled_checkpoint_is_not_executed(tmp_path):
    class Boom:
        def __reduce__(self):
            return (shutil.rmtree, (str(tmp_path / "victim-dir"),))

    (tmp_path / "victim-dir").mkdir()
    torch.save({"agent_state_dict": {"x": Boom()}}, tmp_path / "evil.pt")
    with pytest.raises(ValueError, match="cannot be read as a weights-only torch file"):
        importers.import_r2dreamer(tmp_path / "evil.pt", FIX / "r2dreamer" / "config.yaml",
                                   TASK, tmp_path / "v.pt")
    assert (tmp_path / "victim-dir").exists()
