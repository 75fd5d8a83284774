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
# # 02 — Attack objectives: score vs ε (Figs. 2–3), mean nAUC (Table 2), strongest objective (Table 3)
#
# Each victim is attacked on every frame (full-frame mode) by the five white-box objectives — policy
# divergence, policy entropy, value suppression, latent drift, dynamics consistency — and by uniform
# random noise of the same L∞ budget, with a single-step (FGSM) and an iterative (PGD) optimiser.
#
# *What to look at:* how fast each curve falls from the clean score at ε = 0; whether the gradient
# objectives beat random noise of the same size (if not, the victim is not gradient-fragile at that
# budget); and whether the iterative optimiser (solid) is stronger than the single-step one (dashed).
# **Table 2** condenses each curve into its clean-normalised area (nAUC, Eq. 14; 1 = no damage,
# lower = more damage), averaged over tasks and optimisers (Eq. 15), and **Table 3** counts how often
# each objective is the strongest per victim–task pair. The `quick` profile runs short episodes on
# three seeds, PGD only and one budget (ε ∈ {0, 0.08}) on every zoo task; the paper uses 20 seeds,
# full episodes, six budgets, the `paper` and `strong` settings and 20 tasks.

# %% tags=["parameters"]
profile = "quick"  # smoke, quick or paper; names the output folder figures/<profile>/
victims = "zoo"  # zoo: every agent the zoo holds; or a list of agent names
tasks = "zoo"  # zoo: every task the zoo has a victim for (zoo:dmc, zoo:metaworld: one benchmark); or a list
pairs = "available"  # available: skip victim-task pairs without a checkpoint; all: none missing
seeds = [20, 21, 22]  # evaluation episode seeds; the paper uses 20-39
episode_frames = 100  # None: the task's full length, 1000 frames on DMC
checkpoints = "zoo"  # zoo: the shipped victims; or a path template with {agent} and {task_slug}
store = None  # results folder; None: $ARB4WM_RESULTS, else results/ in the repository
figures = None  # output folder; None: figures/<profile>/
executor = "local"  # local or ray
workers = 2  # local worker processes; 0 runs the cells in this kernel
confidence = 0.95  # bootstrap confidence level
n_resamples = 2000  # bootstrap resamples, BCa, seeded
seed = 0  # seed of every random draw in attacks and bootstrap
objectives = ["policy_divergence", "policy_entropy", "value_suppression", "latent_drift", "dynamics_consistency", "random"]
optimizers = ["pgd"]  # named settings (paper: fgsm, pgd; strong: fgsm, apgd) or optimizers (fgsm, pgd, mifgsm, pgd_madry, apgd)
eps = [0.0, 0.08]  # L-inf budgets on the 0-1 pixel scale, starting at 0
convergence = 2  # iterative attack curves rerun with twice the iterations (audit check 7)

# %%
from arb4wm import notebook as nb
P = nb.parameters(globals(), "02_attack_objectives")
OUT = nb.output_dir(P, "02_attack_objectives")  # staged here until the last cell publishes them all
P

# %%
import matplotlib.pyplot as plt
from IPython.display import Markdown, display
from arb4wm import analysis, plots

exp = nb.notebook_experiment("02_attack_objectives", P)
df = nb.compute(exp, P)
print(f"{len(exp.cells())} cells, {len(df)} episodes")

# %% [markdown]
# ## Score vs ε, one panel per victim (Figs. 2–3)

# %%
curves = analysis.attack_curves(df, confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
written = nb.save_table(curves, OUT, "attack_curves")
for task in curves.task.unique():
    fig = plots.attack_curves(curves, task)
    written += nb.save_figure(fig, OUT, "attack_curves_" + task.replace("/", "-"))
    plt.show()

# %% [markdown]
# ## Table 2 — mean nAUC per victim and objective

# %%
cells = analysis.nauc_cells(df, confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
written += nb.save_table(cells, OUT, "nauc_cells")
table2 = analysis.table2(cells)
written += nb.save_table(table2, OUT, "table2_mean_nauc")
display(Markdown(nb.markdown_table(table2, ".3f")))
# a ragged zoo: which victim has which task, and Table 2 on the tasks they all have
written += nb.like_for_like(df, [cells], analysis.table2, OUT, "table2_common_tasks")
fig = plots.table_heatmap(table2, "mean nAUC (1 = no damage)")
written += nb.save_figure(fig, OUT, "table2_mean_nauc")
plt.show()
order = analysis.objective_ranking(table2)
print("objectives from strongest (lowest mean nAUC over victims) to weakest:", " > ".join(order))

# %% [markdown]
# ## Table 3 — how often each objective is the strongest
#
# `count` is the paper's statistic. Pair by pair (`table3_pairs`), `margin` is how much lower the
# winner's nAUC is than the runner-up's, and `win_share` is how often the winner stays the winner
# when the episode seeds are resampled (paired bootstrap: every objective attacks the same seeds).
# `count_sure` counts only the wins with `win_share` ≥ `confidence`. A share near 1/2 is a coin toss,
# and that count can flip on another CPU or seed set.

# %%
pairs = analysis.strongest_per_pair(df, n_resamples=P.n_resamples, seed=P.seed)
written += nb.save_table(pairs, OUT, "table3_pairs")
table3 = analysis.table3(cells, pairs, sure=P.confidence)
written += nb.save_table(table3, OUT, "table3_strongest")
display(Markdown(nb.markdown_table(table3, ".2f")))
display(Markdown(nb.markdown_table(pairs, ".3f")))
print(f"{int((pairs.win_share >= P.confidence).sum())} of {len(pairs)} pairs have a winner that "
      f"holds in >= {P.confidence:.0%} of {P.n_resamples} resamples")

# %% [markdown]
# ## The attack settings: paper and strong
#
# With `optimizers: [paper, strong]` the grid runs both named settings: `paper` is the paper's
# protocol (FGSM; PGD, 10 steps of ε/10), `strong` what a worst case needs (FGSM; PGD of 2.5ε/10,
# whose steps can cross the ball; APGD with restarts). Table 3 is then shown under each, and each
# cell's strongest-optimizer nAUC is compared: a stronger attack has the lower nAUC. The gap's
# paired CI over episode seeds says which gaps are beyond chance: on a few seeds two equally
# strong attacks differ by a few hundredths either way.

# %%
settings = analysis.complete_settings(df)
if len(settings) > 1:
    for name in settings:
        pairs_s = analysis.strongest_per_pair(analysis.in_setting(df, name), n_resamples=P.n_resamples, seed=P.seed)
        table3_s = analysis.table3(analysis.in_setting(cells, name), pairs_s, sure=P.confidence)
        written += nb.save_table(table3_s, OUT, f"table3_strongest_{name}")
        display(Markdown(f"**Table 3, {name} setting**"))
        display(Markdown(nb.markdown_table(table3_s, ".2f")))
    gaps = analysis.setting_comparison(cells, df=df, confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
    written += nb.save_table(gaps, OUT, "attack_settings")
    share, share_lo, share_hi = analysis.setting_share(df, confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
    print(f"strong <= paper (strongest optimizer's nAUC) in {share:.0%} of {len(gaps)} victim-task-objective "
          f"cells ({P.confidence:.0%} interval over resampled seeds: {share_lo:.0%}-{share_hi:.0%}); "
          f"mean gap {gaps.gap.mean():+.3f}; {analysis.setting_null_share():.0%} by chance alone if every "
          f"optimizer did the same damage (strong's best of three, FGSM shared, against paper's best of two)")
    print(f"beyond chance ({P.confidence:.0%} CI of the gap over resampled episode seeds, each setting's strongest "
          f"optimizer picked again in each resample): strong stronger in {gaps.strong_stronger.sum()} cells, paper "
          f"stronger in {gaps.paper_stronger.sum()}; in {gaps.same_optimizer.sum()} both settings' strongest is FGSM, "
          f"which both hold")
else:
    print("one attack setting in this grid (" + (", ".join(settings) or "neither complete")
          + "): add optimizers: [paper, strong] to compare them")

# %% [markdown]
# ## Attack audit: is the attack as strong as it should be?
#
# Computed from this notebook's own results (checks 5, 6, 7, 9, 12 and 13 of the attack sanity
# checks; `arb4wm.analysis.attack_audit`): the score should not rise with ε, PGD/APGD
# should be at least as damaging as FGSM, twice the iterations should lower nAUC by less than 0.02
# (on the `convergence` curves the grid reran so), every gradient objective should be at least as
# damaging as random noise of the same ε, the adaptive attack at least as damaging as the naive
# one, and the victim's own attack at least as damaging as a transferred one. Each comparison pairs episodes by seed; a
# ⚠️ marks a check with a comparison that fails beyond chance.

# %%
written += nb.audit(df, OUT, P, "attack_audit", exp=exp)

# %%
nb.provenance(OUT, "02_attack_objectives", P, written,
              extra=dict(cells=[c.key for c in exp.cells()]))
print("wrote", ", ".join(sorted(written)), "to", nb.shown(nb.final_dir(OUT)))
