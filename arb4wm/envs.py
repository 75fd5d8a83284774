"""The paper's 20 pixel-control tasks, a 64x64 pixel wrapper, and a lockstep environment pool.

Protocol (``docs/design/agents.md`` §6 and the paper's §5.1):

- observations: RGB 64x64, uint8, channels first ``(3, 64, 64)``;
- action repeat 2: one agent step = two simulator frames, rewards summed, one render per step;
- DMC: ``suite.load(domain, task, task_kwargs={"random": seed})``, camera 0, 1000 frames
  (500 agent steps), actions in [-1, 1] mapped onto the action spec;
- MetaWorld v3: camera ``corner2`` moved to (0.75, 0.075, 0.7), image flipped vertically, object
  and goal positions re-drawn (from the episode seed) at every reset, 500 frames (250 agent
  steps), success does not end the episode, an episode succeeds if ``info["success"]`` was true
  at any step;
- normalised score = R / C_B. For DMC R is the return and C_B its maximum achievable value,
  1000 for a full episode (reward <= 1 per frame), ``episode_frames`` for a shortened one. For
  MetaWorld R is the success indicator and C_B = 1 (the paper's MetaWorld column is the success
  rate); the raw MetaWorld reward sum is still reported as ``return``.
"""
from __future__ import annotations

from . import _runtime  # noqa: F401  (rendering variables before MuJoCo loads)

import atexit
import json
import os
import socket
import subprocess
import sys
import traceback
import weakref
from multiprocessing.connection import Connection
from dataclasses import dataclass
from typing import Sequence

import numpy as np

IMAGE_SIZE = 64
ACTION_REPEAT = 2
ACTION_TOLERANCE = 1e-6


@dataclass(frozen=True)
class TaskSpec:
    """One benchmark task. ``id`` is stable; ``name`` is the paper's spelling."""

    id: str
    suite: str  # "dmc" | "metaworld"
    name: str  # the paper's name
    env_name: str  # dm_control "domain/task" or MetaWorld "name-v3"
    max_frames: int  # full-episode length in simulator frames
    camera: str | int


def _dmc(domain: str, task: str, name: str) -> TaskSpec:
    return TaskSpec(
        id=f"dmc/{domain.replace('_', '-')}-{task.replace('_', '-')}",
        suite="dmc",
        name=name,
        env_name=f"{domain}/{task}",
        max_frames=1000,
        camera=0,
    )


def _mw(name: str) -> TaskSpec:
    return TaskSpec(
        id=f"metaworld/{name}",
        suite="metaworld",
        name=name,
        env_name=f"{name}-v3",
        max_frames=500,
        camera="corner2",
    )


# The paper's order: MetaWorld (§5.1, 10 tasks), then DMC (10 tasks).
TASKS: dict[str, TaskSpec] = {
    t.id: t
    for t in [
        _mw("coffee-pull"),
        _mw("reach"),
        _mw("reach-wall"),
        _mw("window-close"),
        _mw("window-open"),
        _mw("button-press"),
        _mw("handle-press"),
        _mw("plate-slide-back"),
        _mw("plate-slide-back-side"),
        _mw("plate-slide-side"),
        _dmc("reacher", "easy", "reacher easy"),
        _dmc("reacher", "hard", "reacher hard"),
        _dmc("walker", "walk", "walker walk"),
        _dmc("walker", "run", "walker run"),
        _dmc("walker", "stand", "walker stand"),
        _dmc("ball_in_cup", "catch", "ball-in-cup catch"),
        _dmc("cartpole", "balance", "cartpole balance"),
        _dmc("cartpole", "swingup", "cartpole swingup"),
        _dmc("finger", "turn_easy", "finger turn easy"),
        _dmc("hopper", "stand", "hopper stand"),
    ]
}

METAWORLD_CAMERA_POS = (0.75, 0.075, 0.7)

# Named render looks. ``default`` is the task's own (faithful) rendering; the others are cheaper
# in software rasterisation and change a small share of pixels (shadow edges), so a victim must
# be evaluated with the look it was trained with (``Victim.render``; the zoo records one look per
# task, :data:`ZOO_RENDER`). ``shadowsize``: the shadow map's side in texels (DMC models ask
# for 2048, MetaWorld for 4096); ``shadows``/``reflections``: MuJoCo's render flags.
RENDER_LOOKS: dict[str, dict] = {
    "default": {},
    "shadow1024": {"shadowsize": 1024},
    "shadow512": {"shadowsize": 512},
    "shadow256": {"shadowsize": 256},
    "flat": {"shadows": False, "reflections": False},
}


def check_render(render: str) -> str:
    """``render`` if it names a look of :data:`RENDER_LOOKS`, else a ValueError naming them."""
    if not isinstance(render, str) or render not in RENDER_LOOKS:
        raise ValueError(f"unknown render look {render!r}; valid: {', '.join(RENDER_LOOKS)}")
    return render


# The render look (:data:`RENDER_LOOKS`) of every zoo victim of a task (``arb4wm.zoo.RENDER``),
# in training, evaluation, transfer and saliency alike. The tasks the first zoo was trained on
# keep the faithful default; new tasks may take a cheaper look, measured in docs/performance.md
# ("Render looks").
# Tasks not listed, and victims trained elsewhere (imported), get ``default``.
ZOO_RENDER: dict[str, str] = {
    # measured with `arb4wm bench envs --render default,shadow1024,shadow512,shadow256,flat`
    # (docs/guide.md, "Render looks"): shadow512 keeps the scene's look (0.04-2.4% of pixel channels
    # change, at shadow edges) for 1.2-2.1x cheaper frames; flat (no shadows or reflections) is
    # 4-6x cheaper but changes 27-59% of them, too far from the paper's frames.
    "dmc/walker-stand": "shadow512",
    "dmc/ball-in-cup-catch": "shadow512",
    "metaworld/reach": "shadow512",
    "metaworld/button-press": "shadow512",  # the second MetaWorld task (docs/zoo.md)
}


def zoo_render_look(task_id: str) -> str:
    """The zoo's render look for ``task_id`` (``default`` where none is recorded)."""
    return ZOO_RENDER.get(task_spec(task_id).id, "default")


def _apply_look(model, render: str) -> None:
    """Set a look's model-side options (before the first render creates the GL context)."""
    look = RENDER_LOOKS[render]
    if "shadowsize" in look:
        model.vis.quality.shadowsize = look["shadowsize"]


def _apply_flags(scn, render: str) -> None:
    """Set a look's scene flags (on every render: renderers may reset them)."""
    import mujoco

    look = RENDER_LOOKS[render]
    if "shadows" in look:
        scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(look["shadows"])
    if "reflections" in look:
        scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(look["reflections"])


# ---------------------------------------------------------------------------- frames

# What a MuJoCo render context holds of a model (``mjr_makeContext``): its textures, meshes,
# height fields, skins and flexes uploaded, a draw list per plane geom (its type, size and
# material's texture repeat), the materials' texture ids and repeats, buffers sized by ``vis``
# (offscreen size and samples, shadow map), fog and shadow clipping from ``vis`` and ``stat``.
# The key holds all of these and the task and look besides (walker and hopper agree on all but
# their floor planes).
_ASSET_PREFIXES = ("tex_", "mesh_", "hfield_", "skin_", "flex_", "mat_")
_ASSET_FIELDS = ("geom_type", "geom_size", "geom_matid", "geom_dataid")
_ASSET_COUNTS = ("ntex", "ntexdata", "nmesh", "nmeshvert", "nmeshface", "nhfield", "nhfielddata",
                 "nskin", "nflex", "nmat", "ngeom")


def _assets_key(model) -> str:
    """A digest of everything :class:`_RenderContext` takes from ``model`` (mujoco.MjModel)."""
    import hashlib

    h = hashlib.sha1()
    for name in _ASSET_COUNTS:
        h.update(f"{name}={getattr(model, name, None)};".encode())
    names = sorted(a for a in dir(model) if a.startswith(_ASSET_PREFIXES)) + list(_ASSET_FIELDS)
    for name in names:
        value = getattr(model, name, None)
        if isinstance(value, np.ndarray):
            h.update(name.encode())
            h.update(np.ascontiguousarray(value).tobytes())
    for part in ("global_", "quality", "headlight", "map", "scale", "rgba"):
        struct = getattr(model.vis, part)
        for name in sorted(a for a in dir(struct) if not a.startswith("_")):
            h.update(f"{part}.{name}={np.asarray(getattr(struct, name)).tolist()};".encode())
    h.update(np.asarray(model.stat.extent).tobytes())
    return h.hexdigest()


class _RenderContext:
    """A GL context and in it one MuJoCo render context, shared by every env of this thread
    that renders one task in one look with the same model assets (:func:`_assets_key`). An env
    with contexts of its own (what dm_control and gymnasium make) paid their creation and its
    first frame on its first reset, as much as 10-25 frames (docs/performance.md), once per env
    of every pool; the frames are the same either way (``tests/test_envs.py``). Each key has a
    GL context of its own, because ``mjr_makeContext`` leaves state in it (fog). Counted by
    users: the last :meth:`release` frees both contexts, on the thread that made them."""

    # (thread, task, look, assets key) -> _RenderContext. The thread object, not its ident:
    # CPython hands a finished thread's ident to the next thread, which must not find (and
    # try to make current) a GL context an earlier thread made and left open.
    _shared: dict = {}

    def __init__(self, model, key):
        import mujoco

        self.key = key
        self.gl = mujoco.GLContext(IMAGE_SIZE, IMAGE_SIZE)
        self.gl.make_current()
        self.con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        # the GL context is this render context's alone: the offscreen buffer stays bound
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.con)
        self.users = 0

    @classmethod
    def acquire(cls, model, task_id: str, look: str) -> "_RenderContext":
        import threading

        key = (threading.current_thread(), task_id, look, _assets_key(model))
        ctx = cls._shared.get(key)
        if ctx is None:
            ctx = cls._shared[key] = cls(model, key)
            # atexit runs the last registered first: ours must free the contexts before the
            # EGL display is terminated (mujoco.egl registers that at its first context,
            # dm_control at its import, which may come later)
            atexit.unregister(cls._free_all)
            atexit.register(cls._free_all)
        ctx.users += 1
        return ctx

    def release(self) -> None:
        import threading

        if threading.current_thread() is not self.key[0]:
            raise RuntimeError("an env's render context is released on another thread than "
                               "the one it rendered on: close an env where it was used")
        self.users -= 1
        if self.users <= 0 and self._shared.get(self.key) is self:
            del self._shared[self.key]
            self._free()

    def _free(self) -> None:
        try:
            self.gl.make_current()
            self.con.free()
        finally:
            self.gl.free()

    @classmethod
    def _free_all(cls) -> None:
        for ctx in list(cls._shared.values()):
            try:
                ctx._free()
            except Exception:  # noqa: BLE001 (interpreter teardown)
                ctx.gl._context = None  # its __del__ would try again, noisily
        cls._shared.clear()


def _max_geom(model) -> int:
    """A scene's geom capacity: dm_control's is at least 1000 (and more for large models)."""
    return max(1000, 4 * model.ngeom + 3 * model.nbody + model.nsite + model.njnt + model.nu)


class _Frames:
    """64x64 RGB frames of one env's (model, data) from one fixed camera, through the shared
    :class:`_RenderContext`: the calls dm_control's ``Camera.render`` and gymnasium's
    ``OffScreenViewer.render`` make (update the scene, render offscreen, read the pixels, flip),
    with the look's scene flags. ``option_flags``: visualisation flags set on the default
    ``MjvOption`` (dm_control hides rangefinders); ``max_geom``: the scene's geom capacity;
    ``upright``: the image top row first (as both libraries return it; MetaWorld's protocol flips
    that once more, which is OpenGL's bottom-up order as read)."""

    def __init__(self, task_id: str, model, data, camera_id: int, render: str,
                 option_flags=None, max_geom: int = 1000, upright: bool = True):
        import mujoco

        self.task_id, self.model, self.data, self.look = task_id, model, data, render
        self.scene = mujoco.MjvScene(model, max_geom)
        self.option = mujoco.MjvOption()
        for flag, value in (option_flags or {}).items():
            self.option.flags[flag] = value
        self.perturb = mujoco.MjvPerturb()
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.camera.fixedcamid = int(camera_id)
        self.rect = mujoco.MjrRect(0, 0, IMAGE_SIZE, IMAGE_SIZE)
        self.rgb = np.empty((IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
        self.upright = upright
        self.ctx = None
        self.closed = False

    def render(self) -> np.ndarray:
        import mujoco

        if self.closed:
            raise RuntimeError(f"{self.task_id}: render after close")
        if self.ctx is None:
            self.ctx = _RenderContext.acquire(self.model, self.task_id, self.look)
        mujoco.mjv_updateScene(self.model, self.data, self.option, self.perturb, self.camera,
                               mujoco.mjtCatBit.mjCAT_ALL, self.scene)
        _apply_flags(self.scene, self.look)
        self.ctx.gl.make_current()
        mujoco.mjr_render(self.rect, self.scene, self.ctx.con)
        mujoco.mjr_readPixels(self.rgb, None, self.rect, self.ctx.con)
        return (self.rgb[::-1] if self.upright else self.rgb).copy()

    def close(self) -> None:
        self.closed = True
        ctx, self.ctx = self.ctx, None
        if ctx is not None:
            ctx.release()


def tasks(suite: str | None = None) -> list[str]:
    """The 20 task ids in the paper's order (optionally only ``"dmc"`` or ``"metaworld"``)."""
    if suite is not None and suite not in ("dmc", "metaworld"):
        raise ValueError(f"unknown suite {suite!r}; valid: 'dmc', 'metaworld'")
    return [t.id for t in TASKS.values() if suite is None or t.suite == suite]


def task_spec(task_id: str) -> TaskSpec:
    """The :class:`TaskSpec` of ``task_id``; an unknown id lists the valid ones."""
    try:
        return TASKS[task_id]
    except KeyError:
        raise ValueError(
            f"unknown task id {task_id!r}; valid task ids: {', '.join(TASKS)}"
        ) from None


def resolve_frames(task_id: str, episode_frames: int | None) -> int:
    """Validate an episode length in simulator frames (``None`` = the task's full length)."""
    spec = task_spec(task_id)
    if episode_frames is None:
        return spec.max_frames
    frames = int(episode_frames)
    if frames != episode_frames or not (ACTION_REPEAT <= frames <= spec.max_frames) or (
        frames % ACTION_REPEAT
    ):
        raise ValueError(
            f"episode_frames={episode_frames!r} for {task_id}: expected an even integer in "
            f"[{ACTION_REPEAT}, {spec.max_frames}] (action repeat {ACTION_REPEAT})"
        )
    return frames


def score_scale(task_id: str, episode_frames: int | None = None) -> float:
    """C_B of the paper's Eq. 14: the maximum achievable R for this episode length."""
    spec = task_spec(task_id)
    return float(resolve_frames(task_id, episode_frames)) if spec.suite == "dmc" else 1.0


def normalised_score(task_id: str, ret, success, episode_frames: int | None = None):
    """R / C_B: DMC return over its maximum; MetaWorld success indicator (see module doc)."""
    if task_spec(task_id).suite == "metaworld":
        return np.asarray(success, dtype=np.float64)
    return np.asarray(ret, dtype=np.float64) / score_scale(task_id, episode_frames)


class DMCBackend:
    def __init__(self, spec: TaskSpec, seed: int, render: str):
        from dm_control import suite

        domain, task = spec.env_name.split("/")
        self._env = suite.load(domain, task, task_kwargs={"random": seed})
        self._render = render
        self._task_id = spec.id
        self._frames = None  # every frame renders through one scene and camera (_Frames)
        _apply_look(self._env.physics.model, render)
        aspec = self._env.action_spec()
        self.low = aspec.minimum.astype(np.float64)
        self.high = aspec.maximum.astype(np.float64)
        self.action_dim = int(aspec.shape[0])
        self._camera = spec.camera
        self.state = None

    def reset(self, seed: int) -> None:
        # Re-seeding the task's RandomState gives exactly the episode suite.load(random=seed) gives.
        self._env.task.random.seed(seed)
        self._env.reset()

    def step(self, action: np.ndarray) -> tuple[float, bool, bool]:
        ts = self._env.step(self.low + (action + 1.0) * 0.5 * (self.high - self.low))
        return float(ts.reward or 0.0), ts.last(), False

    def render(self) -> np.ndarray:
        """Through :class:`_Frames` (one scene and camera for the env's life, one render
        context for every env of the task in this process): ``physics.render`` builds a camera
        and scene per frame, and each physics its own contexts (the same pixels, tested;
        ``arb4wm bench envs``)."""
        if self._frames is None:
            import mujoco

            physics = self._env.physics
            model = physics.model.ptr
            cam = self._camera
            if isinstance(cam, str):
                cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam)
            self._frames = _Frames(self._task_id, model, physics.data.ptr, cam, self._render,
                                   {mujoco.mjtVisFlag.mjVIS_RANGEFINDER: False},
                                   _max_geom(model))
        return self._frames.render()

    def render_uncached(self) -> np.ndarray:
        """The frame through a new camera, as ``physics.render`` makes one for every call (with
        the look's flags), and the physics's own contexts (made on first use): the naive way
        :func:`arb4wm.bench.bench_envs` compares with."""
        from dm_control.mujoco.engine import Camera

        # dm_control makes its context current only where it believes another of its own is:
        # after ours rendered, it must be made current here
        self._env.physics.contexts.gl._platform_make_current()
        cam = Camera(self._env.physics, IMAGE_SIZE, IMAGE_SIZE, self._camera)
        if RENDER_LOOKS[self._render]:
            _apply_flags(cam._scene, self._render)
        return cam.render()

    def close(self) -> None:
        try:
            if self._frames is not None:
                self._frames.close()
        finally:
            self._env.close()


_OPEN_METAWORLD: weakref.WeakSet = weakref.WeakSet()
_EXIT_HOOK = []


def _close_metaworld() -> None:
    # Free EGL contexts before interpreter teardown, where gymnasium's __del__ would fail noisily.
    for backend in list(_OPEN_METAWORLD):
        backend.close()


def _register_exit_hook() -> None:
    # atexit runs last-registered first: registering after mujoco.egl (imported with the first
    # renderer) has registered its own hook makes ours run while the EGL display still exists.
    if not _EXIT_HOOK:
        atexit.register(_close_metaworld)
        _EXIT_HOOK.append(True)


class _MetaWorldBackend:
    def __init__(self, spec: TaskSpec, seed: int, render: str):
        import metaworld
        import mujoco

        env = metaworld.ALL_V3_ENVIRONMENTS[spec.env_name](
            render_mode="rgb_array", camera_name=spec.camera, width=IMAGE_SIZE, height=IMAGE_SIZE
        )
        # Goal-observable, and object/goal positions drawn from env.np_random at every reset.
        env._partially_observable = False
        env.__dict__.pop("sawyer_observation_space", None)  # cached with the goal hidden
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        env._set_task_called = True
        env.max_path_length = spec.max_frames
        cam = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_CAMERA, spec.camera)
        env.model.cam_pos[cam] = METAWORLD_CAMERA_POS
        _apply_look(env.model, render)
        self._env = env
        self._render = render
        self._task_id = spec.id
        self._frames = None
        self.low = env.action_space.low.astype(np.float64)
        self.high = env.action_space.high.astype(np.float64)
        self.action_dim = int(env.action_space.shape[0])
        self.state = None  # the simulator's own state vector (for scripted policies in tests)
        self._closed = False
        _OPEN_METAWORLD.add(self)

    def reset(self, seed: int) -> None:
        self._env.seed(seed)
        self.state, _ = self._env.reset()

    def step(self, action: np.ndarray) -> tuple[float, bool, bool]:
        self.state, reward, _, truncated, info = self._env.step(action.astype(np.float32))
        return float(reward), bool(truncated), bool(info["success"])

    def render(self) -> np.ndarray:
        """Through :class:`_Frames` (the calls of gymnasium's offscreen viewer, with one render
        context for every env of the task in this process instead of one GL context each)."""
        if self._closed:
            raise RuntimeError(f"{self._task_id}: render after close")
        if self._frames is None:
            env = self._env
            # the protocol's vertical flip of gymnasium's upright frame: OpenGL's row order
            self._frames = _Frames(self._task_id, env.model, env.data,
                                   env.mujoco_renderer.camera_id,
                                   self._render, None, env.mujoco_renderer.max_geom,
                                   upright=False)
        return self._frames.render()

    def render_uncached(self) -> np.ndarray:
        """The frame through gymnasium's own viewer (a GL context and render context of its own,
        made on first use): the naive way :func:`arb4wm.bench.bench_envs` compares with."""
        viewer = self._env.mujoco_renderer._get_viewer("rgb_array")
        viewer.make_context_current()  # gymnasium renders into whichever context is current
        if RENDER_LOOKS[self._render]:
            _apply_flags(viewer.scn, self._render)
        img = self._env.render()[::-1]
        _register_exit_hook()
        return img

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                if self._frames is not None:
                    self._frames.close()
            finally:
                self._env.close()


def check_seed(seed, where: str = "seed") -> int:
    """An episode seed as the simulators take it: an integer (numpy's included) in
    [0, 2**32 - 1]; anything else is an error naming ``where``, the value and the range."""
    from .seeds import SEED_MAX

    if (isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer))
            or not 0 <= seed <= SEED_MAX):
        raise ValueError(f"{where}: got {seed!r}, expected an integer in [0, {SEED_MAX}] "
                         f"(0 to 2**32 - 1, what the simulators take)")
    return int(seed)


class PixelEnv:
    """One task at 64x64 pixels with action repeat 2. Build with :func:`make_env`.

    ``reset()`` -> uint8 ``(3, 64, 64)``; ``step(action)`` -> ``(obs, reward, done, info)`` with
    ``info = {"success": bool (so far this episode), "step": int}``. The episode ends after
    ``episode_frames // 2`` agent steps. ``episode_return`` / ``episode_success`` / ``score()``
    summarise the current episode.
    """

    def __init__(
        self,
        task_id: str,
        seed: int,
        episode_frames: int | None = None,
        render: str = "default",
    ):
        self.spec = task_spec(task_id)
        self.task_id = task_id
        self.seed = check_seed(seed, f"{task_id}: seed")
        self.episode_frames = resolve_frames(task_id, episode_frames)
        self.max_steps = self.episode_frames // ACTION_REPEAT
        self.render = check_render(render)
        backend = DMCBackend if self.spec.suite == "dmc" else _MetaWorldBackend
        self._backend = backend(self.spec, self.seed, self.render)
        self.action_dim = self._backend.action_dim
        self._steps = None
        self.episode_return = 0.0
        self.episode_success = False

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        return (3, IMAGE_SIZE, IMAGE_SIZE)

    @property
    def done(self) -> bool:
        return self._steps is not None and self._steps >= self.max_steps

    @property
    def state(self):
        """The simulator's low-dimensional state (MetaWorld only; for scripted test policies)."""
        return self._backend.state

    def _obs(self) -> np.ndarray:
        img = self._backend.render()  # (64, 64, 3) uint8
        return np.ascontiguousarray(img.transpose(2, 0, 1))

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start the episode of ``seed`` (default: the env's own seed); returns the first frame."""
        if seed is not None:
            self.seed = check_seed(seed, f"{self.task_id}: reset seed")
        self._backend.reset(self.seed)
        self._steps = 0
        self.episode_return = 0.0
        self.episode_success = False
        return self._obs()

    def check_action(self, action) -> np.ndarray:
        """The action as float64 ``(A,)``; wrong shape, non-finite or outside [-1, 1] is an error."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.action_dim,):
            raise ValueError(
                f"{self.task_id}: action has shape {a.shape}, expected ({self.action_dim},)"
            )
        if not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1.0 + ACTION_TOLERANCE):
            raise ValueError(
                f"{self.task_id}: action {a.tolist()} outside [-1, 1] "
                f"(expected shape ({self.action_dim},) with entries in [-1, 1])"
            )
        return np.clip(a, -1.0, 1.0)

    def step(self, action) -> tuple[np.ndarray, float, bool, dict]:
        if self._steps is None:
            raise RuntimeError(f"{self.task_id}: call reset() before step()")
        if self.done:
            raise RuntimeError(f"{self.task_id} seed {self.seed}: episode over, call reset()")
        a = self.check_action(action)
        reward = 0.0
        for _ in range(ACTION_REPEAT):
            r, last, success = self._backend.step(a)
            reward += r
            self.episode_success |= success
            if last:
                break
        self._steps += 1
        self.episode_return += reward
        done = self.done or last
        if last:
            self._steps = self.max_steps
        return self._obs(), reward, done, {"success": self.episode_success, "step": self._steps}

    def score(self) -> float:
        """The current episode's normalised score R / C_B."""
        return float(
            normalised_score(
                self.task_id, self.episode_return, self.episode_success, self.episode_frames
            )
        )

    def close(self) -> None:
        self._backend.close()


def make_env(
    task_id: str, seed: int, episode_frames: int | None = None, render: str = "default"
) -> PixelEnv:
    """One pixel environment of the registry (public API).

    ``episode_frames``: episode length in simulator frames (default: the task's full length,
    1000 for DMC and 500 for MetaWorld); must be even. ``render``: a look of
    :data:`RENDER_LOOKS` (``default``: the task's own rendering; cheaper looks change a small
    share of pixels, so a victim must be evaluated with the look it was trained with).
    """
    return PixelEnv(task_id, seed, episode_frames, render)


# --------------------------------------------------------------------------------------------
# Lockstep pool


class EnvWorkerError(RuntimeError):
    """A pool worker failed or died; the message names its task and seeds."""


def _worker(conn, task_id, seeds, episode_frames, render):
    envs = []
    current = None
    try:
        for s in seeds:
            current = s
            envs.append(PixelEnv(task_id, s, episode_frames, render))
        current = None
        conn.send(("ok", envs[0].action_dim if envs else 0))
        while True:
            cmd, payload = conn.recv()
            if cmd == "reset":
                out = []
                for env, s in zip(envs, payload):
                    current = s
                    out.append(env.reset(s))
                conn.send(("ok", np.stack(out)))
            elif cmd == "step":
                actions, live = payload
                obs, rew, done, succ = [], [], [], []
                for env, a, alive in zip(envs, actions, live):
                    current = env.seed
                    if alive:
                        o, r, d, info = env.step(a)
                    else:
                        o, r, d, info = None, 0.0, True, {"success": env.episode_success}
                    obs.append(o)
                    rew.append(r)
                    done.append(d)
                    succ.append(info["success"])
                conn.send(("ok", (obs, rew, done, succ)))
            elif cmd == "close":
                break
        current = None
    except (EOFError, KeyboardInterrupt):
        pass
    except BaseException:
        conn.send(("error", (current, traceback.format_exc())))
    finally:
        for env in envs:
            env.close()
        conn.close()


class _Proc:
    """A worker subprocess with the few multiprocessing.Process methods the pool uses."""

    def __init__(self, popen: subprocess.Popen):
        self._p = popen
        self.pid = popen.pid

    def is_alive(self) -> bool:
        return self._p.poll() is None

    @property
    def exitcode(self):
        return self._p.poll()

    def join(self, timeout=None):
        try:
            self._p.wait(timeout)
        except subprocess.TimeoutExpired:
            pass

    def kill(self):
        self._p.kill()


def _start_worker(task_id, seeds, episode_frames, render):
    """A fresh interpreter running :func:`_worker` over a socket pair.

    A plain subprocess rather than multiprocessing's spawn: spawn re-imports the user's main
    module in every worker, which breaks scripts without an ``if __name__ == "__main__"`` guard
    and notebooks; fork would copy EGL contexts and torch thread pools.

    The worker is started with setsid (a process group of its own), so a signal sent to the
    caller's process group (Ctrl-C in a terminal, ``kill -INT -PGID``) reaches only the caller, which decides what to do
    (the trainer finishes the step, or the evaluation it is in, and saves); before this, such a
    signal killed every worker and the trainer crashed mid-evaluation instead of saving. A worker
    still ends with its caller: when the caller exits, however it dies, the socket closes and the
    worker's ``recv`` ends the loop.
    """
    parent, child = socket.socketpair()
    args = json.dumps([child.fileno(), task_id, seeds, episode_frames, render])
    code = "import sys, arb4wm.envs as e; e._worker_main(sys.argv[1])"
    popen = subprocess.Popen([sys.executable, "-c", code, args], pass_fds=[child.fileno()],
                             stdin=subprocess.DEVNULL, start_new_session=True)
    child.close()
    return _Proc(popen), Connection(parent.detach())


def _worker_main(args: str) -> None:
    fd, task_id, seeds, episode_frames, render = json.loads(args)
    _worker(Connection(fd), task_id, seeds, episode_frames, render)


class EnvPool:
    """E episodes of one task with E seeds, stepped together (the evaluator's lockstep loop).

    Stepping and rendering run in ``workers`` processes (default: one per core, at most E), each
    holding a contiguous block of the episodes; ``workers=0`` runs everything in this process.
    ``reset()`` returns uint8 ``(E, 3, 64, 64)``. ``step(actions)`` takes ``(E, A)`` and returns
    ``(obs, reward, done, success)``: an episode that has ended is masked, not restarted: its
    action row is ignored (it may be anything), its frame stays the last one, its reward is 0.
    ``alive``, ``returns``, ``successes``, ``lengths`` and ``scores()`` describe the episodes.
    Episode ``i`` is exactly the episode ``make_env(task_id, seeds[i])`` gives.
    """

    def __init__(
        self,
        task_id: str,
        seeds: Sequence[int],
        episode_frames: int | None = None,
        workers: int | None = None,
        render: str = "default",
        timeout: float = 120.0,
    ):
        self.task_id = task_id
        self.render = check_render(render)
        self.seeds = [int(s) for s in seeds]
        if not self.seeds:
            raise ValueError("EnvPool needs at least one seed")
        self.episode_frames = resolve_frames(task_id, episode_frames)
        self.max_steps = self.episode_frames // ACTION_REPEAT
        self.timeout = timeout
        n = len(self.seeds)
        if workers is None:
            workers = min(n, os.cpu_count() or 1)
        if workers < 0:
            raise ValueError(f"workers={workers}: expected >= 0")
        self.num_workers = min(workers, n)
        self._closed = False
        self._local: list[PixelEnv] = []
        self._procs, self._conns, self._blocks = [], [], []
        if self.num_workers == 0:
            self._local = [PixelEnv(task_id, s, episode_frames, render) for s in self.seeds]
            self.action_dim = self._local[0].action_dim
        else:
            bounds = np.linspace(0, n, self.num_workers + 1).astype(int)
            self._blocks = [list(range(lo, hi)) for lo, hi in zip(bounds[:-1], bounds[1:])]
            for block in self._blocks:
                proc, conn = _start_worker(task_id, [self.seeds[i] for i in block],
                                           episode_frames, render)
                self._procs.append(proc)
                self._conns.append(conn)
            dims = [self._recv(w) for w in range(self.num_workers)]
            self.action_dim = dims[0]
        self.alive = np.zeros(n, dtype=bool)
        self.returns = np.zeros(n)
        self.successes = np.zeros(n, dtype=bool)
        self.lengths = np.zeros(n, dtype=np.int64)
        self._last_obs = None

    # -- worker plumbing
    def _recv(self, w: int):
        conn, proc = self._conns[w], self._procs[w]
        seeds = [self.seeds[i] for i in self._blocks[w]]
        waited = 0.0
        while not self._poll(conn):
            waited += 1.0
            if not proc.is_alive():
                raise EnvWorkerError(
                    f"env pool worker for {self.task_id} (seeds {seeds}) died with exit code "
                    f"{proc.exitcode}"
                )
            if waited >= self.timeout:
                raise EnvWorkerError(
                    f"env pool worker for {self.task_id} (seeds {seeds}) sent nothing for "
                    f"{self.timeout:.0f} s"
                )
        try:
            status, payload = conn.recv()
        except (EOFError, OSError):
            raise EnvWorkerError(
                f"env pool worker for {self.task_id} (seeds {seeds}) closed its pipe "
                f"(exit code {proc.exitcode})"
            ) from None
        if status == "error":
            seed, tb = payload
            raise EnvWorkerError(
                f"env pool worker for {self.task_id} failed at seed {seed} "
                f"(worker seeds {seeds}):\n{tb}"
            )
        return payload

    @staticmethod
    def _poll(conn) -> bool:
        try:
            return conn.poll(1.0)
        except (EOFError, OSError):
            return True  # the pipe broke: recv() reports it

    def _send_all(self, cmd: str, per_worker_payloads) -> list:
        for w, payload in enumerate(per_worker_payloads):
            try:
                self._conns[w].send((cmd, payload))
            except (BrokenPipeError, OSError):
                self._recv(w)  # raises with the worker's task and seeds
        return [self._recv(w) for w in range(self.num_workers)]

    # -- public API
    def reset(self, seeds: Sequence[int] | None = None) -> np.ndarray:
        """Start one episode per seed (default: the pool's seeds); returns ``(E, 3, 64, 64)``."""
        self._check_open()
        if seeds is not None:
            seeds = [int(s) for s in seeds]
            if len(seeds) != len(self.seeds):
                raise ValueError(f"reset got {len(seeds)} seeds, the pool holds {len(self.seeds)}")
            self.seeds = seeds
        if self._local:
            obs = np.stack([env.reset(s) for env, s in zip(self._local, self.seeds)])
        else:
            parts = self._send_all(
                "reset", [[self.seeds[i] for i in block] for block in self._blocks]
            )
            obs = np.concatenate(parts)
        self.alive[:] = True
        self.returns[:] = 0.0
        self.successes[:] = False
        self.lengths[:] = 0
        self._last_obs = obs
        return obs.copy()

    def step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Step every live episode; returns ``(obs, reward, done, success)`` for all E."""
        self._check_open()
        if self._last_obs is None:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, dtype=np.float64)
        n = len(self.seeds)
        if actions.shape != (n, self.action_dim):
            raise ValueError(
                f"{self.task_id}: actions have shape {actions.shape}, expected "
                f"({n}, {self.action_dim}) for a pool of {n}"
            )
        live = self.alive.copy()
        bad = live & ~(np.isfinite(actions).all(1) & (np.abs(actions) <= 1 + ACTION_TOLERANCE).all(1))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"{self.task_id}: action {actions[i].tolist()} for seed {self.seeds[i]} outside "
                f"[-1, 1] (expected shape ({self.action_dim},) per episode, entries in [-1, 1])"
            )
        if self._local:
            results = []
            for env, a, alive in zip(self._local, actions, live):
                if alive:
                    o, r, d, info = env.step(a)
                    results.append((o, r, d, info["success"]))
                else:
                    results.append((None, 0.0, True, env.episode_success))
            obs_l, rew, done, succ = map(list, zip(*results))
        else:
            parts = self._send_all(
                "step", [(actions[block], live[block]) for block in self._blocks]
            )
            obs_l, rew, done, succ = [], [], [], []
            for p in parts:
                obs_l += p[0]
                rew += p[1]
                done += p[2]
                succ += p[3]
        obs = self._last_obs
        for i, o in enumerate(obs_l):
            if o is not None:
                obs[i] = o
        reward = np.where(live, np.asarray(rew, dtype=np.float64), 0.0)
        done = np.asarray(done, dtype=bool) | ~live
        self.returns += reward
        self.lengths += live
        self.successes = np.asarray(succ, dtype=bool)
        self.alive = live & ~done
        return obs.copy(), reward, done, self.successes.copy()

    def scores(self) -> np.ndarray:
        """Normalised score R / C_B per episode, ``(E,)``."""
        return normalised_score(self.task_id, self.returns, self.successes, self.episode_frames)

    def _check_open(self):
        if self._closed:
            raise RuntimeError("EnvPool is closed")

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for env in self._local:
            env.close()
        for conn, proc in zip(self._conns, self._procs):
            try:
                conn.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for conn, proc in zip(self._conns, self._procs):
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
                proc.join()
            conn.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
