"""The task registry, the pixel wrapper and the lockstep pool, over all 20 tasks."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import arb4wm
from arb4wm.envs import TASKS, EnvPool, EnvWorkerError, make_env, resolve_frames, score_scale

ALL = arb4wm.tasks()
SHORT = 8  # frames = 4 agent steps: enough to exercise stepping, cheap to render


def test_registry_is_the_papers_20_tasks():
    assert len(ALL) == 20 and len(set(ALL)) == 20
    assert arb4wm.tasks("metaworld") == ALL[:10] and arb4wm.tasks("dmc") == ALL[10:]
    names = [TASKS[t].name for t in ALL]
    assert names[:3] == ["coffee-pull", "reach", "reach-wall"]
    assert "reacher easy" in names and "ball-in-cup catch" in names and "hopper stand" in names
    assert "dmc/reacher-easy" in ALL and "metaworld/plate-slide-back-side" in ALL


def test_unknown_task_lists_the_valid_ids():
    with pytest.raises(ValueError) as err:
        make_env("dmc/reacher-medium", 0)
    msg = str(err.value)
    assert "dmc/reacher-medium" in msg and all(t in msg for t in ALL)
    with pytest.raises(ValueError, match="valid: 'dmc', 'metaworld'"):
        arb4wm.tasks("atari")


def test_episode_length_and_score_scale():
    assert resolve_frames("dmc/walker-walk", None) == 1000
    assert resolve_frames("metaworld/reach", None) == 500
    assert score_scale("dmc/walker-walk") == 1000.0
    assert score_scale("dmc/walker-walk", 200) == 200.0  # max return of a shortened episode
    assert score_scale("metaworld/reach", 100) == 1.0
    for bad in (0, 7, 1002, 2.5):
        with pytest.raises(ValueError, match="episode_frames"):
            resolve_frames("dmc/walker-walk", bad)
    with pytest.raises(ValueError, match=r"\[2, 500\]"):
        resolve_frames("metaworld/reach", 600)
    s = arb4wm.normalised_score("metaworld/reach", [120.0, 300.0], [False, True])
    np.testing.assert_array_equal(s, [0.0, 1.0])
    np.testing.assert_allclose(arb4wm.normalised_score("dmc/cartpole-balance", 50.0, False, 100), 0.5)


# the actuators of each domain (dm_control's models; MetaWorld: xyz and the gripper)
ACTION_DIMS = {"dmc/reacher": 2, "dmc/walker": 6, "dmc/ball-in-cup": 2, "dmc/cartpole": 1,
               "dmc/finger": 2, "dmc/hopper": 4, "metaworld/": 4}


@pytest.mark.parametrize("task_id", ALL)
@pytest.mark.slow
def test_reset_step_shapes_and_bounds(task_id):
    env = make_env(task_id, seed=20, episode_frames=SHORT)
    try:
        obs = env.reset()
        assert obs.shape == (3, 64, 64) and obs.dtype == np.uint8
        assert obs.std() > 0, "a blank frame: rendering failed"
        (dim,) = [d for prefix, d in ACTION_DIMS.items() if task_id.startswith(prefix)]
        assert env.action_dim == dim
        # wrong shape and out-of-range actions name the task and the expected shape
        with pytest.raises(ValueError) as err:
            env.step(np.zeros(env.action_dim + 1))
        assert task_id in str(err.value) and f"({env.action_dim},)" in str(err.value)
        with pytest.raises(ValueError, match=r"outside \[-1, 1\]") as err:
            env.step(np.full(env.action_dim, 1.5))
        assert task_id in str(err.value)
        with pytest.raises(ValueError, match="outside"):
            env.step(np.full(env.action_dim, np.nan))
        steps, done = 0, False
        while not done:
            obs, reward, done, info = env.step(np.ones(env.action_dim))  # the bound itself is valid
            steps += 1
            assert obs.shape == (3, 64, 64) and obs.dtype == np.uint8
            assert isinstance(reward, float) and np.isfinite(reward)
            assert isinstance(info["success"], bool)
        assert steps == SHORT // 2 == env.max_steps
        with pytest.raises(RuntimeError, match="episode over"):
            env.step(np.zeros(env.action_dim))
        assert np.isfinite(env.score())
    finally:
        env.close()


def _rollout(env, seed, actions, close=True):
    """Reset ``env`` with ``seed``, step ``actions``, close it unless asked not to;
    (frames, rewards)."""
    frames, rewards = [env.reset(seed)], []
    for a in actions:
        o, r, _, _ = env.step(a)
        frames.append(o)
        rewards.append(r)
    if close:
        env.close()
    return np.stack(frames), np.array(rewards)


@pytest.mark.parametrize("task_id", ALL)
@pytest.mark.slow
def test_determinism_in_a_fresh_and_a_reused_env(task_id):
    """Seed 20 gives the same episode in a fresh env and in an env that has already played
    another seed's episode and is reset with 20 again."""
    rng = np.random.default_rng(0)
    env = make_env(task_id, 20, episode_frames=SHORT)
    actions = rng.uniform(-1, 1, size=(SHORT // 2, env.action_dim))
    first = env.reset()
    fresh, fresh_rewards = _rollout(env, 20, actions)
    np.testing.assert_array_equal(fresh[0], first)
    reused = make_env(task_id, 19, episode_frames=SHORT)
    _rollout(reused, 19, rng.uniform(-1, 1, size=(SHORT // 2, env.action_dim)), close=False)
    frames, rewards = _rollout(reused, 20, actions)
    np.testing.assert_array_equal(frames, fresh)
    np.testing.assert_array_equal(rewards, fresh_rewards)


# one task per simulator backend: the pool builds its envs with make_env whatever the task
@pytest.mark.parametrize("task_id", ["dmc/walker-stand", "metaworld/reach"])
@pytest.mark.slow
def test_determinism_in_a_pool(task_id):
    """Seed 20 gives in a worker process of a pool between seeds 19 and 21 (one worker: another
    process, whose own global random state must not leak into the episode) what it gives alone."""
    env = make_env(task_id, 20, episode_frames=SHORT)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(SHORT // 2, 3, env.action_dim))
    frames, rewards = _rollout(env, 20, actions[:, 1])
    with EnvPool(task_id, [19, 20, 21], episode_frames=SHORT, workers=1) as pool:
        pool_frames, pool_rewards = [pool.reset()], []
        for a in actions:
            o, r, _, _ = pool.step(a)
            pool_frames.append(o)
            pool_rewards.append(r)
        assert not pool.alive.any()
    pool_frames, pool_rewards = np.stack(pool_frames), np.stack(pool_rewards)
    assert pool_frames.shape == (SHORT // 2 + 1, 3, 3, 64, 64) and pool_frames.dtype == np.uint8
    np.testing.assert_array_equal(pool_frames[:, 1], frames)
    np.testing.assert_array_equal(pool_rewards[:, 1], rewards)


def test_pool_masks_finished_episodes_and_checks_actions():
    with EnvPool("dmc/cartpole-balance", [20, 21, 22], episode_frames=4, workers=2) as pool:
        with pytest.raises(RuntimeError, match="reset"):
            pool.step(np.zeros((3, 1)))
        pool.reset()
        with pytest.raises(ValueError, match=r"\(3, 1\)"):
            pool.step(np.zeros((2, 1)))
        with pytest.raises(ValueError, match="seed 21"):
            pool.step(np.array([[0.0], [2.0], [0.0]]))
        for _ in range(2):
            obs, reward, done, _ = pool.step(np.zeros((3, 1)))
        assert done.all() and not pool.alive.any() and (pool.lengths == 2).all()
        returns = pool.returns.copy()
        # finished episodes are masked, not restarted: any action, zero reward, frozen frame
        obs2, reward2, done2, _ = pool.step(np.full((3, 1), 5.0))
        np.testing.assert_array_equal(obs2, obs)
        assert (reward2 == 0).all() and done2.all() and (pool.lengths == 2).all()
        np.testing.assert_array_equal(pool.returns, returns)
        np.testing.assert_allclose(pool.scores(), returns / 4.0)
        # a new set of seeds starts new episodes in the same workers
        first = pool.reset([30, 31, 32])
        alone = make_env("dmc/cartpole-balance", 31, episode_frames=4)
        np.testing.assert_array_equal(first[1], alone.reset())
        alone.close()


def test_in_process_pool_matches_worker_pool():
    actions = np.random.default_rng(1).uniform(-1, 1, size=(3, 2, 2))
    outs = []
    for workers in (0, 2):
        with EnvPool("dmc/reacher-easy", [5, 6], episode_frames=6, workers=workers) as pool:
            frames = [pool.reset()] + [pool.step(a)[0] for a in actions]
            outs.append((np.stack(frames), pool.returns.copy()))
    np.testing.assert_array_equal(outs[0][0], outs[1][0])
    np.testing.assert_array_equal(outs[0][1], outs[1][1])


def test_dead_worker_is_reported_with_task_and_seeds():
    pool = EnvPool("dmc/reacher-easy", [20, 21, 22, 23], episode_frames=20, workers=2)
    try:
        pool.reset()
        os.kill(pool._procs[1].pid, signal.SIGKILL)
        start = time.monotonic()
        with pytest.raises(EnvWorkerError) as err:
            pool.step(np.zeros((4, 2)))
        assert time.monotonic() - start < 30, "a dead worker must not hang the pool"
        msg = str(err.value)
        assert "dmc/reacher-easy" in msg and "22" in msg and "23" in msg
    finally:
        pool.close()


def test_a_signal_to_the_callers_process_group_leaves_the_workers_running():
    # Ctrl-C in a terminal, or `kill -INT -PGID`, signals the whole process group; the trainer
    # catches it to save at the next step boundary, so its pool workers must outlive it (they
    # used to die of it, and a run stopped during an evaluation crashed instead of saving).
    script = """
import os, signal, numpy as np
from arb4wm.envs import EnvPool
caught = []
signal.signal(signal.SIGINT, lambda *a: caught.append(1))
with EnvPool("dmc/reacher-easy", [20, 21], episode_frames=8, workers=2) as pool:
    pool.reset()
    os.killpg(0, signal.SIGINT)
    obs = pool.step(np.zeros((2, 2)))[0]
    print("stepped", obs.shape, "caught", len(caught))
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=180, start_new_session=True)
    assert out.returncode == 0, out.stderr
    assert "stepped (2, 3, 64, 64) caught 1" in out.stdout


@pytest.mark.slow
def test_metaworld_success_is_recorded_at_any_step():
    from metaworld.policies import SawyerReachV3Policy

    env = make_env("metaworld/reach", 20, episode_frames=120)
    env.reset()
    policy = SawyerReachV3Policy()
    seen, done = [], False
    while not done:
        with np.errstate(all="ignore"):
            action = np.clip(policy.get_action(env.state), -1, 1)
        _, _, done, info = env.step(action)
        seen.append(info["success"])
    env.close()
    assert any(seen), "the scripted reach policy should succeed within 60 agent steps"
    first = seen.index(True)
    assert all(seen[first:]), "success is sticky once reached"
    assert env.episode_success and env.score() == 1.0
    assert env.max_steps == 60  # success does not end the episode


def test_metaworld_goal_is_redrawn_per_seed():
    a, b = make_env("metaworld/reach", 20), make_env("metaworld/reach", 21)
    a.reset()
    b.reset()
    goal_a, goal_b = a.state[-3:].copy(), b.state[-3:].copy()
    assert not np.allclose(goal_a, goal_b)
    a.reset(21)
    np.testing.assert_array_equal(a.state[-3:], goal_b)
    a.close()
    b.close()


def test_rendering_defaults_are_set_before_mujoco():
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "LP_NUM_THREADS")}
    code = "import arb4wm, os; print(os.environ['MUJOCO_GL'], os.environ['LP_NUM_THREADS'])"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.split() == ["egl", "1"], out.stderr
    env["MUJOCO_GL"] = "osmesa"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.split()[0] == "osmesa", "a user's MUJOCO_GL is left alone"


# ---------------------------------------------------------------------------- render looks

DEFAULT_FRAMES = os.path.join(os.path.dirname(__file__), "data", "default_frames.npz")


def _frames(task_id, render="default"):
    """Frames 0, 3 and 6 of episode seed 20 under seeded random actions (the fixture's recipe)."""
    env = make_env(task_id, 20, episode_frames=40, render=render)
    rng = np.random.default_rng(20)
    frames = [env.reset()]
    for k in range(6):
        o, *_ = env.step(rng.uniform(-1, 1, env.action_dim))
        if k in (2, 5):
            frames.append(o)
    env.close()
    return np.stack(frames)


@pytest.mark.slow
def test_default_look_frames_are_unchanged_for_all_20_tasks():
    """tests/data/default_frames.npz was written by the code before render looks existed
    (commit 59fd343, this recipe): the default look must give the same frames. A software
    rasteriser on another CPU may round a channel by one level; a look change (shadow edges)
    moves pixels by 40 levels or more, so the fallback allows one level and no more."""
    ref = np.load(DEFAULT_FRAMES)
    assert sorted(k.replace("__", "/") for k in ref.files) == sorted(TASKS)
    for task_id in TASKS:
        got, want = _frames(task_id), ref[task_id.replace("/", "__")]
        if not np.array_equal(got, want):
            diff = np.abs(got.astype(int) - want.astype(int))
            assert diff.max() <= 1, f"{task_id}: default frames changed (max {diff.max()})"


@pytest.mark.parametrize("task_id", ["dmc/walker-stand", "metaworld/reach"])
@pytest.mark.slow
def test_a_cheaper_look_changes_few_pixels_and_is_its_own(task_id):
    default, cheap = _frames(task_id), _frames(task_id, "shadow512")
    changed = (default != cheap).mean()
    assert 0 < changed < 0.05, f"shadow512 changed {changed:.2%} of {task_id}'s pixel channels"
    np.testing.assert_array_equal(cheap, _frames(task_id, "shadow512"))  # deterministic
    flat = _frames(task_id, "flat")
    assert (flat != default).mean() > changed  # no shadows or reflections: a different look
    with EnvPool(task_id, [20], episode_frames=40, workers=1, render="shadow512") as pool:
        np.testing.assert_array_equal(pool.reset()[0], cheap[0])  # pool workers take the look


def test_an_unknown_look_names_the_valid_ones():
    with pytest.raises(ValueError, match="unknown render look 'fast'; valid: default, shadow1024"):
        make_env("dmc/cartpole-balance", 0, render="fast")
    with pytest.raises(ValueError, match="unknown render look"):
        EnvPool("dmc/cartpole-balance", [0], render=True)


@pytest.mark.slow
def test_an_env_reset_for_another_episode_renders_what_a_fresh_env_does():
    """A DMC env renders through one camera kept for its life (physics.render built one per
    frame): after an episode and a reset to another seed, its frames are a fresh env's, on
    every DMC task (the default look; the cheaper looks kept a camera before)."""
    for task_id in [t for t in TASKS if t.startswith("dmc/")]:
        for look in ("default",):
            used = make_env(task_id, 20, episode_frames=8, render=look)
            used.reset()
            for _ in range(4):
                used.step(np.zeros(used.action_dim))
            fresh = make_env(task_id, 21, episode_frames=8, render=look)
            rng = np.random.default_rng(0)
            got, want = [used.reset(21)], [fresh.reset()]
            for _ in range(3):
                a = rng.uniform(-1, 1, used.action_dim)
                got.append(used.step(a)[0])
                want.append(fresh.step(a)[0])
            np.testing.assert_array_equal(np.stack(got), np.stack(want),
                                          err_msg=f"{task_id} ({look})")
            assert np.array_equal(used._backend.render(), used._backend.render_uncached())
            used.close()
            fresh.close()


@pytest.mark.parametrize("task_id", ["dmc/walker-stand", "metaworld/reach"])
@pytest.mark.slow
def test_envs_of_a_task_share_one_render_context_and_each_renders_its_own_frames(task_id):
    """Every env of a task renders through one render context of the process (each env had
    GL and render contexts of its own, built on its first reset): each env's frames are still
    its own episode's, the ones the library's own renderer gives (dm_control's camera,
    gymnasium's viewer), and a context is freed with the last env using it."""
    from arb4wm.envs import _RenderContext

    before = set(_RenderContext._shared)
    a, b = (make_env(task_id, s, episode_frames=8, render="shadow512") for s in (20, 21))
    other = make_env(task_id, 20, episode_frames=8, render="default")  # another shadow map
    for env in (a, b, other):
        env.reset()
    assert a._backend._frames.ctx is b._backend._frames.ctx
    assert other._backend._frames.ctx is not a._backend._frames.ctx
    rng = np.random.default_rng(0)
    for _ in range(3):
        for env in (a, b, other):
            frame, *_ = env.step(rng.uniform(-1, 1, env.action_dim))
            np.testing.assert_array_equal(frame.transpose(1, 2, 0), env._backend.render_uncached(),
                                          err_msg=f"{task_id} seed {env.seed} ({env.render})")
    assert not np.array_equal(a._obs(), b._obs())  # two episodes, not one frame shown twice
    a.close()
    assert b._backend._frames.ctx.users == 1  # still b's
    b.close()
    other.close()
    assert set(_RenderContext._shared) == before


def test_a_thread_never_gets_a_render_context_an_ended_thread_left_open():
    """Contexts are kept per thread, and CPython hands an ended thread's ident to the next
    thread: keyed on idents, a thread found the GL context an earlier thread had made and left
    open (an env not closed), current on that thread, not on this one. Each thread makes and
    uses a context of its own."""
    import threading

    from arb4wm.envs import _RenderContext

    got, errors = [], []

    def first_frame():
        try:
            env = make_env("dmc/reacher-easy", 20, episode_frames=8)
            frame = env.reset()
            got.append((threading.get_ident(), env, env._backend._frames.ctx, frame))
        except Exception as err:  # noqa: BLE001 (reported below)
            errors.append(repr(err))

    for _ in range(2):
        worker = threading.Thread(target=first_frame)
        worker.start()
        worker.join()
    try:
        assert not errors
        (ident_a, _, ctx_a, frame_a), (ident_b, _, ctx_b, frame_b) = got
        if ident_a != ident_b:
            pytest.skip("this interpreter gave the second thread an ident of its own")
        assert ctx_a is not ctx_b
        np.testing.assert_array_equal(frame_a, frame_b)  # one seed: one first frame
    finally:  # the envs' threads have ended: free their contexts here
        for ctx in {id(g[2]): g[2] for g in got}.values():
            _RenderContext._shared.pop(ctx.key, None)
            try:
                ctx._free()
            except Exception:  # noqa: BLE001 (current on an ended thread)
                ctx.gl._context = None


def test_tasks_whose_models_differ_only_in_their_floors_keep_their_own_frames():
    """walker and hopper agree on their textures and meshes and differ in their floor planes,
    which a render context holds too: open together, each renders its own floor (a shared
    context gave hopper walker's, 2042 pixel channels off by up to 47 levels)."""
    walker = make_env("dmc/walker-walk", 20, episode_frames=8)
    hopper = make_env("dmc/hopper-stand", 20, episode_frames=8)
    walker.reset()
    frame = hopper.reset()
    assert walker._backend._frames.ctx is not hopper._backend._frames.ctx
    np.testing.assert_array_equal(frame.transpose(1, 2, 0), hopper._backend.render_uncached())
    hopper.close()
    with pytest.raises(RuntimeError, match="render after close"):
        hopper._backend.render()
    walker.close()
