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
# three seeds, PGD only and one budget (ε ∈ {0, 0.08}) on the tasks every victim clears at 100
# frames (walker-stand, button-press, reach: a pipeline demonstration); the paper uses 20 seeds,
# full episodes, six budgets, the `paper` and `strong` settings and 20 tasks.

# %% tags=["parameters"]
profile = "quick"  # smoke, quick or paper; names the output folder figures/<profile>/
victims = "zoo"  # zoo: every agent the zoo holds; or a list of agent names
tasks = ["dmc/walker-stand", "metaworld/button-press", "metaworld/reach"]  # quick: the tasks every victim clears at 100 frames (analysis.eligible_tasks(100)); or "zoo", "zoo:dmc", a list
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
import functools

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
#
# Eq. 15 averages one single-step and one iterative optimizer: with both named settings in the
# grid, Table 2 is shown per setting (`paper`: FGSM and PGD, the paper's; `strong`: FGSM and
# APGD), never over every optimizer at once. Each is shown twice: *literal* (Eq. 15 as written,
# every task, zeros kept) and *under the exclusion rule* (a task stays for every victim or for
# none: it stays iff every victim's one-sided 95% lower bound of clean score on the zoo's gate
# block clears the task's better blind baseline at this horizon; what is left out is named). The
# zoo records the gate at full length: at another horizon the second table is not computed and
# the notebook says so.

# %%
cells = analysis.nauc_cells(df, confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
written += nb.save_table(cells, OUT, "nauc_cells")
zoo_dir = nb.gate_zoo(exp)
settings = analysis.complete_settings(df)
main = "paper" if "paper" in settings else None  # the paper-comparable Table 2
tables2 = {}
for name in [main] + [s for s in settings if s != main]:
    stem = "table2_mean_nauc" + ("" if name == main else f"_{name}")
    w, literal2, gated2 = nb.both_tables(
        functools.partial(analysis.table2, cells, setting=name, zoo_dir=zoo_dir), OUT, stem,
        title=f"Table 2 ({name or 'every optimizer'} setting), ")
    written += w
    tables2[name] = (literal2, gated2)
literal2, gated2 = tables2[main]
table2 = gated2 if gated2 is not None else literal2
# a ragged zoo: which victim has which task, and Table 2 on the tasks they all have
written += nb.like_for_like(df, [cells], functools.partial(
    analysis.table2, setting=main, zoo_dir=zoo_dir, literal=gated2 is None), OUT,
    "table2_common_tasks")
fig = plots.table_heatmap(table2, "mean nAUC (1 = no damage)"
                          + ("" if gated2 is not None else ", literal Eq. 15"))
written += nb.save_figure(fig, OUT, "table2_mean_nauc")
plt.show()
order = analysis.objective_ranking(table2)
print("objectives from strongest (lowest mean nAUC over victims) to weakest:", " > ".join(order))

# %%
# Table 2's Avg. and worst case with intervals over seeds (each seed paired across these tasks)
table2_ci = analysis.table2_intervals(df, cells, confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed,
                                      setting=main, zoo_dir=zoo_dir, literal=gated2 is None)
written += nb.save_table(table2_ci, OUT, "table2_intervals")
display(Markdown(table2_ci.attrs["caption"] + "\n\n" + nb.markdown_table(table2_ci, ".3f")))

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
w, literal3, gated3 = nb.both_tables(
    functools.partial(analysis.table3, cells, pairs, sure=P.confidence, zoo_dir=zoo_dir), OUT,
    "table3_strongest", ".2f", title="Table 3, ")
written += w
table3 = gated3 if gated3 is not None else literal3
display(Markdown(nb.markdown_table(pairs, ".3f")))
print(f"{int((pairs.win_share >= P.confidence).sum())} of {len(pairs)} pairs have a winner that "
      f"holds in >= {P.confidence:.0%} of {P.n_resamples} resamples")

# %% [markdown]
# ## The attack settings: paper and strong
#
# With `optimizers: [paper, strong]` the grid runs both named settings: `paper` is the paper's
# protocol (FGSM; PGD, 10 steps of ε/10), `strong` what a worst case needs (FGSM; APGD with
# restarts). Table 3 is then shown under each, and each cell's strongest-optimizer nAUC is
# compared: a stronger attack has the lower nAUC. The gap's paired CI over episode seeds (of the
# two picked optimizers) and a Benjamini-Hochberg list over the table's cells say which gaps are
# beyond chance: on a few seeds two equally strong attacks differ by a few hundredths either way.

# %%
if len(settings) > 1:
    for name in settings:
        pairs_s = analysis.strongest_per_pair(analysis.in_setting(df, name), n_resamples=P.n_resamples, seed=P.seed)
        written += nb.both_tables(functools.partial(
            analysis.table3, cells, pairs_s, sure=P.confidence, setting=name, zoo_dir=zoo_dir),
            OUT, f"table3_strongest_{name}", ".2f", title=f"Table 3, {name} setting, ")[0]
    gaps = analysis.setting_comparison(cells, df=df, confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
    written += nb.save_table(gaps, OUT, "attack_settings")
    share, share_lo, share_hi = analysis.setting_share(df, confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
    print(f"strong <= paper (strongest optimizer's nAUC) in {share:.0%} of {len(gaps)} victim-task-objective "
          f"cells ({P.confidence:.0%} interval over resampled seeds: {share_lo:.0%}-{share_hi:.0%}); "
          f"mean gap {gaps.gap.mean():+.3f}; {analysis.setting_null_share():.0%} by chance alone if every "
          f"optimizer did the same damage (each setting's best, FGSM shared)")
    print(f"{gaps.attrs['verdicts']}; in {gaps.same_optimizer.sum()} both settings' strongest is FGSM, "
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
# one, and the victim's own attack at least as damaging as a transferred one. Each comparison pairs episodes by seed
# and is a one-sided test, Holm-adjusted within its check; a ⚠️ marks a check with a comparison that fails beyond
# chance, and each check's unadjusted failures are set against the count expected by chance (binomial).

# %%
written += nb.audit(df, OUT, P, "attack_audit", exp=exp)

# %%
nb.provenance(OUT, "02_attack_objectives", P, written,
              extra=dict(cells=[c.key for c in exp.cells()]))
print("wrote", ", ".join(sorted(written)), "to", nb.shown(nb.final_dir(OUT)))

# %%
# the paper's findings that this notebook's results test (arb4wm.findings: one-sided tests over
# seeds, Holm-adjusted over these rows; "not measured" names the cells a finding needs)
from arb4wm import findings
findings.show(df, notebook="02");
