"""The notebooks' figures, drawn from :mod:`arb4wm.analysis` frames (matplotlib, Agg-safe)."""
from __future__ import annotations

import numpy as np
import pandas as pd

from .analysis import AGENT_LABELS, OBJECTIVE_LABELS, OBJECTIVE_ORDER, ordered

OBJECTIVE_COLORS = {"policy_divergence": "#1f77b4", "policy_entropy": "#ff7f0e",
                    "value_suppression": "#2ca02c", "latent_drift": "#d62728",
                    "dynamics_consistency": "#9467bd", "random": "#7f7f7f"}
OPTIMIZER_STYLES = {"pgd": "-", "mifgsm": "-.", "fgsm": "--", "none": ":"}
OPTIMIZER_LABELS = {"pgd": "PGD (iterative)", "fgsm": "FGSM (single-step)",
                    "mifgsm": "MI-FGSM (iterative)", "none": "random noise"}


def pyplot():
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg",) and not _in_notebook():
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _in_notebook() -> bool:
    try:
        from IPython import get_ipython

        return get_ipython() is not None
    except ImportError:
        return False


def _grid(n: int, ncols: int = 4, size=(3.6, 2.9)):
    plt = pyplot()
    ncols = min(ncols, n)
    nrows = int(np.ceil(n / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(size[0] * ncols, size[1] * nrows),
                             squeeze=False, sharey=True)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return fig, list(axes.flat[:n])


def training_curves(curves: pd.DataFrame, baselines: dict | None = None,
                    reference: pd.DataFrame | None = None):
    """Eval score vs env steps, one subplot per task, a line per victim; baselines dashed; the
    shipped evaluation starred; learning-rate changes (``curves.attrs["lr_changes"]``, as
    :func:`arb4wm.analysis.training_curves` records them) as dotted verticals; ``reference``
    (:func:`arb4wm.analysis.published_reference`) as the published Dreamer's mean +- std band at
    the same frames (its ``agent`` column names it), over the steps the panel's victims
    trained."""
    tasks = list(dict.fromkeys(curves.task))
    # one colour per victim in every panel, also where a victim lacks a task
    palette = {v: f"C{i}" for i, v in enumerate(ordered(curves.victim, AGENT_LABELS))}
    fig, axes = _grid(len(tasks), ncols=3, size=(4.2, 3.0))
    shown = set()  # the published agents drawn so far (DreamerV3 on DMC, DreamerV2 on MetaWorld)
    for ax, task in zip(axes, tasks):
        g = curves[curves.task == task]
        for victim in ordered(g.victim, AGENT_LABELS):
            gv = g[g.victim == victim].sort_values("step")
            (line,) = ax.plot(gv.step / 1000, gv.score, marker="o", ms=3, color=palette[victim],
                              label=AGENT_LABELS.get(victim, victim))
            if "shipped" in gv:  # the evaluation whose weights are shipped, as a star
                s = gv[gv.shipped]
                ax.plot(s.step / 1000, s.score, "*", ms=11, color=line.get_color(), mec="k",
                        mew=0.6, zorder=5)
            # learning-rate changes (--retune or the schedule) at their exact steps, dotted, in
            # the victim's colour
            for c in curves.attrs.get("lr_changes", []):
                if (c["victim"], c["task"]) == (victim, task):
                    ax.axvline(c["step"] / 1000, color=line.get_color(), ls=":", lw=1)
                    ax.text(c["step"] / 1000, 0.02, f" lr {c['lr']:.0e}", color=line.get_color(),
                            fontsize=6, rotation=90, va="bottom")
        if "shipped" in g and g.shipped.any():
            ax.plot([], [], "*", ms=9, color="0.6", mec="k", mew=0.6, label="shipped weights")
        if reference is not None and (reference.task == task).any():
            r = reference[(reference.task == task)
                          & (reference.frames <= 2 * g.step.max() + 20_000)].sort_values("frames")
            steps = r.frames / 2 / 1000  # frames at action repeat 2 -> agent steps
            ax.fill_between(steps, r.mean_score - r.std_score, r.mean_score + r.std_score,
                            color="0.5", alpha=0.2, lw=0)
            agent = r.agent.iloc[0] if "agent" in r and len(r) else "DreamerV3"
            (ref_line,) = ax.plot(steps, r.mean_score, color="0.4", lw=1.2, ls="-.",
                                  label=f"{agent} (published, mean ± std)")
            if agent not in shown:  # its first panel; named there unless the first legend has it
                shown.add(agent)
                if ax is not axes[0]:
                    ax.legend(handles=[ref_line], fontsize=7, loc="upper left")
        for name, style in (("random", ":"), ("zero", "--")):
            if baselines and task in baselines and name in baselines[task]:
                ax.axhline(baselines[task][name], color="k", ls=style, lw=1,
                           label=f"{'uniform random' if name == 'random' else 'do-nothing'} policy")
        ax.set_title(task, fontsize=10)
        ax.set_xlabel("env steps (thousands; 2 frames each)")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("normalised score (held-out seeds)")
    axes[0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig


def clean_bars(clean: pd.DataFrame, baselines: dict | None = None):
    """Clean score per task and victim with CI whiskers; baseline policies as ticks."""
    plt = pyplot()
    tasks = list(dict.fromkeys(clean.task))
    victims = ordered(clean.victim, AGENT_LABELS)
    fig, ax = plt.subplots(figsize=(max(4.5, 1.8 * len(tasks) * max(1, len(victims)) / 2), 3.2))
    width = 0.8 / max(1, len(victims))
    for j, victim in enumerate(victims):
        g = clean[clean.victim == victim].set_index("task").reindex(tasks)
        x = np.arange(len(tasks)) + (j - (len(victims) - 1) / 2) * width
        err = np.vstack([g.score - g.ci_low, g.ci_high - g.score])
        ax.bar(x, g.score, width, yerr=err, capsize=3, label=AGENT_LABELS.get(victim, victim))
    for i, task in enumerate(tasks):
        for name, style in (("random", ":"), ("zero", "--")):
            if baselines and task in baselines:
                ax.hlines(baselines[task][name], i - 0.45, i + 0.45, colors="k", linestyles=style,
                          lw=1.2, label=("uniform random" if name == "random" else "do-nothing")
                          if i == 0 else None)
    ax.set_xticks(np.arange(len(tasks)), tasks, fontsize=8)
    ax.set_ylabel("clean normalised score")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=7, ncol=2)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return fig


def attack_curves(curves: pd.DataFrame, task: str | None = None):
    """Score vs eps, one subplot per victim: a colour per objective, solid = iterative (PGD),
    dashed = single-step (FGSM), dotted grey = random noise; shaded bands = CIs."""
    if task is not None:
        curves = curves[curves.task == task]
    victims = ordered(curves.victim, AGENT_LABELS)
    fig, axes = _grid(len(victims), ncols=4, size=(3.6, 3.0))
    for ax, victim in zip(axes, victims):
        g = curves[curves.victim == victim]
        for objective in ordered(g.objective, OBJECTIVE_ORDER):
            for optimizer in ordered(g[g.objective == objective].optimizer, OPTIMIZER_STYLES):
                c = g[(g.objective == objective) & (g.optimizer == optimizer)].sort_values("eps")
                color = OBJECTIVE_COLORS.get(objective, None)
                ax.plot(c.eps, c.score, OPTIMIZER_STYLES.get(optimizer, "-"), color=color, lw=1.4,
                        marker="o", ms=2.5)
                ax.fill_between(c.eps, c.ci_low, c.ci_high, color=color, alpha=0.10, lw=0)
        ax.set_title(AGENT_LABELS.get(victim, victim), fontsize=10)
        ax.set_xlabel("ε (L∞, [0, 1] pixel scale)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("normalised score" + (f" — {task}" if task else ""))
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=OBJECTIVE_COLORS[o], lw=2, label=OBJECTIVE_LABELS[o])
               for o in OBJECTIVE_ORDER if o in set(curves.objective)]
    handles += [Line2D([], [], color="k", ls=OPTIMIZER_STYLES[o], label=OPTIMIZER_LABELS[o])
                for o in ("pgd", "fgsm", "mifgsm") if o in set(curves.optimizer)]
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 5), fontsize=7,
               bbox_to_anchor=(0.5, -0.02))
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    return fig


def table_heatmap(table: pd.DataFrame, title: str, fmt: str = ".2f", cmap: str = "viridis"):
    """A (victims x columns) table as an annotated heat map; the colour scale runs from 0 to
    max(1, the largest value), and each annotation is black or white by the luminance of its cell."""
    plt = pyplot()
    cols = [c for c in table.columns if c not in ("victim", "benchmark")
            and pd.api.types.is_numeric_dtype(table[c])]  # not e.g. the left-out pairs
    data = table[cols].to_numpy(dtype=float)
    labels = ([f"{b} · {v}" for b, v in zip(table["benchmark"], table["victim"])]
              if "benchmark" in table and table["benchmark"].nunique() > 1 else list(table["victim"]))
    fig, ax = plt.subplots(figsize=(1.0 * len(cols) + 2, 0.5 * len(table) + 1.4))
    im = ax.imshow(data, cmap=cmap, vmin=0, vmax=max(1.0, np.nanmax(data)), aspect="auto")
    ax.set_xticks(range(len(cols)), cols, rotation=30, ha="right", fontsize=8)
    ax.set_yticks(range(len(table)), labels, fontsize=8)
    for i in range(data.shape[0]):
        for j in range(data.shape[1]):
            r, g, b, _ = im.cmap(im.norm(data[i, j]))
            dark = 0.299 * r + 0.587 * g + 0.114 * b < 0.5
            ax.text(j, i, "–" if np.isnan(data[i, j]) else format(data[i, j], fmt),
                    ha="center", va="center", fontsize=7,
                    color="w" if dark else "k")
    ax.set_title(title, fontsize=10)
    fig.colorbar(im, ax=ax, fraction=0.03)
    fig.tight_layout()
    return fig


MODE_STYLES = {"first_half": ("#1f77b4", "first half attacked"),
               "second_half": ("#d62728", "second half attacked"), "full": ("#555555", "every frame")}


def per_step(steps: pd.DataFrame, task: str | None = None):
    """Latent drift (top) and value (bottom) over the episode, one column per victim, for
    first-half vs second-half attacks; the shaded span is the attacked half."""
    plt = pyplot()
    if task is not None:
        steps = steps[steps.task == task]
    victims = ordered(steps.victim, AGENT_LABELS)
    fig, axes = plt.subplots(2, len(victims), figsize=(3.6 * len(victims), 5.2), squeeze=False,
                             sharex=True)
    for j, victim in enumerate(victims):
        g = steps[steps.victim == victim]
        for mode in ordered(g["mode"], MODE_STYLES):
            c = g[g["mode"] == mode].sort_values("t")
            color, label = MODE_STYLES.get(mode, ("k", mode))
            axes[0, j].plot(c.t, c.latent_drift, color=color, lw=1.2, label=label)
            axes[1, j].plot(c.t, c.value, color=color, lw=1.2, label=f"value, {label}")
            on = c.t[c.attacked > 0.5]
            if len(on):
                for ax in axes[:, j]:
                    ax.axvspan(on.min(), on.max(), color=color, alpha=0.06, lw=0)
        clean = g.groupby("t").value_clean.mean()
        axes[1, j].plot(clean.index, clean.values, color="k", ls="--", lw=1, label="clean shadow value")
        axes[0, j].set_title(AGENT_LABELS.get(victim, victim), fontsize=10)
        axes[1, j].set_xlabel("agent step")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("latent drift ‖Δz‖² + ‖Δh‖²")
    axes[1, 0].set_ylabel("critic value")
    axes[0, 0].legend(fontsize=7)
    axes[1, 0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def recovery_bars(summary: pd.DataFrame):
    """Pooled defense recovery per defense (groups), naive vs adaptive (hatched), per victim."""
    plt = pyplot()
    victims = ordered(summary.victim, AGENT_LABELS)
    defenses = list(dict.fromkeys(summary.defense))
    fig, axes = plt.subplots(1, len(defenses), figsize=(3.4 * len(defenses), 3.0), squeeze=False,
                             sharey=True)
    width = 0.8 / max(1, len(victims))
    for ax, defense in zip(axes[0], defenses):
        g = summary[summary.defense == defense]
        for j, victim in enumerate(victims):
            for k, adaptive in enumerate((False, True)):
                r = g[(g.victim == victim) & (g.adaptive == adaptive)]
                if r.empty:
                    continue
                x = k + (j - (len(victims) - 1) / 2) * width
                ax.bar(x, r.recovery.iloc[0], width, color=f"C{j}", hatch="//" if adaptive else None,
                       edgecolor="k", lw=0.5, label=AGENT_LABELS.get(victim, victim) if k == 0 else None)
        ax.axhline(0, color="k", lw=0.8)
        ax.axhline(1, color="k", lw=0.8, ls=":")
        ax.set_xticks([0, 1], ["naive", "adaptive (BPDA/EOT)"], fontsize=8)
        ax.set_title(defense, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    axes[0, 0].set_ylabel("pooled recovery (1 = clean restored)")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def transfer_heatmap(matrix: pd.DataFrame, white: pd.DataFrame):
    """Source (rows) -> target (columns) transfer drop; the white-box drop on the diagonal in
    brackets, for contrast (it is not part of the transfer colour scale)."""
    plt = pyplot()
    data = matrix.to_numpy(dtype=float)
    fig, ax = plt.subplots(figsize=(1.3 * data.shape[1] + 2, 1.0 * data.shape[0] + 1.2))
    vmax = max(0.05, np.nanmax(data) if np.isfinite(data).any() else 0.05)
    im = ax.imshow(np.ma.masked_invalid(data), cmap="magma_r", vmin=0, vmax=vmax)
    wb = dict(zip(white.victim, white["white-box drop"]))
    for i in range(data.shape[0]):
        for j in range(data.shape[1]):
            if np.isfinite(data[i, j]):
                ax.text(j, i, f"{data[i, j]:.3f}", ha="center", va="center", fontsize=8,
                        color="w" if data[i, j] > 0.6 * vmax else "k")
            elif i == j and matrix.index[i] in wb:
                ax.text(j, i, f"[{wb[matrix.index[i]]:.3f}]\nwhite-box", ha="center", va="center",
                        fontsize=7, color="#444")
    ax.set_xticks(range(data.shape[1]), matrix.columns, rotation=30, ha="right", fontsize=8)
    ax.set_yticks(range(data.shape[0]), matrix.index, fontsize=8)
    ax.set_xlabel("target victim")
    ax.set_ylabel("source (crafts the perturbation)")
    fig.colorbar(im, ax=ax, fraction=0.04, label="transfer drop = 1 − nAUC")
    fig.tight_layout()
    return fig


def radar(table: pd.DataFrame, dimensions):
    """The overview radar: each victim's mapped dimensions, weighted score in the legend. A
    dimension the ranking left out (undefined for some victim) is not drawn; the title says so,
    and the figure's title is the table's (:func:`arb4wm.analysis.ranking_title`: "partial
    ranking" with the weights used). With the table's bootstrap rank frequencies (``P(1st)``,
    ...) they are written beside each victim's bar."""
    plt = pyplot()
    shown = [d for d in dimensions if table[f"{d} (mapped)"].notna().all()]
    left_out = [d for d in dimensions if d not in shown]
    k = len(shown)
    angles = np.linspace(0, 2 * np.pi, k, endpoint=False).tolist()
    fig = plt.figure(figsize=(8.5, 3.8))
    ax = fig.add_subplot(1, 2, 1, polar=True)
    for i, r in table.iterrows():
        vals = [float(r[f"{d} (mapped)"]) for d in shown]
        ax.plot(angles + angles[:1], vals + vals[:1], lw=1.5, label=f"{r['victim']} ({r['score']:.3f})")
        ax.fill(angles + angles[:1], vals + vals[:1], alpha=0.08)
    ax.set_xticks(angles, [d.replace(" nAUC", "\nnAUC") for d in shown], fontsize=7)
    if left_out:
        ax.set_title("left out (undefined): " + ", ".join(left_out), fontsize=7)
    ax.tick_params(axis="y", labelsize=6)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.15, 1.05))
    bx = fig.add_subplot(1, 2, 2)
    order = table.sort_values("score")
    bx.barh(order.victim, order.score, color="C0")
    bx.set_xlabel("weighted robustness score")
    ranks = [c for c in table.columns if c.startswith("P(")]
    if ranks:  # the bootstrap rank frequencies beside each bar
        for y, (_, r) in enumerate(order.iterrows()):
            bx.text(float(r.score), y, "  " + " ".join(f"{c} {r[c]:.2f}" for c in ranks[:3]),
                    va="center", fontsize=6)
    title = table.attrs.get("title", "")
    if title:  # "partial ranking" names the dimensions left out and the weights used
        import textwrap

        fig.suptitle("\n".join(textwrap.wrap(title, 120)), fontsize=7)
    bx.set_xlim(min(order.score.min() * 0.95, order.score.min() - 0.01), order.score.max() * 1.02)
    bx.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    return fig


def saliency_grid(study: dict, victims, conditions):
    """Rows: victims; columns: clean and each objective. The frame shown (perturbed under
    attack), the normalised occlusion saliency over it, the target as a yellow dot."""
    plt = pyplot()
    target = study["rollout"]["target"]
    fig, axes = plt.subplots(len(victims), len(conditions),
                             figsize=(1.9 * len(conditions), 2.0 * len(victims)), squeeze=False)
    for i, v in enumerate(victims):
        for j, c in enumerate(conditions):
            ax = axes[i, j]
            ax.imshow(np.clip(study["images"][(v, c)], 0, 1))
            ax.imshow(study["maps"][(v, c)], cmap="inferno", alpha=0.6)
            if target is not None:
                ax.scatter([target[1]], [target[0]], s=28, c="yellow", edgecolors="k",
                           linewidths=0.6)
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title("Clean" if c == "clean" else OBJECTIVE_LABELS.get(c, c), fontsize=9)
            if j == 0:
                ax.set_ylabel(AGENT_LABELS.get(v, v), fontsize=9)
    fig.tight_layout()
    return fig
