# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 03 — Temporal attack modes (Table 4) and whether the belief recovers
#
# The same objectives as notebook 02, but the perturbation is applied only on some frames:
# **full-frame**, the **first half** or the **second half** of the episode, or **sparsely** every
# n-th agent step (n = 2, 4, 6; one agent step = two simulator frames at action repeat 2). **Table 4** gives the mean nAUC (over tasks and optimisers) per mode, on
# the ε grid the modes share. Beyond the paper, **timed** n is the strategically-timed attack (Lin
# et al., IJCAI 2017): the same number of attacked steps as sparse n, ceil(T/n), but chosen online,
# per episode, where the victim is most sensitive (its value's gradient at the clean frame is large
# against its own past steps); nothing after the current step is known to it.
#
# *What to look at:* attacking half the frames removes much less than half the damage if the
# latent state carries the corruption forward — compare first-half with second-half (same number
# of attacked frames, different timing). The table cannot show *when* the harm happens, so the
# figure below follows the per-step latent drift (the attacked belief's distance from the clean
# shadow's) and the critic's value: after a first-half attack stops, does the drift decay back to
# zero (the belief recovers) or does it stay (the agent has left the states it knows)? The `quick`
# profile uses short episodes and few seeds, so "half" is a few dozen steps.

# %% tags=["parameters"]
profile = "quick"  # smoke, quick or paper; names the output folder figures/<profile>/
victims = "zoo"  # zoo: every agent the zoo holds; or a list of agent names
tasks = ["dmc/walker-stand"]  # quick: the tasks every victim clears at 100 frames (analysis.eligible_tasks(100)); or "zoo", "zoo:dmc", a list
pairs = "available"  # available: skip victim-task pairs without a checkpoint; all: none missing
seeds = [200, 201, 202]  # evaluation episode seeds, from the quick block (arb4wm.seeds: 200-299)
episode_frames = 100  # None: the task's full length, 1000 frames on DMC
checkpoints = "zoo"  # zoo: the shipped victims; or a path template with {agent} and {task_slug}
store = None  # results folder; None: $ARB4WM_RESULTS, else results/ in the repository
figures = None  # output folder; None: figures/<profile>/
executor = "local"  # local or ray
workers = 2  # local worker processes; 0 runs the cells in this kernel
confidence = 0.95  # level of every confidence interval
n_resamples = 2000  # resamples of the win shares and the setting share (no interval is a bootstrap)
seed = 0  # seed of every random draw in attacks and resampling
objectives = ["latent_drift", "random"]
optimizers = ["fgsm"]  # fgsm is single-step, pgd and mifgsm iterative
convergence = 2  # iterative attack curves rerun with twice the iterations (audit check 7)
eps = [0.0, 0.08]  # the budgets the paper's temporal modes share
modes = ["full", "first_half", "second_half", "sparse:2", "sparse:4", "timed:4"]  # sparse:2: a ranking dimension (07)
drift_objective = "latent_drift"  # the attack whose per-step traces are plotted
drift_optimizer = "fgsm"
drift_eps = 0.08

# %%
from arb4wm import notebook as nb
P = nb.parameters(globals(), "03_temporal_modes")
OUT = nb.output_dir(P, "03_temporal_modes")  # staged here until the last cell publishes them all
P

# %%
import functools

import matplotlib.pyplot as plt
from IPython.display import Markdown, display
from arb4wm import analysis, plots

# %%
exp = nb.notebook_experiment("03_temporal_modes", P)
df = nb.compute(exp, P)
print(f"{len(exp.cells())} cells, {len(df)} episodes")

# %% [markdown]
# ## Table 4 — mean nAUC per temporal mode
#
# Shown twice, as Table 2: *literal* (Eq. 15 as written, every task, zeros kept) and *under the
# exclusion rule* (a task stays for every victim or for none: iff every victim's one-sided 95%
# lower bound of clean score on the zoo's gate block clears the better blind baseline at this
# horizon; what is left out is named). At a horizon the zoo has no gate record for, the second
# table is not computed and the notebook says so.

# %%
cells = analysis.nauc_cells(df, extra=("mode", "n"), confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
written = nb.save_table(cells, OUT, "temporal_nauc_cells")
zoo_dir = nb.gate_zoo(exp)
w, literal4, gated4 = nb.both_tables(functools.partial(analysis.table4, cells, zoo_dir=zoo_dir),
                                     OUT, "table4_temporal", title="Table 4, ")
written += w
table4 = gated4 if gated4 is not None else literal4
written += nb.like_for_like(df, [cells], functools.partial(
    analysis.table4, zoo_dir=zoo_dir, literal=gated4 is None), OUT, "table4_common_tasks")
avg = table4.groupby("mode", sort=False)["Avg."].mean()
print("mean Avg. per mode:", ", ".join(f"{m} {v:.3f}" for m, v in avg.items()))

# %%
# Table 4's Avg. with intervals over seeds (each seed paired across these tasks)
table4_ci = analysis.table4_intervals(df, cells, confidence=P.confidence, zoo_dir=zoo_dir, literal=gated4 is None)
written += nb.save_table(table4_ci, OUT, "table4_intervals")
display(Markdown(table4_ci.attrs["caption"] + "\n\n" + nb.markdown_table(table4_ci, ".3f")))

# %% [markdown]
# ## Strategically timed vs evenly spaced, at the same number of attacked steps
#
# Per victim and n: the mean nAUC of the sparse and the timed attack over the cells that ran both
# (same tasks, objectives, optimizers, ε grid and seeds), the mean paired difference timed − sparse
# (negative: choosing *when* to attack does more damage than spacing the same budget evenly), and
# in how many cells the difference is beyond its CI either way.

# %%
if {"sparse", "timed"} <= set(df["mode"]):
    timed_cells, timed_summary = analysis.timed_vs_sparse(df, confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
    written += nb.save_table(timed_cells, OUT, "timed_vs_sparse_cells")
    written += nb.save_table(timed_summary, OUT, "timed_vs_sparse")
    display(Markdown(nb.markdown_table(timed_summary, ".3f")))
else:
    print("this grid's modes have no timed:N beside a sparse:N: nothing to compare")

# %% [markdown]
# ## Per-step latent drift and value: first-half vs second-half attacks
#
# Mean over episodes. Shaded: the attacked half. Dashed: the value the clean shadow (the same
# victim fed the clean frames along the attacked trajectory) assigns.

# %%
steps = analysis.per_step(exp, nb.results_store(P), P.drift_objective, P.drift_optimizer, P.drift_eps)
written += nb.save_table(steps, OUT, "temporal_per_step")
for task in steps.task.unique():
    fig = plots.per_step(steps, task)
    written += nb.save_figure(fig, OUT, "temporal_per_step_" + task.replace("/", "-"))
    plt.show()
# "while attacked" = the steps the schedule attacked; "after" = from 5 steps past the last one
for (task, victim), g in steps[steps["mode"] == "first_half"].groupby(["task", "victim"]):
    hit = g[g.attacked > 0.5]
    during, after = hit.latent_drift.mean(), g[g.t >= hit.t.max() + 5].latent_drift.mean()
    verdict = ("episode too short to tell" if after != after  # NaN: no steps 5 past the attack
               else "recovers" if after < 0.5 * during else "does not recover")
    print(f"{task} {victim}: first-half attack, mean drift while attacked {during:.3f}, "
          f"after it stops {after:.3f} ({verdict})")

# %% [markdown]
# ## Attack audit: is the attack as strong as it should be?
#
# Computed from this notebook's own results (checks 5, 6, 7, 9, 12 and 13 of the attack sanity
# checks; `arb4wm.analysis.attack_audit`): the score should not rise with ε, PGD/APGD
# should be at least as damaging as FGSM, twice the iterations should lower nAUC by less than 0.02
# (on the `convergence` curves the grid reran so), every gradient objective should be at least as
# damaging as random noise of the same ε, the adaptive attack at least as damaging as the naive
# one, and the victim's own attack at least as damaging as a transferred one. Each comparison pairs episodes by seed
# and is a one-sided test, Holm-adjusted within its check; a ⚠️ marks a check with a comparison that fails beyond
# chance, and each check's unadjusted failures are set against the count expected by chance (binomial).

# %%
written += nb.audit(df, OUT, P, "attack_audit_temporal", exp=exp)

# %%
nb.provenance(OUT, "03_temporal_modes", P, written, extra=dict(cells=[c.key for c in exp.cells()]))
print("wrote", ", ".join(sorted(written)), "to", nb.shown(nb.final_dir(OUT)))

# %%
# the paper's findings that this notebook's results test (arb4wm.findings: one-sided tests over
# seeds, Holm-adjusted over these rows; "not measured" names the cells a finding needs)
from arb4wm import findings
findings.show(df, notebook="03");
