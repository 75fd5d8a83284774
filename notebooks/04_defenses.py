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
# # 04 — Input defenses: recovery, naive vs adaptive (Figs. 4–6)
#
# Each attack is repeated with an input defense in front of the victim — JPEG compression, a median
# filter, Gaussian noise — once **naive** (the attacker ignores the defense) and once **adaptive**
# (BPDA through JPEG/median, EOT over the noise). **Recovery** (Eq. 16) is the fraction of the lost
# score the defense wins back: 1 restores the clean score, 0 does nothing, below 0 hurts. We leave it
# undefined where the undefended attack removed less than 0.02 of the score (or raised it): the
# paper's Eq. 16 is undefined only at equality, but its ratio explodes on seed noise near it. The **adaptive gap** (Eq. 17) is how much of a
# defense's recovery disappears once the attacker knows about it.
#
# *What to look at:* a defense that recovers a lot against naive attacks but little against adaptive
# ones gives a false sense of security (a large gap). The per-task views pick the tasks with the
# highest and the lowest mean recovery (the paper shows Plate Slide Back and Cartpole Balance). The
# `quick` profile uses walker-stand (the DMC task every victim clears at 100 frames), three seeds, JPEG and noise (not the median filter), one
# objective besides random and one budget; the
# paper averages over eight representative MetaWorld and DMC tasks (it does not list them; the
# `paper` profile uses its four temporal-mode DMC tasks and four MetaWorld tasks, Plate Slide Back
# included).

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
objectives = ["policy_divergence", "random"]
optimizers = ["fgsm"]  # fgsm is single-step, pgd and mifgsm iterative
convergence = 2  # iterative attack curves rerun with twice the iterations (audit check 7)
eps = [0.0, 0.08]
defenses = ["jpeg", "noise"]  # jpeg, median, noise: JPEG quality 75, median 3x3, Gaussian sigma 0.05
adaptive = [False, True]  # False: naive attacker; True: BPDA or EOT through the defense

# %%
from arb4wm import notebook as nb
P = nb.parameters(globals(), "04_defenses")
OUT = nb.output_dir(P, "04_defenses")  # staged here until the last cell publishes them all
P

# %%
import matplotlib.pyplot as plt
from IPython.display import Markdown, display
from arb4wm import analysis, metrics, plots

# %%
exp = nb.notebook_experiment("04_defenses", P)
df = nb.compute(exp, P)
print(f"{len(exp.cells())} cells, {len(df)} episodes")

# %% [markdown]
# ## Pooled recovery per defense, naive and adaptive (Fig. 4)
#
# Each bar is the defended cells' summed gains over their summed drops (Eq. 16 pooled: the share of
# the attacks' total damage the defense gives back), so a cell whose undefended drop is barely above
# the floor cannot swamp the bar; `defense_recovery_cells` keeps every cell's own Eq. 16 value.

# %%
rec = analysis.recovery_cells(df)
written = nb.save_table(rec, OUT, "defense_recovery_cells")
summary = analysis.recovery_summary(rec)
written += nb.save_table(summary, OUT, "defense_recovery")
fig = plots.recovery_bars(summary)
written += nb.save_figure(fig, OUT, "defense_recovery")
plt.show()
display(Markdown(nb.markdown_table(summary, ".3f")))
written += nb.like_for_like(df, [rec], analysis.recovery_summary, OUT, "defense_recovery_common_tasks")
print(f"{rec.recovery.isna().sum()} of {len(rec)} cells have undefined recovery "
      f"(the undefended attack removed less than {metrics.RECOVERY_MIN_DROP} of the score, or raised it)")

# %% [markdown]
# ## Adaptive gap (Eq. 17)

# %%
gaps = analysis.adaptive_gaps(rec)
written += nb.save_table(gaps, OUT, "adaptive_gap")
display(Markdown(nb.markdown_table(gaps, ".3f")))

# %% [markdown]
# ## Per-task views: highest and lowest pooled recovery (Figs. 5–6)

# %%
per_task = analysis.recovery_per_task(rec)  # pooled, as the bars
extremes = list(dict.fromkeys([per_task.index[-1], per_task.index[0]]))
for task in extremes:
    s = analysis.recovery_summary(rec[rec.task == task])
    fig = plots.recovery_bars(s)
    fig.suptitle(f"{task}: pooled recovery {per_task[task]:.3f}", fontsize=10, y=1.02)
    written += nb.save_figure(fig, OUT, "defense_recovery_" + task.replace("/", "-"))
    plt.show()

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
written += nb.audit(df, OUT, P, "attack_audit_defenses", exp=exp)

# %%
nb.provenance(OUT, "04_defenses", P, written, extra=dict(cells=[c.key for c in exp.cells()]))
print("wrote", ", ".join(sorted(written)), "to", nb.shown(nb.final_dir(OUT)))

# %%
# the paper's findings that this notebook's results test (arb4wm.findings: one-sided tests over
# seeds, Holm-adjusted over these rows; "not measured" names the cells a finding needs)
from arb4wm import findings
findings.show(df, notebook="04");
