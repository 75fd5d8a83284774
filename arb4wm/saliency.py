"""Occlusion saliency of the policy mean (paper §6.5, Fig. 8, Table 5).

A *shared rollout*: one episode of the task, driven by the first victim's policy mean, recorded
frame by frame, so every victim is shown exactly the same frames. ``frame`` counts observations
from 1, as the paper does ("the 20th frame": the 20th observation, index 19 after 19 agent
steps). Each victim filters the frames before it through its own belief and, at that frame, we
measure how much its policy mean moves when a
``patch`` x ``patch`` square (stride ``stride``) is replaced by ``fill``: the saliency of a pixel
is the mean change ||mu(occluded) - mu(frame)||_2 over the patches that cover it. Under attack
the frame is first perturbed (PGD, eps = 0.06, 10 steps by default) with one objective, and the
occlusions are applied to the perturbed frame.

The latent sample is drawn with one noise for the scored frame, the one the rollout used there
(``seed * 7919 + index``): the clean outputs the attack starts from and every occluded copy, clean
or attacked, use it, so the map shows the effect of the pixels, not of sampling noise. The
attack itself draws its own latent samples (it does not know the victim's, as in the evaluator).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from . import metrics
from .agents import State

if TYPE_CHECKING:
    import pandas as pd

PATCH, STRIDE, FILL = 8, 4, 0.5  # defaults: an 8x8 grey square every 4 pixels


def target_pixel(env) -> tuple[float, float, float] | None:
    """(row, col, radius) in image pixels of the task's target, projected from the simulator's
    own target position through the rendering camera (DMC tasks with a ``target`` geom, such as
    reacher); None for a task without one (its target metrics are then undefined)."""
    from dm_control.mujoco.engine import Camera

    backend = env._backend
    from .envs import DMCBackend

    if not isinstance(backend, DMCBackend):
        return None
    physics = backend._env.physics
    try:
        pos = np.array(physics.named.data.geom_xpos["target"])
        size = float(physics.named.model.geom_size["target", 0])
    except (KeyError, ValueError):
        return None
    from .envs import IMAGE_SIZE

    m = Camera(physics, IMAGE_SIZE, IMAGE_SIZE, camera_id=backend._camera).matrix

    def project(p):
        u, v, w = m @ np.append(p, 1.0)
        return np.array([v / w, u / w])  # (row, col)

    center = project(pos)
    radius = max(np.linalg.norm(project(pos + np.array([size, 0, 0])) - center),
                 np.linalg.norm(project(pos + np.array([0, size, 0])) - center))
    return float(center[0]), float(center[1]), float(radius)


def target_mask(row: float, col: float, radius: float, size: int = 64,
                min_radius: float = 2.0) -> np.ndarray:
    """Boolean (size, size) disk of the target (at least ``min_radius`` pixels)."""
    rows, cols = np.indices((size, size))
    return (rows - row) ** 2 + (cols - col) ** 2 <= max(radius, min_radius) ** 2


def _check_frame(frame) -> int:
    if isinstance(frame, bool) or int(frame) != frame or frame < 1:
        raise ValueError(f"frame={frame!r}: the 1-based observation to score (1 = the first, "
                         "the paper's 20th frame is frame=20)")
    return int(frame)


def frame_noise_seed(seed: int, index: int) -> int:
    """The latent-noise seed of observation ``index`` (0-based) in the shared rollout of
    episode ``seed``: the rollout, every belief and the scored frame use it."""
    return int(seed) * 7919 + int(index)


def shared_rollout(driver, task_id: str, seed: int, frame: int = 20) -> dict:
    """The first ``frame`` observations (uint8 (frame, 3, 64, 64)) of episode ``seed``, driven
    by ``driver``'s policy mean, the actions taken between them (frame - 1, A) and the target's
    (row, col, radius) in the last one (``frame`` counts from 1)."""
    from .envs import make_env

    frame = _check_frame(frame)
    env = make_env(task_id, seed, episode_frames=2 * frame, render=driver.render)
    try:
        frames, actions = [env.reset()], []
        state = driver.initial_state(1)
        first = torch.ones(1, dtype=torch.bool, device=driver.device)
        gen = torch.Generator(device=driver.device)
        for t in range(frame - 1):
            x = torch.as_tensor(frames[-1][None], device=driver.device).float() / 255
            with torch.no_grad():
                out, state = driver.observe(x, state, first,
                                            generator=gen.manual_seed(frame_noise_seed(seed, t)))
            first = torch.zeros_like(first)
            actions.append(out.action[0].cpu().numpy())
            obs, _, _, _ = env.step(actions[-1])
            frames.append(obs)
        target = target_pixel(env)
    finally:
        env.close()
    return dict(frames=np.stack(frames), actions=np.stack(actions) if actions else
                np.zeros((0, driver.action_dim), np.float32), target=target, seed=seed,
                frame=frame)


def _belief(victim, frames: np.ndarray, actions: np.ndarray, seed: int) -> State:
    """The victim's state after filtering ``frames`` with the actions that were actually taken
    (the driver's): its input for the next frame."""
    state = victim.initial_state(1)
    first = torch.ones(1, dtype=torch.bool, device=victim.device)
    gen = torch.Generator(device=victim.device)
    for t, f in enumerate(frames):
        x = torch.as_tensor(f[None], device=victim.device).float() / 255
        with torch.no_grad():
            _, state = victim.observe(x, state, first,
                                      generator=gen.manual_seed(frame_noise_seed(seed, t)))
        state = state.with_action(torch.as_tensor(actions[t][None], device=victim.device,
                                                  dtype=torch.float32))
        first = torch.zeros_like(first)
    return state


def occlusion_map(victim, x: torch.Tensor, state: State, first, noise_seed: int,
                  patch: int = PATCH, stride: int = STRIDE, fill: float = FILL) -> np.ndarray:
    """(64, 64) non-negative saliency of the policy mean for one frame ``x`` (1, 3, 64, 64)."""
    size = x.shape[-1]
    if not 1 <= patch <= size or not 1 <= stride <= size:
        raise ValueError(f"patch={patch}, stride={stride}: both must lie in [1, {size}]")
    if not 0.0 <= fill <= 1.0:
        raise ValueError(f"fill={fill}: a pixel value in [0, 1]")
    starts = list(range(0, size - patch + 1, stride))
    if starts[-1] != size - patch:
        starts.append(size - patch)  # cover the last rows/columns too
    coords = [(r, c) for r in starts for c in starts]

    def means(images):
        # one image at a time with a freshly seeded generator: every copy draws the same
        # latent noise, so only the pixels differ
        out = []
        for img in images:
            with torch.no_grad():
                o, _ = victim.observe(img[None], state, first,
                                      generator=gen.manual_seed(int(noise_seed)))
            out.append(o.mean)
        return torch.cat(out)

    gen = torch.Generator(device=x.device)
    base = means(x)[0]
    occluded = x.repeat(len(coords), 1, 1, 1)
    for k, (r, c) in enumerate(coords):
        occluded[k, :, r:r + patch, c:c + patch] = fill
    delta = (means(occluded) - base).norm(dim=-1).cpu().numpy()  # (P,)
    total = np.zeros((size, size))
    count = np.zeros((size, size))
    for d, (r, c) in zip(delta, coords):
        total[r:r + patch, c:c + patch] += d
        count[r:r + patch, c:c + patch] += 1
    return total / np.maximum(count, 1)


def saliency_study(victims: dict, task_id: str, seed: int = 20, frame: int = 20,
                   objectives=("policy_divergence", "policy_entropy", "dynamics_consistency",
                               "value_suppression", "latent_drift"),
                   eps: float = 0.06, steps: int = 10, patch: int = PATCH, stride: int = STRIDE,
                   fill: float = FILL, attack_seed: int = 0) -> dict:
    """Maps and metrics for every victim (``{name: victim}``), clean and under each objective.

    Returns ``dict(rollout=..., maps={(victim, condition): (64, 64) normalised map},
    images={(victim, condition): (64, 64, 3) float frame shown}, metrics=DataFrame)``."""
    import pandas as pd

    from .evaluator import AttackSpec, craft, Seeds

    names = list(victims)
    if not names:
        raise ValueError("saliency_study needs at least one victim")
    looks = {n: getattr(v, "render", "default") for n, v in victims.items()}
    if len(set(looks.values())) > 1:  # one rollout's frames are shown to every victim
        raise ValueError(f"saliency_study's victims were trained with different render looks "
                         f"({looks}); compare victims of one look")
    frame = _check_frame(frame)
    index = frame - 1  # the scored observation (0-based)
    noise = frame_noise_seed(seed, index)  # its one latent draw
    roll = shared_rollout(victims[names[0]], task_id, seed, frame)
    target = roll["target"]
    mask = target_mask(*target) if target is not None else None
    maps, images, rows = {}, {}, []
    for name in names:
        v = victims[name]
        state = _belief(v, roll["frames"][:index], roll["actions"], seed)
        first = torch.zeros(1, dtype=torch.bool, device=v.device) if index else \
            torch.ones(1, dtype=torch.bool, device=v.device)
        x = torch.as_tensor(roll["frames"][index][None], device=v.device).float() / 255
        g = Seeds(attack_seed, v.device)
        with torch.no_grad():  # the frame's own draw, as the occlusion maps use
            clean_out, _ = v.observe(x, state, first,
                                     generator=torch.Generator(device=v.device).manual_seed(noise))
        for condition in ("clean", *objectives):
            if condition == "clean":
                xs = x
            else:
                spec = AttackSpec(objective=condition, optimizer="pgd", eps=eps,
                                  alpha=eps / steps, steps=steps)
                xs = craft(spec, v, x, state, first, clean_out, g, index).detach()
            s = occlusion_map(v, xs, state, first, noise_seed=noise, patch=patch,
                              stride=stride, fill=fill)
            smap = metrics.normalise_saliency(s)
            maps[(name, condition)] = smap
            images[(name, condition)] = xs[0].permute(1, 2, 0).cpu().numpy()
            rows.append(dict(victim=name, condition=condition,
                             target_ratio=metrics.target_ratio(smap, mask)
                             if mask is not None else float("nan"),
                             center_distance=metrics.center_distance(smap, target[:2])
                             if target is not None else float("nan"),
                             entropy=metrics.saliency_entropy(smap),
                             linf=float((xs - x).abs().max())))
    return dict(rollout=roll, mask=mask, maps=maps, images=images, metrics=pd.DataFrame(rows))


def table5(m) -> pd.DataFrame:
    """Table 5: per victim, clean and attack-averaged metrics with their deltas; per objective,
    the average over victims."""
    import pandas as pd

    from .analysis import AGENT_LABELS, OBJECTIVE_LABELS

    out = []
    for group, key, labels in (("Model", "victim", AGENT_LABELS),):
        for v, g in m.groupby(key, sort=False):
            clean = g[g.condition == "clean"].iloc[0]
            atk = g[g.condition != "clean"]
            out.append(dict(group=group, name=labels.get(v, v),
                            **_deltas(clean, atk)))
    clean_all = m[m.condition == "clean"]
    for obj, g in m[m.condition != "clean"].groupby("condition", sort=False):
        out.append(dict(group="Attack", name=OBJECTIVE_LABELS.get(obj, obj),
                        **_deltas(clean_all.mean(numeric_only=True), g)))
    return pd.DataFrame(out)


def _deltas(clean, atk) -> dict:
    d = {}
    for k, label in (("target_ratio", "Target Ratio"), ("center_distance", "Center Dist."),
                     ("entropy", "Entropy")):
        c, a = float(clean[k]), float(atk[k].mean())
        d[f"Clean {label}"], d[f"Attack {label}"], d[f"Δ {label}"] = c, a, a - c
    return d
