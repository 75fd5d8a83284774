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
# # 05 — Transfer between victims (Fig. 7)
#
# A **source** victim crafts the perturbation (MI-FGSM, on its own belief of the clean frames) and a
# different **target** victim acts on the perturbed frames: a black-box threat in which the attacker
# owns a similar model. **Transfer drop** = 1 − nAUC of the target under the transferred attack (paper §6.4; larger = more
# damage). nAUC contains the clean level, so a harmless attack still shows 1 − clean score: compare
# a cell with its column's bracketed white-box drop and with the target's clean score, not with 0.
#
# *What to look at:* off-diagonal cells against the bracketed white-box drop of the same target on
# the diagonal — how much of the white-box damage survives the change of model; then which
# objectives transfer best and which targets are most exposed. The paper runs reacher-easy with 20
# seeds, five objectives and ε up to 0.16; the `quick` profile runs walker-stand (at 100 frames no
# victim set clears reacher-easy's blind baselines), with one objective, three seeds, 100-frame
# episodes and ε ∈ {0, 0.08}: a pipeline demonstration.

# %% tags=["parameters"]
profile = "quick"  # smoke, quick or paper; names the output folder figures/<profile>/
victims = ["r2dreamer", "dreamer", "dreamerpro", "infonce"]
tasks = ["dmc/walker-stand"]  # the paper's transfer task is reacher-easy; quick: walker-stand, the DMC task every victim clears at 100 frames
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
objectives = ["policy_divergence"]
optimizers = ["mifgsm"]  # momentum iterative FGSM, the paper's transfer optimizer
eps = [0.0, 0.08]
convergence = 2  # iterative attack curves rerun with twice the iterations (audit check 7)

# %%
from arb4wm import notebook as nb
P = nb.parameters(globals(), "05_transfer")
OUT = nb.output_dir(P, "05_transfer")  # staged here until the last cell publishes them all
P

# %%
import matplotlib.pyplot as plt
from IPython.display import Markdown, display
from arb4wm import analysis, plots

# %%
exp = nb.notebook_experiment("05_transfer", P)
df = nb.compute(exp, P)
print(f"{len(exp.cells())} cells, {len(df)} episodes")

# %% [markdown]
# ## Source → target transfer drop

# %%
cells = analysis.nauc_cells(df, extra=("source",), confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
written = nb.save_table(cells, OUT, "transfer_nauc_cells")
matrix, white = analysis.transfer_matrix(cells)
written += nb.save_table(matrix.reset_index(), OUT, "transfer_matrix")
written += nb.save_table(white, OUT, "transfer_white_box")
fig = plots.transfer_heatmap(matrix, white)
written += nb.save_figure(fig, OUT, "transfer_matrix")
plt.show()

# %% [markdown]
# ## The same, clean-relative: 1 − nAUC / R(0)
#
# The paper's drop above includes each target's clean deficit (a target with clean score 0.3 shows
# at least 0.7 under an attack that does nothing). Dividing the area by the target's own clean
# score leaves only what the attack removed: 0 = no effect.

# %%
matrix_rel, white_rel = analysis.transfer_matrix(cells, relative=True)
written += nb.save_table(matrix_rel.reset_index(), OUT, "transfer_matrix_clean_relative")
written += nb.save_table(white_rel, OUT, "transfer_white_box_clean_relative")
fig = plots.transfer_heatmap(matrix_rel, white_rel)
fig.suptitle("clean-relative transfer drop (1 - nAUC / R(0))", fontsize=10, y=1.02)
written += nb.save_figure(fig, OUT, "transfer_matrix_clean_relative")
plt.show()

# %% [markdown]
# ## Which objectives transfer, and to whom

# %%
by_obj = analysis.transfer_by(cells, "objective")
by_target = analysis.transfer_by(cells, "victim")
by_obj["transfer drop (clean-rel.)"] = analysis.transfer_by(cells, "objective", relative=True)["transfer drop"]
written += nb.save_table(by_obj, OUT, "transfer_by_objective")
written += nb.save_table(by_target, OUT, "transfer_by_target")
display(Markdown(nb.markdown_table(by_obj, ".3f")))
display(Markdown(nb.markdown_table(by_target, ".3f")))
fig = plots.table_heatmap(by_target.rename(columns={"objective": "victim"}), "transfer drop by objective (rows) and target", cmap="magma_r")
written += nb.save_figure(fig, OUT, "transfer_by_target")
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
written += nb.audit(df, OUT, P, "attack_audit_transfer", exp=exp)

# %%
nb.provenance(OUT, "05_transfer", P, written, extra=dict(cells=[c.key for c in exp.cells()]))
print("wrote", ", ".join(sorted(written)), "to", nb.shown(nb.final_dir(OUT)))

# %%
# the paper's findings that this notebook's results test (arb4wm.findings: one-sided tests over
# seeds, Holm-adjusted over these rows; "not measured" names the cells a finding needs)
from arb4wm import findings
findings.show(df, notebook="05");
