"""Agents trained elsewhere, imported as arb4wm victims (``arb4wm import``).

``r2dreamer``: a ``latest.pt`` written by the public R2-Dreamer code (NM512/r2dreamer, the
paper's training protocol) and the run's resolved Hydra ``config.yaml``, for any of its four
representation losses (``model.rep_loss``: r2dreamer, dreamer, infonce, dreamerpro). Our
:class:`~arb4wm.agents.Victim` is built from the config's sizes and takes the checkpoint's live
weights, converted where the two codebases lay a tensor out differently:

- block-diagonal linears (the GRU's hidden and gate layers, the decoder's first map): theirs
  ``(O/G, I/G, G)``, ours ``(G, I/G, O/G)`` -> ``permute(2, 1, 0)``;
- the decoder's 4x4 maps: theirs are read as (H, W, C) (the first one block-major, (G, H, W,
  C/G)), ours as (C, H, W): the rows of those two layers are reordered;
- ``return_ema.ema_vals`` (the return quantiles' EMA, 2 values) -> ``ret_lo``, ``ret_hi``.

Everything else maps one to one. The load is strict: every tensor of the file is either used or
named as ignored (the ``_frozen_*`` copies, which share storage with the live modules and are
checked to be equal to them, and the optimizer state), and an unexpected key or shape is an
error naming it. The dreamer variant's decoder ends in a sigmoid there (ours, for the zoo's
victims, in ``+ 0.5``); an imported victim records ``decoder_out="sigmoid"``, so its decoder is
theirs. Acting, attacks and saliency never use the decoder.

Verified against ``tests/fixtures/r2dreamer/`` (the reference's own per-step outputs on 8
reacher-easy frames): every recorded quantity agrees to 1e-5 (decoded scalars to 1e-4
relative; ``tests/test_importers.py``).

A difference that remains and changes no recorded output: the gradient through the sampled
latent. Both take a straight-through one-hot sample; the reference's gradient follows the
Gumbel-softmax relaxation of the draw, ours the unimixed probabilities. Attacks on an imported
victim use ours, like on every other victim.
"""
from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import torch

from .schema import SchemaError, read_yaml

REP_LOSSES = ("r2dreamer", "dreamer", "infonce", "dreamerpro")  # model.rep_loss -> our agent


class ImportFailed(ValueError):
    """A file or config the importer cannot turn into a victim; the message names what."""


# ----------------------------------------------------------------------------- config


def _get(cfg: dict, dotted: str, source: str):
    node = cfg
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            raise ImportFailed(f"{source}: key {dotted!r} is missing; is this a resolved "
                               f"r2dreamer config.yaml (the one written next to latest.pt)?")
        node = node[part]
    return node


def _require(cfg: dict, source: str, expected: dict) -> None:
    """Settings our Victim has no other choice for: anything else is refused, not mis-read."""
    for dotted, want in expected.items():
        got = _get(cfg, dotted, source)
        if got != want:
            raise ImportFailed(f"{source}: {dotted} = {got!r}; arb4wm victims support only "
                               f"{want!r} (the paper's protocol), so this agent cannot be "
                               f"imported exactly")


def r2dreamer_config(path) -> dict:
    """The parts of a resolved r2dreamer ``config.yaml`` the import needs, checked."""
    source = str(path)
    cfg = read_yaml(path, "r2dreamer config")
    rep = _get(cfg, "model.rep_loss", source)
    if rep not in REP_LOSSES:
        raise ImportFailed(f"{source}: model.rep_loss = {rep!r}; valid: {', '.join(REP_LOSSES)}")
    _require(cfg, source, {
        "env.size": [64, 64], "env.action_repeat": 2,
        "model.encoder.mlp_keys": "$^", "model.encoder.cnn_keys": "image",
        "model.encoder.cnn.kernel_size": 5, "model.encoder.cnn.mults": [2, 3, 4, 4],
        "model.encoder.cnn.minres": 4, "model.encoder.cnn.act": "SiLU",
        "model.encoder.cnn.norm": True,
        "model.rssm.img_layers": 2, "model.rssm.obs_layers": 1, "model.rssm.dyn_layers": 1,
        "model.rssm.act": "SiLU", "model.rssm.norm": True,
        "model.reward.layers": 1, "model.cont.layers": 1, "model.actor.layers": 3,
        "model.critic.layers": 3, "model.reward.dist.name": "symexp_twohot",
        "model.critic.dist.name": "symexp_twohot",
        "model.actor.dist.cont.name": "bounded_normal", "model.actor.dist.cont.min_std": 0.1,
        "model.actor.dist.cont.max_std": 1.0,
    })
    for head in ("reward", "cont", "actor", "critic"):
        _require(cfg, source, {f"model.{head}.act": "SiLU", f"model.{head}.norm": True})
    units = {h: _get(cfg, f"model.{h}.units", source) for h in ("reward", "cont", "actor",
                                                                  "critic")}
    if len(set(units.values())) != 1:
        raise ImportFailed(f"{source}: head widths differ ({units}); arb4wm victims use one "
                           f"width for every head")
    bins = {h: _get(cfg, f"model.{h}.dist.bin_num", source) for h in ("reward", "critic")}
    if len(set(bins.values())) != 1:
        raise ImportFailed(f"{source}: reward and critic bins differ ({bins})")
    blocks = _get(cfg, "model.rssm.blocks", source)
    if rep == "dreamer":
        _require(cfg, source, {"model.decoder.cnn.bspace": blocks,
                               "model.decoder.cnn.depth": _get(cfg, "model.encoder.cnn.depth",
                                                               source),
                               "model.decoder.cnn.units": units["actor"],
                               "model.decoder.cnn.kernel_size": 5,
                               "model.decoder.cnn.mults": [2, 3, 4, 4],
                               "model.decoder.mlp_keys": "$^"})
    return dict(cfg=cfg, rep_loss=rep, units=units["actor"], bins=bins["reward"], source=source)


def r2dreamer_preset(info: dict):
    """Our :class:`~arb4wm.agents.Preset` for an r2dreamer run: the architecture from its
    config, the training settings too (recorded; they matter only to continue training), the
    rest the paper preset's (which is R2-Dreamer's)."""
    from .agents.presets import PAPER

    c, src = info["cfg"], info["source"]
    m = lambda key: _get(c, "model." + key, src)  # noqa: E731
    ls = m("loss_scales")
    pro = m("dreamer_pro")
    horizon = float(m("horizon"))
    values = dict(
        deter=m("rssm.deter"), hidden=m("rssm.hidden"), stoch=m("rssm.stoch"),
        classes=m("rssm.discrete"), blocks=m("rssm.blocks"), cnn_depth=m("encoder.cnn.depth"),
        units=info["units"], bins=info["bins"], unimix=float(m("rssm.unimix_ratio")),
        horizon=m("imag_horizon"), discount=1 - 1 / horizon, lam=float(m("lamb")),
        entropy=float(m("act_entropy")), slow_critic_fraction=float(m("slow_target_fraction")),
        free_bits=float(m("kl_free")), dyn_scale=float(ls["dyn"]), rep_scale=float(ls["rep"]),
        reward_scale=float(ls["rew"]), cont_scale=float(ls["con"]),
        policy_scale=float(ls["policy"]), value_scale=float(ls["value"]),
        repval_scale=float(ls["repval"]), decoder_scale=float(ls["recon"]),
        barlow_scale=float(ls["barlow"]), barlow_offdiag=float(m("r2dreamer.lambd")),
        infonce_scale=float(ls["infonce"]), swav_scale=float(ls["swav"]),
        temp_scale=float(ls["temp"]), norm_scale=float(ls["norm"]),
        proto_count=pro["num_prototypes"], proto_dim=pro["proto_dim"],
        proto_temperature=float(pro["temperature"]), sinkhorn_eps=float(pro["sinkhorn_eps"]),
        sinkhorn_iters=pro["sinkhorn_iters"], proto_ema=float(pro["ema_update_fraction"]),
        proto_freeze_updates=pro["freeze_prototypes_iters"],
        proto_shift=int(pro["aug"]["max_delta"]),
        lr=float(m("lr")), betas=(float(m("beta1")), float(m("beta2"))), eps=float(m("eps")),
        agc=float(m("agc")), agc_pmin=float(m("pmin")), warmup=m("warmup"),
        batch=_get(c, "batch_size", src), seq_len=_get(c, "batch_length", src),
        train_ratio=float(_get(c, "env.train_ratio", src)), envs=_get(c, "env.env_num", src),
        decoder_out="sigmoid",
    )
    if values["deter"] % values["blocks"]:
        raise ImportFailed(f"{src}: deter {values['deter']} is not a multiple of blocks "
                           f"{values['blocks']}")
    try:
        return dataclasses.replace(PAPER, **values)
    except (TypeError, ValueError) as err:
        raise ImportFailed(f"{src}: {err}") from None


def task_of_config(info: dict) -> str | None:
    """Our task id for the config's ``env.task`` (``dmc_reacher_easy`` -> ``dmc/reacher-easy``),
    or None when it names none of ours."""
    from .envs import tasks

    name = str(_get(info["cfg"], "env.task", info["source"]))
    suite, _, rest = name.partition("_")
    guess = f"{suite}/{rest.replace('_', '-')}"
    return guess if guess in tasks() else None


# ----------------------------------------------------------------------------- weights


def _block(w):  # (O/G, I/G, G) -> (G, I/G, O/G)
    return w.permute(2, 1, 0).contiguous()


def _mlp(ref: str, ours: str, name: str, layers: int) -> dict:
    m = {}
    for i in range(layers):
        m[f"{ref}.mlp.layers.{name}_linear{i}.weight"] = f"{ours}.body.{i}.0.weight"
        m[f"{ref}.mlp.layers.{name}_linear{i}.bias"] = f"{ours}.body.{i}.0.bias"
        m[f"{ref}.mlp.layers.{name}_norm{i}.weight"] = f"{ours}.body.{i}.1.scale"
    m[f"{ref}.last.weight"] = f"{ours}.out.weight"
    m[f"{ref}.last.bias"] = f"{ours}.out.bias"
    return m


def _encoder(ref: str, ours: str) -> dict:
    m = {}
    for i in (0, 4, 8, 12):  # conv, (pool), norm, (act) per stage
        m[f"{ref}.encoders.0.layers.{i}.weight"] = f"{ours}.net.{i}.weight"
        m[f"{ref}.encoders.0.layers.{i}.bias"] = f"{ours}.net.{i}.bias"
        m[f"{ref}.encoders.0.layers.{i + 2}.weight"] = f"{ours}.net.{i + 2}.scale"
    return m


def r2dreamer_key_map(variant: str, preset) -> dict:
    """``{their key: our key or (our key, transform)}`` for the live weights of ``variant``."""
    m = _encoder("encoder", "encoder")
    r = "rssm._deter_net."
    for j, ours in enumerate(("in_deter", "in_stoch", "in_action")):
        m[f"{r}_dyn_in{j}.0.weight"] = f"rssm.{ours}.0.weight"
        m[f"{r}_dyn_in{j}.0.bias"] = f"rssm.{ours}.0.bias"
        m[f"{r}_dyn_in{j}.1.weight"] = f"rssm.{ours}.1.scale"
    m.update({
        r + "_dyn_hid.dyn_hid_0.weight": ("rssm.gru_hidden.weight", _block),
        r + "_dyn_hid.dyn_hid_0.bias": "rssm.gru_hidden.bias",
        r + "_dyn_hid.norm_0.weight": "rssm.gru_norm.scale",
        r + "_dyn_gru.weight": ("rssm.gru_out.weight", _block),  # gates [reset, cand, update]
        r + "_dyn_gru.bias": "rssm.gru_out.bias",  # per block on both sides: no reorder
        "rssm._obs_net.obs_net_0.weight": "rssm.posterior.0.0.weight",
        "rssm._obs_net.obs_net_0.bias": "rssm.posterior.0.0.bias",
        "rssm._obs_net.obs_net_n_0.weight": "rssm.posterior.0.1.scale",
        "rssm._obs_net.obs_net_logit.weight": "rssm.posterior.1.weight",
        "rssm._obs_net.obs_net_logit.bias": "rssm.posterior.1.bias",
        "rssm._img_net.img_net_logit.weight": "rssm.prior.2.weight",
        "rssm._img_net.img_net_logit.bias": "rssm.prior.2.bias",
    })
    for i in range(2):
        m[f"rssm._img_net.img_net_{i}.weight"] = f"rssm.prior.{i}.0.weight"
        m[f"rssm._img_net.img_net_{i}.bias"] = f"rssm.prior.{i}.0.bias"
        m[f"rssm._img_net.img_net_n_{i}.weight"] = f"rssm.prior.{i}.1.scale"
    m.update(_mlp("reward", "reward_head", "reward", 1))
    m.update(_mlp("cont", "cont_head", "cont", 1))
    m.update(_mlp("actor", "actor", "actor", 3))
    m.update(_mlp("value", "critic", "value", 3))
    m.update(_mlp("_slow_value", "slow_critic", "value", 3))
    if variant in ("r2dreamer", "infonce"):
        m["prj.w.weight"] = "rep.projector.weight"
    if variant == "dreamer":
        m.update(_decoder_map(preset))
    if variant == "dreamerpro":
        m["_prototypes"] = "rep.prototypes"
        for k in ("weight", "bias"):
            m[f"obs_proj.{k}"] = f"rep.obs_proj.{k}"
            m[f"feat_proj.{k}"] = f"rep.feat_proj.{k}"
            m[f"_ema_obs_proj.{k}"] = f"rep.ema_obs_proj.{k}"
        m.update(_encoder("_ema_encoder", "rep.ema_encoder"))
    return m


def _decoder_map(preset) -> dict:
    g, c, hw = preset.blocks, 4 * preset.cnn_depth, 16  # 4x4 minimum resolution

    def sp0_weight(w):  # theirs (O/G, I/G, G), out index (h*4+w)*(C/G) + j; ours j*HW + (h*4+w)
        w = _block(w)
        return w.reshape(g, w.shape[1], hw, c // g).transpose(2, 3).reshape(g, w.shape[1], -1)

    def sp0_bias(b):  # the same reordering of each block's outputs as the weight's
        return b.reshape(g, hw, c // g).transpose(1, 2).reshape(-1)

    def sp2_weight(w):  # theirs row (h*4+w)*C + c, ours c*HW + (h*4+w)
        return w.reshape(hw, c, -1).transpose(0, 1).reshape(hw * c, -1)

    def sp2_bias(b):
        return b.reshape(hw, c).T.reshape(-1)

    d = "decoder._cnn."
    m = {d + "sp0.weight": ("rep.decoder.from_deter.weight", sp0_weight),
         d + "sp0.bias": ("rep.decoder.from_deter.bias", sp0_bias),
         d + "sp1.0.weight": "rep.decoder.from_stoch.0.0.weight",
         d + "sp1.0.bias": "rep.decoder.from_stoch.0.0.bias",
         d + "sp1.1.weight": "rep.decoder.from_stoch.0.1.scale",
         d + "sp2.weight": ("rep.decoder.from_stoch.1.weight", sp2_weight),
         d + "sp2.bias": ("rep.decoder.from_stoch.1.bias", sp2_bias),
         d + "sp_norm.0.weight": "rep.decoder.norm.scale"}
    for i in (1, 5, 9, 13):
        m[d + f"layers.{i}.weight"] = f"rep.decoder.ups.{i}.weight"
        m[d + f"layers.{i}.bias"] = f"rep.decoder.ups.{i}.bias"
    for i in (2, 6, 10):
        m[d + f"layers.{i}.weight"] = f"rep.decoder.ups.{i}.scale"
    return m


FROZEN = "_frozen_"  # the reference's acting copies: same storage as the live modules


def _live_key(frozen_key: str) -> str:
    rest = frozen_key[len(FROZEN):]
    return rest.replace("slow_value.", "_slow_value.", 1) if rest.startswith("slow_value.") \
        else rest


def convert_r2dreamer(ref: dict, variant: str, preset, ours: dict, source: str) -> tuple[dict, list]:
    """Our state dict from the reference's ``agent_state_dict``; returns it and the ignored
    keys. ``ours``: the target's own state dict (names and shapes)."""
    keymap = r2dreamer_key_map(variant, preset)
    out, ignored = {}, []
    for key, value in ref.items():
        if not torch.is_tensor(value):
            raise ImportFailed(f"{source}: agent_state_dict[{key!r}] is a "
                               f"{type(value).__name__}, not a tensor")
        bad = int((~torch.isfinite(value)).sum()) if value.is_floating_point() else 0
        if bad:
            raise ImportFailed(f"{source}: agent_state_dict[{key!r}] has {bad} non-finite "
                               f"value(s) (NaN or inf) of {value.numel()}, expected finite "
                               f"weights: a diverged or damaged run cannot be a victim")
        if key.startswith(FROZEN):
            live = _live_key(key)
            if live not in ref or ref[live].shape != value.shape or not torch.equal(ref[live], value):
                raise ImportFailed(f"{source}: {key} should be the acting copy of {live} (the "
                                   f"same weights), and it is not: the file was edited or "
                                   f"written by other code")
            ignored.append(key)
            continue
        if key == "return_ema.ema_vals":
            if value.shape != (2,):
                raise ImportFailed(f"{source}: {key} has shape {tuple(value.shape)}, expected (2,)")
            out["ret_lo"], out["ret_hi"] = value[0].clone(), value[1].clone()
            continue
        if key not in keymap:
            raise ImportFailed(f"{source}: unexpected tensor {key!r} {tuple(value.shape)} for "
                               f"rep_loss={variant}: not part of the model arb4wm rebuilds "
                               f"(a different r2dreamer version or configuration?)")
        target = keymap.pop(key)
        target, fn = target if isinstance(target, tuple) else (target, None)
        value = value.detach().float()
        converted = fn(value).contiguous() if fn else value
        if ours[target].shape != converted.shape:
            raise ImportFailed(f"{source}: {key} has shape {tuple(value.shape)}, the config's "
                               f"sizes give {tuple(ours[target].shape)} for {target} (does "
                               f"config.yaml belong to this checkpoint?)")
        out[target] = converted.clone()
    if keymap:
        raise ImportFailed(f"{source}: tensors missing for rep_loss={variant}: "
                           f"{sorted(keymap)[:5]}" + (f" (+{len(keymap) - 5} more)"
                                                      if len(keymap) > 5 else ""))
    for key in ("bins", "updates"):  # ours alone: the two-hot bins (the same values), a counter
        out[key] = ours[key].clone()
    return out, ignored


def import_r2dreamer(latest, config, task: str, out, updates: int | None = None) -> dict:
    """Write an arb4wm victim (``out``) for an r2dreamer ``latest.pt`` and its ``config.yaml``
    on ``task``; returns the victim's config (what was imported, ignored and checked)."""
    from .agents.agent import Victim
    from .envs import task_spec
    from .io import file_digest
    from .io import save_checkpoint

    latest, out = Path(latest), Path(out)
    if out.is_dir():
        raise ImportFailed(f"--out {out} is a directory, expected the victim file to write "
                           f"(e.g. {out / 'victim.pt'})")
    task_spec(task)
    info = r2dreamer_config(config)
    named = task_of_config(info)
    if named is not None and named != task:
        raise ImportFailed(f"{config}: env.task is {info['cfg']['env']['task']} ({named}), "
                           f"and --task is {task}: a victim is evaluated on its own task")
    if not latest.is_file():
        raise FileNotFoundError(f"r2dreamer checkpoint {latest} does not exist")
    try:
        payload = torch.load(latest, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 (truncated zip, pickled code refused, ...)
        raise ImportFailed(f"{latest}: cannot be read as a weights-only torch file ({err})") from None
    if not isinstance(payload, dict) or not isinstance(payload.get("agent_state_dict"), dict):
        raise ImportFailed(f"{latest}: expected r2dreamer's {{'agent_state_dict', "
                           f"'optims_state_dict'}}, found "
                           f"{sorted(payload) if isinstance(payload, dict) else type(payload).__name__}")
    unknown = sorted(set(payload) - {"agent_state_dict", "optims_state_dict"})
    if unknown:
        raise ImportFailed(f"{latest}: unexpected top-level entries {unknown}")
    variant, preset = info["rep_loss"], r2dreamer_preset(info)
    ref = payload["agent_state_dict"]
    actor_rows = ref.get("actor.last.weight")
    if actor_rows is None:
        raise ImportFailed(f"{latest}: no actor.last.weight: not an r2dreamer agent")
    action_dim = actor_rows.shape[0] // 2
    from .agents import action_dim_of

    if action_dim != action_dim_of(task):
        raise ImportFailed(f"{latest}: its actor acts in {action_dim} dimensions, {task} in "
                           f"{action_dim_of(task)}")
    victim = Victim(variant, preset, action_dim)
    state, ignored = convert_r2dreamer(ref, variant, preset, victim.state_dict(), str(latest))
    if updates is None:  # the optimizer's step count, where the file has it
        updates = _optimizer_steps(payload.get("optims_state_dict"))
    state["updates"] = torch.tensor(int(updates or 0))
    victim.load_state_dict(state, strict=True)
    ignored_groups = sorted({k.split(".")[0] for k in ignored})
    cfg = dict(agent=variant, preset="imported", preset_values=preset.to_dict(), task=task,
               action_dim=action_dim, seed=int(info["cfg"].get("seed", 0)), steps=0, frames=0,
               render="default",
               imported=dict(source="NM512/r2dreamer", file=latest.name,
                             sha256=file_digest(latest, 64), config=Path(config).name,
                             config_sha256=hashlib.sha256(Path(config).read_bytes()).hexdigest(),
                             rep_loss=variant, env_task=info["cfg"]["env"]["task"],
                             updates=int(updates or 0),
                             ignored=(ignored_groups + (["optims_state_dict"]
                                                        if "optims_state_dict" in payload else []))))
    save_checkpoint(out, victim, cfg, [])
    return cfg


def _optimizer_steps(optims) -> int | None:
    try:
        state = optims["_optimizer"]["state"]
        steps = {int(s["step"]) for s in state.values() if "step" in s}
        return max(steps) if steps else None
    except (KeyError, TypeError, ValueError):
        return None


IMPORTERS = {"r2dreamer": import_r2dreamer}


def main_import(args) -> int:
    """``arb4wm import r2dreamer LATEST.pt --config config.yaml --task TASK --out victim.pt``."""
    if args.format not in IMPORTERS:
        raise ValueError(f"unknown format {args.format!r}; valid: {', '.join(IMPORTERS)}")
    try:
        cfg = IMPORTERS[args.format](args.checkpoint, args.config, args.task, args.out)
    except SchemaError as err:
        raise ValueError(str(err)) from None
    imp = cfg["imported"]
    print(f"imported {imp['rep_loss']} ({imp['source']}, {imp['updates']} updates) on "
          f"{cfg['task']} -> {args.out}; ignored: {', '.join(imp['ignored'])}")
    return 0
