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
# # 06 — Policy saliency under attack (Fig. 8, Table 5)
#
# Where in the image does each victim's policy look, and do attacks move that evidence? On a
# shared rollout of reacher-easy (every victim sees the same frames, driven by the first victim's
# policy) we take the 20th frame, as the paper does (1-based: the 20th observation, after 19
# actions; frame 1 is the reset frame) and compute an **occlusion saliency** map: the change of the policy mean
# when an image patch is replaced by a grey square, clean and after a PGD attack (ε = 0.06,
# 10 steps) with each objective. The yellow dot is the target, projected from the simulator's own
# target position into the camera image.
#
# **Table 5** condenses the maps: *Target Ratio* (saliency mass inside the target disk; higher =
# target-centred), *Center Distance* (saliency centroid to target, pixels; lower = better) and
# normalised *Entropy* (1 = uniform; lower = concentrated). *What to look at:* an attack that
# leaves the frame visually unchanged but drags the evidence away from the target. One frame of one
# seed is an illustration, not a statistic — the `paper` profile is the same single-frame study.
# The `quick` profile runs on reacher-easy with the victims the shipped zoo holds there (a task
# without a target, such as cartpole-balance in `smoke`, leaves Target Ratio and Center Distance
# undefined, NaN, and reports only Entropy).

# %% tags=["parameters"]
profile = "quick"  # smoke, quick or paper; names the output folder figures/<profile>/
victims = ["r2dreamer", "dreamer", "dreamerpro", "infonce"]
task = "dmc/reacher-easy"  # the paper's saliency task
pairs = "available"  # available: only the victims with a checkpoint for the task; all: every one
checkpoints = "zoo"  # zoo: the shipped victims; or a path template with {agent} and {task_slug}
figures = None  # output folder; None: figures/<profile>/
seed = 200  # the shared rollout's episode seed (the quick block, arb4wm.seeds)
frame = 20  # the observation whose saliency is computed, 1-based (the paper's 20th frame); 1 is the reset frame
objectives = ["policy_divergence", "policy_entropy", "value_suppression", "latent_drift", "dynamics_consistency"]
eps = 0.06  # PGD budget, L-inf on the 0-1 pixel scale
steps = 10  # PGD iterations, step size eps / steps
patch = 8  # occluding square, pixels
stride = 4  # occlusion stride, pixels
fill = 0.5  # occluding value, grey
attack_seed = 0  # seed of the attack's random start

# %%
from arb4wm import notebook as nb
P = nb.parameters(globals(), "06_saliency")
OUT = nb.output_dir(P, "06_saliency")  # staged here until the last cell publishes them all
P

# %%
import matplotlib.pyplot as plt
from IPython.display import Markdown, display
from arb4wm import saliency, plots

victims = nb.victims(P, P.task)
study = saliency.saliency_study(victims, P.task, seed=P.seed, frame=P.frame, objectives=list(P.objectives),
                                eps=P.eps, steps=P.steps, patch=P.patch, stride=P.stride, fill=P.fill,
                                attack_seed=P.attack_seed)
target = study["rollout"]["target"]
print("target:", "none on this task (Target Ratio and Center Distance are undefined)" if target is None
      else "row %.1f, col %.1f, radius %.1f px" % target)
print("every map sums to 1:", all(abs(m.sum() - 1) < 1e-9 for m in study["maps"].values()))

# %%
fig = plots.saliency_grid(study, list(victims), ["clean"] + list(P.objectives))
written = nb.save_figure(fig, OUT, "saliency_frame%d" % P.frame)
plt.show()

# %% [markdown]
# ## Table 5 — saliency metrics

# %%
written += nb.save_table(study["metrics"], OUT, "saliency_metrics")
table5 = saliency.table5(study["metrics"])
written += nb.save_table(table5, OUT, "table5_saliency")
display(Markdown(nb.markdown_table(table5, ".3f")))

# %%
nb.provenance(OUT, "06_saliency", P, written, extra=dict(target=study["rollout"]["target"]))
print("wrote", ", ".join(sorted(written)), "to", nb.shown(nb.final_dir(OUT)))

# %%
# the paper's findings that this notebook's results test (arb4wm.findings: one-sided tests over
# seeds, Holm-adjusted over these rows; "not measured" names the cells a finding needs)
from arb4wm import findings
findings.show(None, notebook="06");
