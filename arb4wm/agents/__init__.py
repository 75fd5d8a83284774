"""The four Dreamer-family victims, their presets and the unified attack interface."""
from __future__ import annotations

import torch

from .agent import State, StepOutput, Victim
from .presets import PRESETS, Preset, get_preset
from .representation import VARIANTS

AGENTS = tuple(VARIANTS)


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """``auto`` picks CUDA when present, else the CPU; CUDA asked for where torch has none is an
    error saying so (not an assertion from deep inside torch)."""
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device not in ("cpu", "cuda") and not device.startswith("cuda:"):
        raise ValueError(f"unknown device {device!r}; valid: auto, cpu, cuda, cuda:N")
    if device != "cpu" and not torch.cuda.is_available():
        why = ("this torch has no CUDA (a CPU-only build)" if not torch.backends.cuda.is_built()
               else "this torch sees no CUDA device")
        raise ValueError(f"device {device!r}: {why}, torch {torch.__version__}; use device cpu, "
                         f"or auto (CUDA where there is one)")
    return torch.device(device)


def make_agent(agent_name: str, preset: str | Preset, task_id: str,
               device: str | torch.device = "auto", seed: int = 0) -> Victim:
    """An untrained victim for ``task_id`` (its action dimension comes from the task)."""
    from ..envs import task_spec

    if agent_name not in VARIANTS:
        raise ValueError(f"unknown agent {agent_name!r}; valid agents: {', '.join(VARIANTS)}")
    p = get_preset(preset) if isinstance(preset, str) else preset
    action_dim = action_dim_of(task_spec(task_id).id)
    torch.manual_seed(seed)
    agent = Victim(agent_name, p, action_dim).to(resolve_device(device))
    agent.task_id = task_id
    agent.preset_name = preset if isinstance(preset, str) else "custom"
    return agent


_ACTION_DIMS: dict[str, int] = {}


def action_dim_of(task_id: str) -> int:
    """The action dimension of a task (built once and cached)."""
    if task_id not in _ACTION_DIMS:
        from ..envs import make_env

        env = make_env(task_id, 0, episode_frames=2)
        _ACTION_DIMS[task_id] = env.action_dim
        env.close()
    return _ACTION_DIMS[task_id]


# agents other than ours, by name: builder(config) -> an untrained module (arb4wm.protocol)
PLUGINS: dict = {}
PLUGIN_ENV = "ARB4WM_PLUGINS"  # comma-separated modules that register agents when imported
_LOADED: set = set()


def register_agent(name: str, build) -> None:
    """Make checkpoints whose config says ``agent=name`` loadable: ``build(config)`` returns
    the untrained agent (an ``nn.Module`` following :mod:`arb4wm.protocol`), into which the
    checkpoint's weights are loaded. Register in a module named by ``$ARB4WM_PLUGINS`` so that
    notebook kernels and grid worker processes load it too."""
    if name in VARIANTS:
        raise ValueError(f"agent name {name!r} is one of ours; pick another")
    if not callable(build):
        raise ValueError(f"register_agent({name!r}, ...): build must be callable")
    PLUGINS[name] = build


def load_plugins() -> None:
    """Import the modules ``$ARB4WM_PLUGINS`` names (once each): the user's explicit choice of
    code to run, never something a checkpoint file names."""
    import importlib
    import os

    for module in filter(None, (m.strip() for m in os.environ.get(PLUGIN_ENV, "").split(","))):
        if module not in _LOADED:
            try:
                importlib.import_module(module)
            except ImportError as err:
                raise ValueError(f"${PLUGIN_ENV} names {module!r}, which cannot be imported "
                                 f"({err}); is its folder on PYTHONPATH?") from None
            _LOADED.add(module)


def known_agents() -> tuple[str, ...]:
    """Our four agents and every registered one."""
    load_plugins()
    return (*VARIANTS, *PLUGINS)


def plugin_hint() -> str:
    """What an error naming an unknown agent adds: how an agent of one's own is made known
    ($ARB4WM_PLUGINS, and what it holds now) and which agents are registered."""
    import os

    load_plugins()
    modules = os.environ.get(PLUGIN_ENV, "").strip()
    now = f"it is {modules!r}" if modules else "it is not set"
    return (f"; an agent of your own is known once a module that ${PLUGIN_ENV} names (on "
            f"PYTHONPATH) registers it with arb4wm.agents.register_agent: {now}, and the "
            f"registered agents are {', '.join(PLUGINS) or 'none'}")


__all__ = ["AGENTS", "PRESETS", "Preset", "State", "StepOutput", "Victim", "get_preset",
           "known_agents", "make_agent", "plugin_hint", "register_agent", "resolve_device"]
