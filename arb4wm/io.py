"""Files: atomic writes, file digests, and checkpoints (save, load, and their errors).

The one place the package writes or reads a file of its own format, below everything that
trains, evaluates or exports. ``load_checkpoint`` reads with ``weights_only=True``: nothing a
file names is executed.
"""
from __future__ import annotations

import errno
import hashlib
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import torch

from .agents import PLUGINS, VARIANTS, Victim, known_agents, resolve_device
from .agents.presets import Preset

FORMAT = "arb4wm-checkpoint"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and the problem."""


class DiskFull(OSError):
    """A write that found no space left (``ENOSPC``, or a quota, ``EDQUOT``): raised by
    :func:`atomic_write` with a message naming the file, the free space and what to do; the
    file's previous copy (if any) is intact and no temporary file is left."""


_NO_SPACE = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}


def atomic_write(path: Path, write) -> None:
    """``write(tmp_path)`` then rename onto ``path``: a kill mid-write leaves the old file. A
    full disk raises :class:`DiskFull` (the temporary file removed, the old file kept)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        write(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        if err.errno not in _NO_SPACE or isinstance(err, DiskFull):
            raise
        try:
            free = f"{shutil.disk_usage(path.parent).free / 2**20:.1f} MiB free"
        except OSError:
            free = "free space unknown"
        raise DiskFull(err.errno, f"no space left to write {path} ({free} on its disk): nothing "
                       f"was half-written ({'its previous copy is intact' if path.exists() else 'the file was not created'}); "
                       f"free some space and run again: what is already stored is kept and "
                       f"skipped") from err
    finally:
        if tmp.exists():
            tmp.unlink()


class LockHeld(RuntimeError):
    """A folder another live process holds (:func:`hold`)."""


class hold:
    """An exclusive hold on a folder (``folder/.lock``, an OS ``flock``) for as long as the
    ``with`` block runs: a training run and the export of a zoo's manifest each take one, so
    two processes never write the same run or manifest at once. The kernel drops the hold when
    its process dies however it dies (a killed node included), so a hold is never left stale
    and needs no timeout. ``wait``: block until the holder is gone (a job Ray started again
    while the killed attempt's process is being torn down); otherwise raise :class:`LockHeld`
    naming the holder. Local and NFSv4 filesystems support ``flock``."""

    NAME = ".lock"

    def __init__(self, folder, wait: bool = False, what: str = "folder"):
        self.path = Path(folder) / self.NAME
        self.wait, self.what = wait, what
        self._f = None

    def __enter__(self):
        import fcntl
        import socket

        self.path.parent.mkdir(parents=True, exist_ok=True)
        f = open(self.path, "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | (0 if self.wait else fcntl.LOCK_NB))
        except BlockingIOError:
            f.seek(0)
            owner = f.read().strip() or "another process"
            f.close()
            raise LockHeld(f"{self.path.parent} ({self.what}) is held by {owner}; wait for it "
                           f"to finish or stop it") from None
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        f.flush()
        self._f = f
        return self

    def __exit__(self, *exc):
        import fcntl

        if self._f is not None:
            self._f.truncate(0)
            fcntl.flock(self._f, fcntl.LOCK_UN)
            self._f.close()
            self._f = None
        return False


@dataclass
class Checkpoint:
    agent: Victim
    config: dict
    curve: list = field(default_factory=list)
    optimizer: dict | None = None
    trainer: dict | None = None


CONFIG_KEYS = ("agent", "task", "action_dim")  # what loading any victim reads from its config
OUR_CONFIG_KEYS = ("preset", "preset_values")  # and one of our four agents besides


def config_lacks(config: dict) -> list[str]:
    """The keys of :data:`CONFIG_KEYS` (and, for our agents, :data:`OUR_CONFIG_KEYS`) that
    ``config`` lacks."""
    ours = config.get("agent") in VARIANTS
    return [k for k in CONFIG_KEYS + (OUR_CONFIG_KEYS if ours else ()) if k not in config]


def save_checkpoint(path, agent: Victim, config: dict, curve: list,
                    optimizer: torch.optim.Optimizer | None = None,
                    trainer: dict | None = None, half_precision: bool = False) -> None:
    """Write a checkpoint atomically. Without ``optimizer``/``trainer`` it is a compact victim;
    ``half_precision`` stores the parameters as float16 (loading upcasts them); buffers stay
    float32. A ``config`` without what loading the victim needs (:data:`CONFIG_KEYS`) is
    refused, naming the missing keys, and nothing is written."""
    if not isinstance(config, dict):
        raise CheckpointError(f"checkpoint {path}: config must be a dict, got "
                              f"{type(config).__name__}")
    lacking = config_lacks(config)
    if lacking:
        raise CheckpointError(
            f"checkpoint {path}: config lacks {', '.join(lacking)}; loading the victim needs "
            f"{', '.join(CONFIG_KEYS[:-1])} and {CONFIG_KEYS[-1]} (ours also "
            f"{' and '.join(OUR_CONFIG_KEYS)}), e.g. dict(agent='pixel-ac', "
            f"task='dmc/cartpole-balance', action_dim=1); nothing was written")
    dtype = torch.float16 if half_precision else None
    params = {name for name, _ in agent.named_parameters()}  # buffers (the two-hot bins reach
    # symexp(20) ~ 5e8, beyond float16) always stay in full precision
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": config,
        "curve": curve,
        "model": {k: v.detach().cpu().to(dtype) if dtype is not None and k in params
                  and v.is_floating_point() else v.detach().cpu()
                  for k, v in agent.state_dict().items()},
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "trainer": trainer,
    }
    atomic_write(Path(path), lambda tmp: torch.save(payload, tmp))


def load_checkpoint(path, device: str | torch.device = "auto") -> Checkpoint:
    """Read a checkpoint safely (``weights_only=True``); corrupt or foreign files are errors."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated zip, pickle errors, ...
        raise CheckpointError(f"checkpoint {path} is corrupt or truncated: {err}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an arb4wm checkpoint")
    lacking = [k for k in ("config", "model") if not isinstance(payload.get(k), dict)]
    cfg = payload.get("config") or {}
    ours = cfg.get("agent") in VARIANTS
    if "config" not in lacking:
        lacking += [f"config.{k}" for k in config_lacks(cfg)]
    if lacking:
        raise CheckpointError(f"checkpoint {path} lacks {', '.join(lacking)}: it was not written "
                              f"by arb4wm train or arb4wm import, or has been edited")
    if not ours and cfg["agent"] not in known_agents():
        raise CheckpointError(f"checkpoint {path} holds agent {cfg['agent']!r}, which is neither "
                              f"ours ({', '.join(VARIANTS)}) nor registered "
                              f"(arb4wm.agents.register_agent, in a module $ARB4WM_PLUGINS "
                              f"names)")
    if ours:
        preset = Preset.from_dict(cfg["preset_values"])
        agent = Victim(cfg["agent"], preset, int(cfg["action_dim"]))
    else:
        agent = PLUGINS[cfg["agent"]](cfg)
    try:
        agent.load_state_dict(payload["model"])
    except RuntimeError as err:
        want = agent.state_dict()
        diff = [f"{k} {tuple(v.shape)} in the file, {tuple(want[k].shape)} for the config"
                for k, v in payload["model"].items() if k in want and v.shape != want[k].shape]
        what = ("; ".join(diff[:3]) + (f" (+{len(diff) - 3} more)" if len(diff) > 3 else "")
                if diff else str(err))
        raise CheckpointError(
            f"checkpoint {path} does not match its config (agent={cfg['agent']}, "
            f"action_dim={cfg['action_dim']}, preset={cfg.get('preset')}): {what}") from None
    agent = agent.to(resolve_device(device)).eval()
    agent.task_id, agent.preset_name = cfg["task"], cfg.get("preset", "plugin")
    agent.render = cfg.get("render", "default")  # checkpoints older than render looks: default
    agent.config = cfg
    return Checkpoint(agent, cfg, payload.get("curve") or [], payload.get("optimizer"),
                      payload.get("trainer"))


def check_compatible(path, saved: dict, wanted: dict) -> None:
    for key in ("agent", "preset", "task", "action_dim", "render"):
        if key == "render" and key not in wanted:
            continue
        if saved.get(key, "default" if key == "render" else None) != wanted.get(key):
            raise CheckpointError(
                f"checkpoint {path} was trained with {key}={saved.get(key)!r}, "
                f"this run asks for {key}={wanted.get(key)!r}"
            )


def load_victim(path, device: str | torch.device = "auto") -> Victim:
    """A victim from a checkpoint file written by the trainer or an importer."""
    return load_checkpoint(path, device=device).agent


_DIGESTS: dict = {}


def file_digest(path, length: int = 16) -> str:
    """sha256 of a file (the first ``length`` hex digits; 64 = all), cached by path, inode,
    size and modification and change times (the change time cannot be set back: a file copied
    over another with its old modification time kept, ``cp -p``, is hashed again). The one
    file hash of the package (grid keys, the zoo's manifest)."""
    path = Path(path)
    st = path.stat()
    key = (str(path.resolve()), st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
    if key not in _DIGESTS:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
        _DIGESTS[key] = h.hexdigest()
    return _DIGESTS[key][:length]
