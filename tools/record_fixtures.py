#!/usr/bin/env python3
"""Record reference-parity fixtures for subgoal's MuJoCo environments.

Usage:  python3 tools/record_fixtures.py

Writes tests/fixtures/env/<name>.json (one rollout per environment, plus extra
`<name>-wall` / `<name>-goal` rollouts that hit a wall / reach the goal) plus
tests/fixtures/env/<maze>.xml (the exact MJCF the reference code generates for
each maze), so the Rust environments can be checked step by step against the
reference implementations:

  * locomotion (hopper, walker2d, halfcheetah, ant, inverted-pendulum, reacher):
    Gymnasium 1.4.0's own `*-v4` environments, driven through `gym.make`.
  * maze2d-{umaze,medium,large}: the XML is produced by D4RL 1.1's own
    `pointmaze.maze_model.point_maze()`; the step rule of D4RL's
    `pointmaze.maze_model.MazeEnv.step` is replayed on raw MuJoCo (D4RL needs
    mujoco_py + gym<0.24, which cannot run against MuJoCo 3.17).
  * antmaze-{umaze,medium,large}: the XML is produced by D4RL 1.1's own
    `locomotion.maze_env.MazeEnv.__init__`; the step rule of
    `wrappers.NormalizedBoxEnv` -> `locomotion.ant.AntMazeEnv` (eval=True,
    sparse reward) is replayed on raw MuJoCo.

No D4RL or Gymnasium code is copied into the repository: D4RL's modules are
imported at run time from the pinned d4rl 1.1 wheel (extracted under .deps/),
with its unusable dependencies (gym, mujoco_py, d4rl.offline_env) stubbed out;
only pure-python model-building code of D4RL is executed.

The script is standalone (stdlib only until it has re-executed itself inside
.deps/fixture-venv, a git-ignored virtual environment it creates on first use)
and deterministic: every random draw comes from a fixed-seed numpy Generator,
and the JSON writer is byte-stable, so running it twice gives identical files.
"""

import os
import subprocess
import sys
import zipfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEPS = os.path.join(ROOT, ".deps")
VENV = os.path.join(DEPS, "fixture-venv")
WHEELS = os.path.join(DEPS, "wheels")
OUT_DIR = os.path.join(ROOT, "tests", "fixtures", "env")

MUJOCO_VERSION = "3.17.0"
GYMNASIUM_VERSION = "1.4.0"
D4RL_VERSION = "1.1"
# numpy is pinned too so that a regeneration months from now draws the same numbers
# (Generator streams are stable across numpy versions, but pinning removes any doubt).
NUMPY_VERSION = "2.4.6"
# gymnasium's [mujoco] extra adds imageio + packaging, which gymnasium.envs.mujoco imports.
PINS = [f"mujoco=={MUJOCO_VERSION}", f"gymnasium[mujoco]=={GYMNASIUM_VERSION}",
        f"numpy=={NUMPY_VERSION}"]


# --------------------------------------------------------------------------------------
# 1. Bootstrap: make sure we run inside .deps/fixture-venv with the pinned packages.
# --------------------------------------------------------------------------------------

def _venv_python():
    return os.path.join(VENV, "bin", "python")


def _inside_venv():
    return os.path.realpath(sys.prefix) == os.path.realpath(VENV)


def _venv_has_pins():
    """True if the venv already holds exactly the pinned versions."""
    probe = (
        "import mujoco, gymnasium, gymnasium.envs.mujoco, numpy, sys;"
        f"sys.exit(0 if (mujoco.__version__, gymnasium.__version__, numpy.__version__)"
        f" == {(MUJOCO_VERSION, GYMNASIUM_VERSION, NUMPY_VERSION)!r} else 1)"
    )
    try:
        return subprocess.run([_venv_python(), "-c", probe], capture_output=True).returncode == 0
    except OSError:
        return False


def bootstrap():
    """Create/repair the venv if needed, then re-exec this script inside it."""
    if _inside_venv():
        return
    if not os.path.exists(_venv_python()):
        print(f"[fixtures] creating virtual environment {VENV}", file=sys.stderr)
        subprocess.run([sys.executable, "-m", "venv", VENV], check=True)
    if not _venv_has_pins():
        print(f"[fixtures] installing {' '.join(PINS)} into the venv", file=sys.stderr)
        cmd = [_venv_python(), "-m", "pip", "install", "-q"]
        if os.path.isdir(WHEELS):
            # tools/setup already downloaded the mujoco/gymnasium wheels: prefer them.
            cmd += ["--find-links", WHEELS]
        subprocess.run(cmd + PINS, check=True)
    os.execv(_venv_python(), [_venv_python(), os.path.abspath(__file__)] + sys.argv[1:])


bootstrap()

# ---- from here on we are inside the venv -----------------------------------------------

import importlib  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import types  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402
import mujoco  # noqa: E402
import gymnasium as gym  # noqa: E402

assert mujoco.__version__ == MUJOCO_VERSION, mujoco.__version__
assert gym.__version__ == GYMNASIUM_VERSION, gym.__version__

# Gymnasium 1.x warns that the v4 environments are outdated; that is expected here.
warnings.filterwarnings("ignore")
# MuJoCo's default warning handler also appends to ./MUJOCO_LOG.TXT; print to stderr instead.
# (The one expected warning: half_cheetah.xml's deprecated compiler/settotalmass.)
mujoco.set_mju_user_warning(lambda msg: print(f"[fixtures] mujoco warning: {msg}", file=sys.stderr))

T = 100  # steps per rollout (fewer if the episode terminates first)


# --------------------------------------------------------------------------------------
# 2. D4RL 1.1, imported from its wheel with the heavy dependencies stubbed.
# --------------------------------------------------------------------------------------

D4RL_DIR = os.path.join(DEPS, f"d4rl-{D4RL_VERSION}")  # extracted wheel (only what we need)
D4RL_MEMBERS = [
    "d4rl/pointmaze/maze_model.py",
    "d4rl/pointmaze/dynamic_mjc.py",
    "d4rl/locomotion/maze_env.py",
    "d4rl/locomotion/assets/ant.xml",
]


def d4rl_wheel():
    """Path of the d4rl 1.1 wheel, downloading it (no deps) from PyPI if tools/setup didn't."""
    name = f"d4rl-{D4RL_VERSION}-py3-none-any.whl"
    path = os.path.join(WHEELS, name)
    if not os.path.exists(path):
        os.makedirs(WHEELS, exist_ok=True)
        subprocess.run([sys.executable, "-m", "pip", "download", "-q", "--no-deps",
                        "-d", WHEELS, f"d4rl=={D4RL_VERSION}"], check=True)
    return path


def load_d4rl():
    """Import d4rl.pointmaze.maze_model and d4rl.locomotion.maze_env without running any
    d4rl/gym/mujoco_py package initialisation. Returns (maze_model, maze_env, ant_xml_path)."""
    if not all(os.path.exists(os.path.join(D4RL_DIR, m)) for m in D4RL_MEMBERS):
        with zipfile.ZipFile(d4rl_wheel()) as z:
            for m in D4RL_MEMBERS:
                z.extract(m, D4RL_DIR)

    def stub(name, **attrs):
        mod = types.ModuleType(name)
        mod.__dict__.update(attrs)
        sys.modules[name] = mod
        return mod

    # gym (old, <0.24) API surface used at import time of the two modules:
    #   maze_model: `class MazeEnv(mujoco_env.MujocoEnv, utils.EzPickle, offline_env.OfflineEnv)`
    #   maze_env:   `class MazeEnv(gym.Env)`
    # The bases only need to be distinct classes; none of their code is ever run.
    mujoco_env = stub("gym.envs.mujoco.mujoco_env", MujocoEnv=type("MujocoEnv", (), {}))
    stub("gym.envs.mujoco", mujoco_env=mujoco_env)
    stub("gym.envs")
    utils = stub("gym.utils", EzPickle=type("EzPickle", (), {}))
    stub("gym", Env=type("Env", (), {}), utils=utils)
    # d4rl packages as bare namespaces (their __init__ files import mujoco_py / register envs).
    base = os.path.join(D4RL_DIR, "d4rl")
    offline_env = stub("d4rl.offline_env", OfflineEnv=type("OfflineEnv", (), {}))
    stub("d4rl", __path__=[base], offline_env=offline_env)
    stub("d4rl.pointmaze", __path__=[os.path.join(base, "pointmaze")])
    stub("d4rl.locomotion", __path__=[os.path.join(base, "locomotion")])
    maze_model = importlib.import_module("d4rl.pointmaze.maze_model")
    maze_env = importlib.import_module("d4rl.locomotion.maze_env")
    return maze_model, maze_env, os.path.join(base, "locomotion", "assets", "ant.xml")


MAZE_MODEL, MAZE_ENV, D4RL_ANT_XML = load_d4rl()


def maze2d_xml(maze_spec):
    """The XML D4RL's maze2d MazeEnv writes to its temp file (MJCModel.asfile -> root.write)."""
    import io
    buf = io.StringIO()
    MAZE_MODEL.point_maze(maze_spec).root.write(buf)
    return buf.getvalue()


def antmaze_xml(maze_map, maze_size_scaling=4.0, maze_height=0.5):
    """The XML D4RL's locomotion MazeEnv.__init__ writes to its temp file.

    MazeEnv.__init__ parses LOCOMOTION_ENV.FILE (D4RL's ant.xml), appends the wall
    blocks and then calls LOCOMOTION_ENV.__init__(self, file_path=<temp xml>, ...).
    A dummy LOCOMOTION_ENV captures that path instead of building a mujoco_py env."""

    class CaptureLocomotion:
        FILE = D4RL_ANT_XML

        def __init__(self, *args, file_path=None, **kwargs):
            self.captured_file_path = file_path

    class CaptureMaze(MAZE_ENV.MazeEnv):
        LOCOMOTION_ENV = CaptureLocomotion

    # Same keyword arguments as d4rl.locomotion.ant.AntMazeEnv passes (manual_collision=False,
    # non_zero_reset=False, reward_type='sparse'); only the first three shape the XML.
    env = CaptureMaze(maze_map=maze_map, maze_size_scaling=maze_size_scaling,
                      maze_height=maze_height, manual_collision=False,
                      non_zero_reset=False, reward_type="sparse")
    with open(env.captured_file_path) as f:
        xml = f.read()
    os.remove(env.captured_file_path)  # D4RL leaks this mkstemp file; we don't.
    return xml, env


# --------------------------------------------------------------------------------------
# 3. Output helpers (byte-stable JSON: float64 as Python repr, one row per line).
# --------------------------------------------------------------------------------------

def f64list(x):
    """numpy array / sequence -> list of Python floats (float64, exact round trip)."""
    return [float(v) for v in np.asarray(x, dtype=np.float64).ravel()]


def write_json(name, fixture):
    path = os.path.join(OUT_DIR, f"{name}.json")
    lines = ["{"]
    items = list(fixture.items())
    for i, (key, value) in enumerate(items):
        sep = "," if i + 1 < len(items) else ""
        if isinstance(value, list) and value and isinstance(value[0], list):
            rows = ",\n".join("    " + json.dumps(row, allow_nan=False) for row in value)
            lines.append(f"  {json.dumps(key)}: [\n{rows}\n  ]{sep}")
        else:
            lines.append(f"  {json.dumps(key)}: {json.dumps(value, allow_nan=False)}{sep}")
    lines.append("}")
    with open(path, "w", newline="\n") as f:
        f.write("\n".join(lines) + "\n")
    return path


def write_xml(name, xml):
    path = os.path.join(OUT_DIR, f"{name}.xml")
    with open(path, "w", newline="\n") as f:
        f.write(xml)
    return path


SUMMARY = []  # (name, steps, terminated_at or None, sum of rewards) for the final printout


def summarise(name, fx):
    term = [i + 1 for i, d in enumerate(fx["terminated"]) if d]
    SUMMARY.append((name, len(fx["actions"]), term[0] if term else None, sum(fx["rewards"])))


# --------------------------------------------------------------------------------------
# 4. Locomotion: Gymnasium 1.4.0 *-v4 environments, exactly as gym.make builds them.
# --------------------------------------------------------------------------------------

LOCOMOTION = [
    # (fixture name, Gymnasium id, asset under .deps/assets, action scale)
    # Actions are scale * U(low, high). Hopper and Walker2d fall after ~15 steps under
    # full-range random torques; at reduced scale they still fall (so `terminated` is
    # tested) but only after 40-65 steps of foot/ground contact. Walker2d's 0.3 also
    # drives |qvel| past 10 on a few steps, exercising the v4 observation's qvel clip
    # (Hopper never gets there at any scale). InvertedPendulum tips over at any scale
    # (5 steps at 1.0, 15 at 0.1). Ant at full scale jumps above z = 1.0 (the upper bound
    # of its healthy range). HalfCheetah reaches |qvel| ~18 (its obs is not clipped).
    ("hopper", "Hopper-v4", "hopper.xml", 0.1),
    ("walker2d", "Walker2d-v4", "walker2d.xml", 0.3),
    ("halfcheetah", "HalfCheetah-v4", "half_cheetah.xml", 1.0),
    ("ant", "Ant-v4", "ant.xml", 1.0),  # default kwargs: obs 27, use_contact_forces=False
    ("inverted-pendulum", "InvertedPendulum-v4", "inverted_pendulum.xml", 0.1),
    ("reacher", "Reacher-v4", "reacher.xml", 1.0),
]


def f32_exact(a):
    """Round to the nearest float32 and back: the values a f32 action can carry."""
    return np.asarray(a, dtype=np.float64).astype(np.float32).astype(np.float64)


def record_locomotion(name, env_id, asset, scale):
    env = gym.make(env_id)  # TimeLimit(OrderEnforcing(PassiveEnvChecker(<Env>)))
    u = env.unwrapped
    obs0, _ = env.reset(seed=0)
    qpos0, qvel0 = u.data.qpos.copy(), u.data.qvel.copy()
    low = env.action_space.low.astype(np.float64)
    high = env.action_space.high.astype(np.float64)
    rng = np.random.default_rng(1)

    fx = {
        "env": name,
        "reference": f"gymnasium {GYMNASIUM_VERSION} {env_id}",
        "mujoco": MUJOCO_VERSION,
        "model_xml": f".deps/assets/{asset}",
        "qpos0": f64list(qpos0), "qvel0": f64list(qvel0),
        "goal": None,
        "action_rule": f"{scale} * default_rng(1).uniform(action_space.low, action_space.high)"
                       " per step; state from env.reset(seed=0)",
        "actions": [], "obs0": f64list(obs0), "obs": [],
        "rewards": [], "terminated": [], "truncated": [],
        # extras for debugging divergences: full MuJoCo state after each step
        "qpos": [], "qvel": [],
        "timestep": float(u.model.opt.timestep), "frame_skip": int(u.frame_skip),
        "max_episode_steps": int(env.spec.max_episode_steps),
    }
    for _ in range(T):
        # Rounded to float32: subgoal's Env takes f32 actions, so the reference must see the
        # same numbers for a bit-exact comparison.
        a = f32_exact(scale * rng.uniform(low, high))
        obs, reward, terminated, truncated, _ = env.step(a)
        fx["actions"].append(f64list(a))
        fx["obs"].append(f64list(obs))
        fx["rewards"].append(float(reward))
        fx["terminated"].append(bool(terminated))
        # Gymnasium's TimeLimit: Reacher-v4 has max_episode_steps=50, so truncated flips at
        # step 50 and we keep stepping (gym.make does not auto-reset).
        fx["truncated"].append(bool(truncated))
        fx["qpos"].append(f64list(u.data.qpos))
        fx["qvel"].append(f64list(u.data.qvel))
        if terminated:
            break
    env.close()
    return fx


# --------------------------------------------------------------------------------------
# 5. maze2d: D4RL pointmaze.maze_model.MazeEnv step rule on raw MuJoCo.
# --------------------------------------------------------------------------------------

def set_state(model, data, qpos, qvel):
    """Old gym's MujocoEnv.set_state (used by D4RL): write qpos/qvel, keep time/act,
    then sim.forward() (= mj_forward)."""
    data.qpos[:] = qpos
    data.qvel[:] = qvel
    mujoco.mj_forward(model, data)


def maze2d_goal(maze_spec):
    """D4RL sets the target to the unique 'G' cell: (row, col) in the qpos frame."""
    arr = MAZE_MODEL.parse_maze(maze_spec)
    cells = list(zip(*np.where(arr == MAZE_MODEL.GOAL)))
    assert len(cells) == 1
    return np.array(cells[0], dtype=np.float64)


def rollout_maze2d(model, qpos0, qvel0, actions, target):
    data = mujoco.MjData(model)
    mujoco.mj_resetData(model, data)  # old gym reset(): sim.reset()
    set_state(model, data, qpos0, qvel0)  # reset_model(): set_state(qpos, qvel)
    obs0 = np.concatenate([data.qpos, data.qvel])
    out = {"obs0": f64list(obs0), "obs": [], "rewards": [], "terminated": [],
           "qpos": [], "qvel": []}
    for a in actions:
        # MazeEnv.step:
        action = np.clip(a, -1.0, 1.0)
        # clip_velocity(): set_state(qpos, clip(qvel, -5, 5)) -> includes an mj_forward
        set_state(model, data, data.qpos.copy(), np.clip(data.qvel, -5.0, 5.0))
        # do_simulation(action, frame_skip=1): data.ctrl[:] = action; sim.step()
        data.ctrl[:] = action
        mujoco.mj_step(model, data)
        # set_marker() only overwrites data.site_xpos of target_site (no dynamics effect).
        ob = np.concatenate([data.qpos, data.qvel]).ravel()  # _get_obs()
        # reward_type='sparse' in every registered maze2d env
        reward = 1.0 if np.linalg.norm(ob[0:2] - target) <= 0.5 else 0.0
        out["obs"].append(f64list(ob))
        out["rewards"].append(reward)
        out["terminated"].append(False)  # done = False always
        out["qpos"].append(f64list(data.qpos))
        out["qvel"].append(f64list(data.qvel))
    return out


MAZE2D = [
    # (name, D4RL maze spec, start cell (row, col) = qpos frame, action drift)
    # Actions are drift + U(-1.5, 1.5)^2: the noise goes past [-1, 1] so the env's clip is
    # exercised, and the drift makes the ball travel and hit walls instead of jittering.
    # umaze: from cell (1, 2) the ball drifts -col into the goal radius around (1, 1)
    # (reward 0 -> 1), hits wall (1, 0) at qpos col ~0.36, i.e. > 0.5 from the target
    # (reward back to 0; the 0.2 offset of D4RL's frame matters there), and bounces back
    # into the radius (reward 1 again).
    ("maze2d-umaze", "U_MAZE", (1, 2), (0.0, -0.5)),
    ("maze2d-medium", "MEDIUM_MAZE", (1, 1), (0.3, 0.3)),
    ("maze2d-large", "LARGE_MAZE", (1, 1), (0.3, 0.3)),
]

MAZE2D_GOAL = {
    # name: (start cell, action drift) of the `<name>-goal` fixture, for the mazes whose base
    # rollout above never gets near D4RL's target (the goal is that target, unchanged). Same
    # state noise and action rule as the base fixture, only the start cell and the drift
    # differ, so that both reward values occur many times:
    # medium: from (4, 6) down the col-6 corridor into the target cell (6, 6) (reward 0 for
    # 56 steps, with the qvel clip hit on the way, then 1 for the last 44), held there by
    # the wall (7, 6).
    "maze2d-medium": ((4, 6), (0.5, 0.1)),
    # large: from (7, 10) along row 7 through the target (7, 9) and on into (7, 8): reward
    # 0 for 50 steps, 1 for 24, 0 for the last 26 (qvel clip hit on the way).
    "maze2d-large": ((7, 10), (0.0, -0.4)),
}


def maze2d_fixture(name, spec_name, model, xml_name, qpos0, qvel0, actions, target, rule):
    fx = {
        "env": name,
        "reference": f"d4rl {D4RL_VERSION} maze2d semantics, mujoco {MUJOCO_VERSION}",
        "mujoco": MUJOCO_VERSION,
        "model_xml": f"tests/fixtures/env/{xml_name}.xml",
        "maze_spec": f"d4rl.pointmaze.maze_model.{spec_name}",
        "qpos0": f64list(qpos0), "qvel0": f64list(qvel0),
        "goal": f64list(target),
        "action_rule": rule,
        "actions": [f64list(a) for a in actions],
    }
    fx.update(rollout_maze2d(model, qpos0, qvel0, actions, target))
    fx["timestep"] = float(model.opt.timestep)
    fx["frame_skip"] = 1
    return fx


def maze2d_noisy_rollout_inputs(model, start, drift):
    """(qpos0, qvel0, actions, rule text) of a maze2d rollout from `start` with `drift`."""
    rng = np.random.default_rng(0)
    # like D4RL's reset_model: cell + U(-0.1, 0.1) position noise, N(0, 0.1) velocity
    qpos0 = np.array(start, dtype=np.float64) + rng.uniform(-0.1, 0.1, size=model.nq)
    qvel0 = rng.standard_normal(model.nv) * 0.1
    actions = f32_exact(np.array(drift) + np.random.default_rng(1).uniform(-1.5, 1.5, size=(T, model.nu)))
    rule = f"{list(drift)} + default_rng(1).uniform(-1.5, 1.5, ({T}, 2)); state: " \
           f"cell {start} + default_rng(0).uniform(-0.1, 0.1, 2), then .standard_normal(2) * 0.1"
    return qpos0, qvel0, actions, rule


# A goal fixture's distances to the goal stay this far from the success radius 0.5, so its
# rewards cannot flip under last-bit differences (the Rust env gets the goal as f32 and
# computes the norm its own way; numpy's norm goes through a CPU-dependent BLAS kernel).
GOAL_MARGIN = 1e-3


def check_goal_margin(fx, goal):
    goal32 = np.asarray(goal, dtype=np.float64).astype(np.float32).astype(np.float64)
    for g in (np.asarray(goal, dtype=np.float64), goal32):
        d = np.sqrt(((np.array(fx["qpos"])[:, :2] - g) ** 2).sum(axis=1))
        assert np.abs(d - 0.5).min() > GOAL_MARGIN, (fx["env"], np.abs(d - 0.5).min())


def check_maze2d_goal(fx, target):
    """Sanity: the rollout is many steps inside and many steps outside the target radius."""
    r = fx["rewards"]
    assert any(r), f"{fx['env']}: the target radius is never reached"
    assert min(r.count(0.0), r.count(1.0)) >= 20, (fx["env"], r.count(0.0), r.count(1.0))
    assert r[0] == 0.0 and (0.0, 1.0) in zip(r, r[1:]), f"{fx['env']}: reward should go 0 -> 1"
    check_goal_margin(fx, target)


def record_maze2d():
    fixtures = {}
    for name, spec_name, start, drift in MAZE2D:
        spec = getattr(MAZE_MODEL, spec_name)
        xml = maze2d_xml(spec)
        write_xml(name, xml)
        model = mujoco.MjModel.from_xml_string(xml)
        target = maze2d_goal(spec)
        qpos0, qvel0, actions, rule = maze2d_noisy_rollout_inputs(model, start, drift)
        fixtures[name] = maze2d_fixture(name, spec_name, model, name, qpos0, qvel0, actions,
                                        target, rule)
        if name in MAZE2D_GOAL:
            # Goal fixture: same target, start cell and drift chosen to cross the radius.
            start_g, drift_g = MAZE2D_GOAL[name]
            qpos_g, qvel_g, actions_g, rule_g = maze2d_noisy_rollout_inputs(model, start_g, drift_g)
            fg = maze2d_fixture(name + "-goal", spec_name, model, name, qpos_g, qvel_g,
                                actions_g, target, rule_g)
            check_maze2d_goal(fg, target)
            fixtures[name + "-goal"] = fg
        if name == "maze2d-umaze":
            r = fixtures[name]["rewards"]
            assert r[0] == 0.0 and (1.0, 0.0) in zip(r, r[1:]), "umaze reward should go 0 -> 1 -> 0"

        if name == "maze2d-umaze":
            # Wall fixture: from rest at cell (3, 1) push constantly toward +row/+col: the ball
            # accelerates along the bottom corridor (qvel clip at 5 kicks in), then is pinned
            # into the corner of cell (3, 3) by the walls (4, 3) and (3, 4).
            qpos_w = np.array([3.0, 1.0])
            qvel_w = np.zeros(model.nv)
            actions_w = np.tile([0.5, 1.0], (T, 1))
            fw = maze2d_fixture(name + "-wall", spec_name, model, name, qpos_w, qvel_w,
                                actions_w, target, "constant [0.5, 1.0] from rest at (3, 1)")
            check_maze2d_wall(model, fw)
            fixtures[name + "-wall"] = fw
    return fixtures


def check_maze2d_wall(model, fx):
    """Sanity: the ball reached the velocity clip and ended resting against both walls."""
    qv = np.array(fx["qvel"])
    qp = np.array(fx["qpos"])
    assert np.abs(qv).max() > 5.0, "velocity clip not exercised"
    # wall faces in the qpos frame: world 4.5 minus body offset 1.2 = 3.3; ball radius 0.1,
    # so the centre rests near 3.2 (soft contacts let it overshoot by ~0.013 on impact)
    assert qp[:, 0].max() < 3.3 - 0.05 and qp[:, 1].max() < 3.3 - 0.05, "ball passed a wall"
    assert qp[-1, 0] > 3.15 and qp[-1, 1] > 3.15, "ball not pinned in the corner"


# --------------------------------------------------------------------------------------
# 6. antmaze: D4RL NormalizedBoxEnv(AntMazeEnv(eval=True, sparse)) on raw MuJoCo.
# --------------------------------------------------------------------------------------

ANTMAZE = [
    # (name, D4RL maze map, goal (x, y) near D4RL's eval-goal sampler output for that map)
    ("antmaze-umaze", "U_MAZE_TEST", (0.5, 8.3)),      # goal cell (row 3, col 1) -> (0, 8)
    ("antmaze-medium", "BIG_MAZE_TEST", (20.4, 20.2)),  # goal cell (6, 6) -> (20, 20)
    ("antmaze-large", "HARDEST_MAZE_TEST", (32.3, 24.4)),  # goal cell (7, 9) -> (32, 24)
]
ANT_FRAME_SKIP = 5  # d4rl.locomotion.ant.AntEnv: mujoco_env.MujocoEnv.__init__(self, file_path, 5)


def sparse_goal_reward(dist):
    """D4RL antmaze (reward_type='sparse', eval=True): 1 and done within 0.5 of the goal."""
    return (1.0 if dist <= 0.5 else 0.0), bool(dist <= 0.5)


def rollout_antmaze(model, qpos0, qvel0, actions, goal, score=sparse_goal_reward):
    data = mujoco.MjData(model)
    mujoco.mj_resetData(model, data)
    set_state(model, data, qpos0, qvel0)
    # AntEnv._get_obs with expose_all_qpos=True; GoalReachingEnv with eval=True appends nothing.
    get_obs = lambda: np.concatenate([data.qpos.flat[:15], data.qvel.flat[:14]])  # noqa: E731
    # Old gym's _set_action_space: Box(low, high) from actuator_ctrlrange as float32.
    lb, ub = model.actuator_ctrlrange.copy().astype(np.float32).T
    out = {"obs0": f64list(get_obs()), "obs": [], "rewards": [], "terminated": [],
           "ctrl": [], "qpos": [], "qvel": []}
    for a in actions:
        # NormalizedBoxEnv.step: affine map of the *unclipped* action, then clip to [lb, ub].
        scaled = lb + (a + 1.0) * 0.5 * (ub - lb)
        scaled = np.clip(scaled, lb, ub)
        # MazeEnv.step (manual_collision=False) -> GoalReachingEnv.step -> AntEnv.step
        # -> do_simulation(scaled, 5): data.ctrl[:] = scaled; 5 x sim.step().
        # AntEnv.step's own reward/done (torso z in [0.2, 1]) are computed and discarded.
        data.ctrl[:] = scaled
        for _ in range(ANT_FRAME_SKIP):
            mujoco.mj_step(model, data)
        dist = np.linalg.norm(data.qpos[:2] - goal)  # get_xy() = qpos[:2]
        reward, done = score(dist)
        out["obs"].append(f64list(get_obs()))
        out["rewards"].append(reward)
        out["terminated"].append(done)
        out["ctrl"].append(f64list(data.ctrl))
        out["qpos"].append(f64list(data.qpos))
        out["qvel"].append(f64list(data.qvel))
        if done:
            break
    out["actions"] = [f64list(a) for a in actions[: len(out["obs"])]]
    return out, data


def antmaze_fixture(name, map_name, model, qpos0, qvel0, actions, goal, rule):
    roll, data = rollout_antmaze(model, qpos0, qvel0, actions, goal)
    fx = {
        "env": name,
        "reference": f"d4rl {D4RL_VERSION} antmaze semantics (NormalizedBoxEnv(AntMazeEnv), "
                     f"eval=True, sparse), mujoco {MUJOCO_VERSION}",
        "mujoco": MUJOCO_VERSION,
        "model_xml": f"tests/fixtures/env/{name.replace('-wall', '').replace('-goal', '')}.xml",
        "maze_map": f"d4rl.locomotion.maze_env.{map_name}",
        "maze_size_scaling": 4.0, "maze_height": 0.5,
        "qpos0": f64list(qpos0), "qvel0": f64list(qvel0),
        "goal": f64list(goal),
        "action_rule": rule,
        "actions": roll.pop("actions"),
    }
    fx.update(roll)
    fx["timestep"] = float(model.opt.timestep)
    fx["frame_skip"] = ANT_FRAME_SKIP
    return fx, data


# antmaze-umaze-goal's goal (0.3, 0.9) relative to its start: the offset from the ant's
# start position to the goal of the medium/large goal fixtures.
ANT_GOAL_OFFSET = np.array([0.3, 0.9])


def check_antmaze_goal(fx, goal):
    """Sanity: reward 0 until the terminating step, which has reward 1, well before T."""
    r = fx["rewards"]
    assert any(r), f"{fx['env']}: the goal is never reached"
    assert fx["terminated"][-1] and r[-1] == 1.0 and 20 < len(r) < T, (fx["env"], len(r))
    assert sum(r) == 1.0 and not any(fx["terminated"][:-1])
    check_goal_margin(fx, goal)


def record_antmaze():
    fixtures = {}
    for name, map_name, goal in ANTMAZE:
        xml, env = antmaze_xml(getattr(MAZE_ENV, map_name))
        write_xml(name, xml)
        model = mujoco.MjModel.from_xml_string(xml)
        assert (model.nq, model.nv, model.nu) == (15, 14, 8)
        goal = np.array(goal, dtype=np.float64)
        # The goal lies in the map's goal cell (D4RL's _xy_to_rowcol of the goal).
        cell = env._xy_to_rowcol(goal)
        assert MAZE_ENV.__dict__[map_name][cell[0]][cell[1]] == MAZE_ENV.GOAL, (name, cell)
        # D4RL AntEnv.reset_model: init_qpos (= model qpos0; the start cell is the origin)
        # + U(-0.1, 0.1) on every qpos entry (quaternion included, left unnormalised) and
        # N(0, 0.1) on every qvel entry.
        rng = np.random.default_rng(0)
        qpos0 = model.qpos0.copy() + rng.uniform(-0.1, 0.1, size=model.nq)
        qvel0 = rng.standard_normal(model.nv) * 0.1
        actions = f32_exact(np.random.default_rng(1).uniform(-1.0, 1.0, size=(T, model.nu)))
        rule = f"default_rng(1).uniform(-1, 1, ({T}, 8)); state: model qpos0 + " \
               "default_rng(0).uniform(-0.1, 0.1, 15), then .standard_normal(14) * 0.1"
        fixtures[name], _ = antmaze_fixture(name, map_name, model, qpos0, qvel0, actions, goal,
                                            rule)
        assert not any(fixtures[name]["rewards"])  # the eval goal is far out of reach

        if name == "antmaze-umaze":
            # Goal fixture: same start and actions, but the goal is put on the ant's path
            # (it drifts ~0.8 m toward +y in 100 steps) so the sparse reward and the eval
            # termination (first step with ||qpos[:2] - goal|| <= 0.5) are exercised.
            near_goal = np.array([0.3, 0.9])
            fg, _ = antmaze_fixture(name + "-goal", map_name, model, qpos0, qvel0, actions,
                                    near_goal, rule)
            assert fg["terminated"][-1] and fg["rewards"][-1] == 1.0 and 1 < len(fg["obs"]) < T
            assert sum(fg["rewards"]) == 1.0  # reward 1 only on the terminating step
            fixtures[name + "-goal"] = fg
        else:
            # Goal fixture: the base fixture's goal, start state and actions, but the start
            # state is moved (qpos[:2] only) into the goal cell, to goal - ANT_GOAL_OFFSET:
            # where antmaze-umaze-goal's ant starts relative to its goal. It touches no wall,
            # so it repeats that fixture's motion relative to the goal (up to rounding, ~1e-13)
            # and terminates on the eval goal at step 60, with the goal and the whole state
            # at this maze's coordinates (x, y ~ 20-32).
            qpos_g = qpos0.copy()
            qpos_g[:2] += goal - ANT_GOAL_OFFSET
            fg, _ = antmaze_fixture(name + "-goal", map_name, model, qpos_g, qvel0, actions,
                                    goal, rule + f"; then qpos0[:2] += goal - {ANT_GOAL_OFFSET.tolist()}")
            # (cell (row, col) is centred at (4 (col - 1), 4 (row - 1)), 4 m wide)
            start_cell = tuple(int(v) + 1 for v in np.round(qpos_g[[1, 0]] / 4.0))
            assert start_cell == cell, (name, start_cell, cell)
            check_antmaze_goal(fg, goal)
            fixtures[name + "-goal"] = fg

        if name == "antmaze-umaze":
            # Wall fixture: the ant starts at the origin moving at 4 m/s toward the wall
            # block (row 1, col 0) whose face is at x = -2, with zero action (ctrl = 0).
            # It lands, slides and hits the wall.
            qpos_w = model.qpos0.copy()
            qvel_w = np.zeros(model.nv)
            qvel_w[0] = -4.0
            actions_w = np.zeros((T, model.nu))
            fw, data = antmaze_fixture(name + "-wall", map_name, model, qpos_w, qvel_w,
                                       actions_w, goal, "zeros (ctrl = 0) from model qpos0, "
                                       "qvel0[0] = -4 m/s toward wall block_1_0")
            check_antmaze_wall(model, fw)
            fixtures[name + "-wall"] = fw
    return fixtures


# HIRO's Ant Maze (hiro-antmaze): D4RL's ant in the U-maze at HIRO's size scaling 8, the
# XML from D4RL's own MazeEnv generator; reward -||xy - (0, 16)||, no termination.
HIRO_TARGET = np.array([0.0, 16.0])


def record_hiro_antmaze():
    name = "hiro-antmaze"
    xml, _ = antmaze_xml(MAZE_ENV.U_MAZE, maze_size_scaling=8.0, maze_height=0.5)
    write_xml(name, xml)
    model = mujoco.MjModel.from_xml_string(xml)
    assert (model.nq, model.nv, model.nu) == (15, 14, 8)
    rng = np.random.default_rng(0)
    qpos0 = model.qpos0.copy() + rng.uniform(-0.1, 0.1, size=model.nq)
    qvel0 = rng.standard_normal(model.nv) * 0.1
    actions = f32_exact(np.random.default_rng(1).uniform(-1.0, 1.0, size=(T, model.nu)))
    roll, _ = rollout_antmaze(model, qpos0, qvel0, actions, HIRO_TARGET,
                              score=lambda dist: (-float(dist), False))
    fx = {
        "env": name,
        "reference": f"d4rl {D4RL_VERSION} MazeEnv XML (U_MAZE, maze_size_scaling 8) with HIRO's "
                     f"Ant Maze reward -||xy - (0, 16)||, no termination, mujoco {MUJOCO_VERSION}",
        "mujoco": MUJOCO_VERSION,
        "model_xml": f"tests/fixtures/env/{name}.xml",
        "maze_map": "d4rl.locomotion.maze_env.U_MAZE",
        "maze_size_scaling": 8.0, "maze_height": 0.5,
        "qpos0": f64list(qpos0), "qvel0": f64list(qvel0),
        "action_rule": f"default_rng(1).uniform(-1, 1, ({T}, 8)); state: model qpos0 + "
                       "default_rng(0).uniform(-0.1, 0.1, 15), then .standard_normal(14) * 0.1",
        "actions": roll.pop("actions"),
    }
    fx.update(roll)
    fx["timestep"] = float(model.opt.timestep)
    fx["frame_skip"] = ANT_FRAME_SKIP
    return {name: fx}


def check_antmaze_wall(model, fx):
    """Sanity: replay the wall rollout and make sure ant geoms touched the wall block
    block_1_0 and the torso never crossed its face (x = -2)."""
    data = mujoco.MjData(model)
    set_state(model, data, np.array(fx["qpos0"]), np.array(fx["qvel0"]))
    wall = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "block_1_0")
    touched = 0
    for ctrl in fx["ctrl"]:
        data.ctrl[:] = ctrl
        for _ in range(ANT_FRAME_SKIP):
            mujoco.mj_step(model, data)
            touched += any(wall in (c.geom1, c.geom2) for c in data.contact[: data.ncon])
    assert touched > 0, "the ant never touched the wall"
    assert min(q[0] for q in fx["qpos"]) > -2.0 + 0.25, "torso crossed the wall face"
    assert np.array_equal(data.qpos, np.array(fx["qpos"][-1])), "replay is not deterministic"


# --------------------------------------------------------------------------------------
# 7. Main
# --------------------------------------------------------------------------------------

def main():
    os.makedirs(OUT_DIR, exist_ok=True)
    fixtures = {}
    for name, env_id, asset, scale in LOCOMOTION:
        fixtures[name] = record_locomotion(name, env_id, asset, scale)
    fixtures.update(record_maze2d())
    fixtures.update(record_antmaze())
    fixtures.update(record_hiro_antmaze())
    for name, fx in fixtures.items():
        write_json(name, fx)
        summarise(name, fx)
    print(f"[fixtures] wrote {len(fixtures)} fixtures to {os.path.relpath(OUT_DIR, ROOT)}/")
    for name, steps, term_at, rsum in SUMMARY:
        t = f"terminated at step {term_at}" if term_at else "no termination"
        print(f"  {name:22s} T={steps:3d}  {t:26s} sum(reward)={rsum:.6g}")


if __name__ == "__main__":
    main()
