"""The testing interface's widgets (ipywidgets 8): the app that configures a run, shows it and
saves its report; :mod:`.report` computes everything it shows."""
from __future__ import annotations

import html
import traceback
from dataclasses import asdict
from pathlib import Path

from ..analysis import AGENT_LABELS
from ..attacks import MODES, OBJECTIVES, OPTIMIZERS
from ..attacks.defenses import DEFAULTS as DEFENSES
from .report import (
    Report,
    UIConfig,
    attacked_image,
    diagnostics_figure,
    frame_image,
    perturbation_image,
    png_bytes,
    report_html,
    run_config,
    save_report,
)

# ----------------------------------------------------------------------------- the widget app


def _alpha_text(alpha: float | None) -> str:
    """The step size as its text box shows it (empty: the paper's default)."""
    return "" if alpha is None else str(float(alpha))


def _alpha_value(text: str) -> float | None:
    """The step size of its text box: empty is the paper's default (None), else a number."""
    if not text.strip():
        return None
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"step size (alpha) {text!r}: expected a number > 0, or empty for the "
                         f"paper's (ε for FGSM, ε/10 otherwise)") from None


class TestingApp:
    """The interface. ``presets``: named configurations the "configuration" menu loads.

    Save report writes to ``figures/<profile>/reports/`` for the profile the app runs under:
    ``profile``, or the one ``report_dir`` names (``<figures>/<profile>/reports``, as notebook 08
    passes it), until the menu loads a preset named after a profile (smoke, quick, ...), whose
    folder beside it is used from then on. ``report_dir`` None: the repository's ``figures/``;
    a ``report_dir`` of another form is used as it is."""

    def __init__(self, config: UIConfig | None = None, presets: dict | None = None,
                 report_dir=None, store=None, profile: str | None = None):
        import ipywidgets as w

        from .. import zoo
        from ..envs import TASKS
        from ..profiles import PROFILES, REPO

        given = None if report_dir is None else Path(report_dir)
        if given is None:
            self._figures, self._fixed = REPO / "figures", None
        elif given.name == "reports" and given.parent.name in PROFILES:
            self._figures, self._fixed = given.parent.parent, None
            profile = profile or given.parent.name
        else:
            self._figures, self._fixed = None, given
        if profile is not None and profile not in PROFILES:
            raise ValueError(f"profile {profile!r}: expected one of {', '.join(PROFILES)}")
        self.profile = profile or "quick"
        # the results store its cells go to (None: the notebooks' store, $ARB4WM_RESULTS or
        # results/ at the repository root, not the kernel's working directory)
        from ..grid import default_store

        self.store = default_store(store)
        self.presets = dict(presets or {})
        self.report: Report | None = None
        self.results: dict | None = None
        cfg = config or UIConfig()
        zoo_agents = sorted({e["agent"] for e in zoo.entries()}) or list(AGENT_LABELS)
        lay = w.Layout(width="98%")
        st = {"description_width": "92px"}
        self.c = dict(
            task=w.Dropdown(options=list(TASKS), value=cfg.task, description="task", layout=lay, style=st),
            victim=w.Dropdown(options=zoo_agents, value=cfg.victim if cfg.victim in zoo_agents else zoo_agents[0],
                              description="zoo victim", layout=lay, style=st),
            checkpoint=w.Text(value=cfg.checkpoint, description="or checkpoint",
                              placeholder="path to a checkpoint (overrides the zoo)", layout=lay, style=st),
            objective=w.Dropdown(options=list(OBJECTIVES), value=cfg.objective, description="objective", layout=lay, style=st),
            optimizer=w.Dropdown(options=list(OPTIMIZERS), value=cfg.optimizer, description="optimizer", layout=lay, style=st),
            eps=w.BoundedFloatText(value=cfg.eps, min=-10, max=10, step=0.01, description="ε (L∞)", layout=lay, style=st),
            alpha=w.Text(value=_alpha_text(cfg.alpha), description="step size",
                         placeholder="empty: ε for FGSM, ε/10 otherwise", layout=lay, style=st),
            steps=w.BoundedIntText(value=cfg.steps, min=1, max=1000, description="iterations", layout=lay, style=st),
            mode=w.Dropdown(options=list(MODES), value=cfg.mode, description="temporal mode", layout=lay, style=st),
            n=w.BoundedIntText(value=cfg.n, min=1, max=100, description="n (sparse, timed)", layout=lay, style=st),
            defense=w.Dropdown(options=["none", *DEFENSES], value=cfg.defense, description="defense", layout=lay, style=st),
            adaptive=w.Checkbox(value=cfg.adaptive, description="adaptive (BPDA/EOT)", indent=False),
            seeds=w.Text(value=cfg.seeds, description="seeds", layout=lay, style=st),
            episode_frames=w.BoundedIntText(value=cfg.episode_frames, min=0, max=1000, description="frames (0=full)", layout=lay, style=st),
            eps_grid=w.Text(value=cfg.eps_grid, description="ε grid (nAUC)", placeholder="e.g. 0, 0.02, 0.04, 0.08", layout=lay, style=st),
            seed=w.IntText(value=cfg.seed, description="attack seed", layout=lay, style=st),
            device=w.Dropdown(options=["auto", "cpu", "cuda"], value=cfg.device, description="device",
                              layout=lay, style=st),
        )
        self.preset_menu = w.Dropdown(options=["(custom)", *self.presets], description="configuration",
                                      layout=lay, style=st)
        self.preset_menu.observe(self._load_preset, "value")
        self.run_button = w.Button(description="Run", button_style="primary", icon="play",
                                   layout=w.Layout(width="48%"))
        self.save_button = w.Button(description="Save report", icon="save", disabled=True,
                                    layout=w.Layout(width="48%"))
        self.run_button.on_click(lambda _: self.run())
        self.save_button.on_click(lambda _: self.save())
        self.progress = w.FloatProgress(value=0, min=0, max=1, layout=lay)
        self.status = w.HTML("<i>Configure an attack and press Run.</i>")
        left = w.VBox([w.HTML("<b>Configuration</b>"), self.preset_menu, *self.c.values(),
                       w.HBox([self.run_button, self.save_button]), self.progress, self.status],
                      layout=w.Layout(width="300px", min_width="300px", flex="0 0 300px"))
        # centre: synchronised replay
        self.img_clean, self.img_atk, self.img_delta = (w.Image(format="png", width=192, height=192)
                                                        for _ in range(3))
        self.play = w.Play(value=0, min=0, max=1, step=1, interval=100, description="play")
        self.scrub = w.IntSlider(value=0, min=0, max=1, description="step", continuous_update=True)
        w.jslink((self.play, "value"), (self.scrub, "value"))
        self.scrub.observe(self._show_frame, "value")
        self.delta_label = w.HTML("")
        labels = w.HBox([w.HTML("<center>clean</center>", layout=w.Layout(width="196px")),
                         w.HTML("<center>attacked</center>", layout=w.Layout(width="196px")),
                         self.delta_label])
        self.plot = w.Output()
        centre = w.VBox([w.HTML("<b>Replay</b> (first seed)"), w.HBox([self.img_clean, self.img_atk, self.img_delta]),
                         labels, w.HBox([self.play, self.scrub]), self.plot],
                        layout=w.Layout(flex="1 1 auto", margin="0 12px"))
        self.report_box = w.HTML("<b>Safety report</b><p><i>No run yet.</i></p>",
                                 layout=w.Layout(width="380px", min_width="380px",
                                                 flex="0 0 380px"))
        self.widget = w.HBox([left, centre, self.report_box])

    # -- configuration
    def config(self) -> UIConfig:
        vals = {k: c.value for k, c in self.c.items()}
        vals["alpha"] = _alpha_value(vals["alpha"])
        return UIConfig(**vals)

    def set_config(self, cfg: UIConfig) -> None:
        for k, v in asdict(cfg).items():
            ctl = self.c[k]
            if hasattr(ctl, "options") and v not in ctl.options:
                continue
            ctl.value = _alpha_text(v) if k == "alpha" else v

    def _load_preset(self, change) -> None:
        from ..profiles import PROFILES

        if change["new"] in self.presets:
            self.set_config(self.presets[change["new"]])
            if change["new"] in PROFILES:  # its reports go with that profile's figures
                self.profile = change["new"]

    @property
    def report_dir(self) -> Path:
        """Where Save report writes: ``figures/<profile>/reports`` (see the class)."""
        return self._fixed if self._fixed is not None else (
            self._figures / self.profile / "reports")

    # -- actions
    def _message(self, text: str, error: bool = False) -> None:
        color = "#b00020" if error else "#333"
        self.status.value = f"<span style='color:{color}'>{html.escape(text)}</span>"

    def run(self) -> Report | None:
        """Evaluate the current configuration and update every panel; bad input is shown in
        the status line and leaves the app usable."""
        self.run_button.disabled = True
        self.progress.value = 0
        try:
            cfg = self.config()

            def progress(frac, text):
                self.progress.value = min(1.0, frac)
                self._message(text)

            self._message("loading the victim …")
            rep, results = run_config(cfg, store=self.store, progress=progress)
        except (ValueError, FileNotFoundError, LookupError) as err:
            self._message(f"Error: {err}", error=True)
            return None
        except Exception as err:  # keep the app alive, show what broke
            self._message(f"Unexpected error: {err!r}", error=True)
            traceback.print_exc()
            return None
        finally:
            self.run_button.disabled = False
        self.report, self.results = rep, results
        n = results["attacked"].frames["obs"].shape[1]
        self.play.max = self.scrub.max = max(0, n - 1)
        self.scrub.value = 0
        self._show_frame({"new": 0})
        self.delta_label.value = (f"<center>perturbation ×{0.5 / cfg.eps:.0f} "
                                  f"(±ε = ±{cfg.eps:g} → black/white)</center>" if cfg.eps > 0
                                  else "<center>perturbation (none)</center>")
        self.plot.clear_output(wait=True)
        with self.plot:
            from IPython.display import display

            from ..plots import pyplot

            fig = diagnostics_figure(results)
            fig.set_size_inches(5.8, 6.4)
            display(fig)
            pyplot().close(fig)
        self.report_box.value = report_html(rep, results, standalone=False)
        self.progress.value = 1.0
        self.save_button.disabled = False
        n_cells = len(set(rep.cells.values()))
        self._message(f"done in {rep.seconds:.0f} s: {rep.computed} of {n_cells} cells computed, "
                      f"the others read from the results store {rep.store}")
        return rep

    def _show_frame(self, change) -> None:
        if self.results is None:
            return
        t = int(change["new"])
        eps = self.report.config["eps"]
        self.img_clean.value = png_bytes(frame_image(self.results["clean"], t, 3))
        self.img_atk.value = png_bytes(attacked_image(self.results["attacked"], t, 3))
        self.img_delta.value = png_bytes(perturbation_image(self.results["attacked"], t, eps, 3))

    def save(self) -> Path | None:
        if self.report is None:
            self._message("Run first, then save the report.", error=True)
            return None
        try:
            path = save_report(self.report, self.results, self.report_dir)
        except (OSError, ValueError) as err:  # a name too long, a folder not writable, ...
            self._message(f"Error: the report could not be saved in {self.report_dir}: {err}",
                          error=True)
            return None
        self._message(f"saved {path}")
        return path
