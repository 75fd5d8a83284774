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
# # 01 — Clean performance (Table 1) and the zoo's training curves
#
# What a victim scores with no attack: the reference every robustness number is normalised by.
# **Table 1** gives the clean normalised score (Eq. 12: mean over a benchmark's tasks) per victim,
# with a 95% interval over evaluation seeds (Student t, or Clopper-Pearson for MetaWorld success;
# the table names its method and n). Below it, per task, the same scores next to
# two baseline policies (uniformly random and do-nothing), and the training curves stored in the
# checkpoints.
#
# *What to look at:* a victim is only worth attacking if it clearly beats both baselines — an
# attack on an agent that never learned the task measures nothing. The `quick` profile uses the
# CPU-trained `tiny` zoo on every task it ships, and its clean runs are the attack grids' own (three
# seeds, 100-frame episodes: the baseline the attacks are normalised by); the zoo's full-length
# scores over seeds 20–39 are in `arb4wm zoo`. The paper's Table 1 covers 10 DMC + 10 MetaWorld
# tasks with 12M-parameter victims (the `paper` profile).

# %% tags=["parameters"]
profile = "quick"  # smoke, quick or paper; names the output folder figures/<profile>/
victims = "zoo"  # zoo: every agent the zoo holds; or a list of agent names
tasks = ["dmc/walker-stand", "metaworld/button-press", "metaworld/reach"]  # quick: the tasks every victim clears at 100 frames (analysis.eligible_tasks(100)); or "zoo", "zoo:dmc", a list
pairs = "available"  # available: skip victim-task pairs without a checkpoint; all: none missing
seeds = [200, 201, 202]  # evaluation episode seeds, from the quick block (arb4wm.seeds: 200-299)
episode_frames = 100  # None: the task's full length, 1000 frames on DMC (quick: the attack grids' clean runs)
checkpoints = "zoo"  # zoo: the shipped victims; or a path template with {agent} and {task_slug}
store = None  # results folder; None: $ARB4WM_RESULTS, else results/ in the repository
figures = None  # output folder; None: figures/<profile>/
executor = "local"  # local or ray
workers = 2  # local worker processes; 0 runs the cells in this kernel
confidence = 0.95  # level of every confidence interval
n_resamples = 2000  # resamples of the win shares and the setting share (no interval is a bootstrap)
seed = 0  # seed of every random draw in attacks and resampling

# %%
from arb4wm import notebook as nb
P = nb.parameters(globals(), "01_clean_performance")
OUT = nb.output_dir(P, "01_clean_performance")  # staged here until the last cell publishes them all
P

# %%
import matplotlib.pyplot as plt
from IPython.display import Markdown, display
from arb4wm import analysis, plots

exp = nb.notebook_experiment("01_clean_performance", P)
df = nb.compute(exp, P)  # computes only the cells the results store does not hold yet
print(f"{len(df)} clean episodes: {len(exp.victim_tasks())} victim-task pairs x {len(P.seeds)} seeds")

# %% [markdown]
# ## Table 1 — clean normalised score per victim and benchmark

# %%
table1 = analysis.table1(df, confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
written = nb.save_table(table1, OUT, "table1_clean")
display(Markdown(nb.markdown_table(table1, ".3f")))
if coverage := analysis.task_coverage(df):  # a ragged zoo: say which victim has which task
    display(Markdown(coverage))

# %% [markdown]
# ## Per task, against the baselines
#
# Bars: mean clean score with its 95% CI over the evaluation seeds. Black ticks: the uniform-random
# (dotted) and do-nothing (dashed) policies on the same seeds and episode length as the bars: the
# zoo's record where it measured them so (seeds 20–39 at full length, `arb4wm zoo`), else measured
# here (a few seconds: blind policies, cheaply rendered). A short episode's score is not comparable
# with a full-length baseline: doing nothing keeps cartpole's pole up for a while.

# %%
clean = analysis.clean_scores(df, confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
base = analysis.zoo_baselines(P.tasks) if P.checkpoints == "zoo" else {}  # full length: the curves' bars
here = analysis.baselines_at(P.tasks, P.seeds, P.episode_frames) if P.checkpoints == "zoo" else {}
for t, b in here.items():
    clean.loc[clean.task == t, "random policy"] = b["random"]
    clean.loc[clean.task == t, "do-nothing policy"] = b["zero"]
    clean.loc[clean.task == t, "baselines from"] = b["measured"]
written += nb.save_table(clean, OUT, "clean_per_task")
fig = plots.clean_bars(clean, here)
written += nb.save_figure(fig, OUT, "clean_per_task")
plt.show()
display(Markdown(nb.markdown_table(clean, ".3f")))

# %% [markdown]
# ## Training curves
#
# The score on the trainer's periodic evaluation seeds (4 episodes: seeds 50–53, 20–23 for the first
# zoo) logged during training, against environment steps (2 frames each), read from each checkpoint;
# grey: the published mean ± std at the same frames of DreamerV3 on DMC and of DreamerV2 on MetaWorld
# (success rate, from Seo et al.'s Masked World Models repository), both from 64×64 pixels at action
# repeat 2 (`arb4wm/data/`, whose README names the sources).

# %%
curves = analysis.training_curves(exp)
written += nb.save_table(curves, OUT, "training_curves")
reference = analysis.published_reference(P.tasks)  # DreamerV3 (DMC) and DreamerV2 (MetaWorld)
fig = plots.training_curves(curves, base, reference)
written += nb.save_figure(fig, OUT, "training_curves")
plt.show()

# %% [markdown]
# ## How each victim was chosen
#
# The tables report seeds 20–39. A victim whose weights were chosen on some of those seeds scores
# itself partly on its own selection, so for each zoo victim: the seeds that chose it, the score it
# is reported with, the score over the reported seeds that took no part in choosing it, and the
# published Dreamer's score at the same training frames (DreamerV3 on DMC, DreamerV2 on MetaWorld).
# Since the trainer's periodic evaluation moved to seeds 50+ (validation 40–49), new victims are never chosen on 20–39; the first
# zoo's victims were chosen on 20–23 and are flagged here.

# %%
if P.checkpoints == "zoo":
    selection = analysis.zoo_selection(P.victims, P.tasks)
    written += nb.save_table(selection, OUT, "zoo_selection")
    display(Markdown(nb.markdown_table(selection, ".3f")))
    flagged = selection[selection["chosen on reported seeds"] != "no"]
    if len(flagged):
        display(Markdown(f"**Warning:** {len(flagged)} of {len(selection)} victims were chosen on "
                         "seeds they are reported on; compare their `unselected seeds` score with "
                         "the reported one before reading Table 1."))

# %%
nb.provenance(OUT, "01_clean_performance", P, written,
              extra=dict(cells=[c.key for c in exp.cells()]))
print("wrote", ", ".join(sorted(written)), "to", nb.shown(nb.final_dir(OUT)))
