"""Video frames (``render_mode="rgb_array"``) and the registered gymnasium id ``cw_marl/ChaseOrWait-v1``."""

from __future__ import annotations

import subprocess
import sys

import gymnasium
import numpy as np
import pytest

from cw_marl.envs.gym_env import ChaseOrWaitGymEnv
from cw_marl.envs.pettingzoo_env import ChaseOrWaitEnv
from cw_marl.viz.episode_recording import ACTIVE, FLEET_COLOURS, IDLE

EDGES = [(0, 1, 1), (1, 2, 2), (2, 3, 3), (0, 3, 1), (0, 2, 2), (3, 4, 2), (4, 5, 1)]


def _rgb(rgba: int) -> np.ndarray:
    return np.array([rgba >> 24 & 0xFF, rgba >> 16 & 0xFF, rgba >> 8 & 0xFF])


def _episode_frames(env, slots: int, seed: int = 0) -> list[np.ndarray]:
    env.reset(seed=seed)
    env.action_space.seed(seed)
    frames = [env.render()]
    for _ in range(slots):
        env.step(env.action_space.sample())
        frames.append(env.render())
    return frames


def _user_pixels(env) -> np.ndarray:
    """``[N, 2]`` (row, column) of each user's centre in a frame, from the figure's own transform."""
    drawer = env.pettingzoo_env._drawer
    ax = drawer.users.axes
    xy = ax.transData.transform(drawer.xy)
    height = drawer.canvas.get_width_height()[1]
    return np.stack([height - xy[:, 1], xy[:, 0]], axis=1).round().astype(int)


@pytest.mark.slow  # 10-20 s each here: in make test, not in make test-fast
@pytest.mark.parametrize("world", [dict(topology="ring", n_users=8),
                                   dict(topology="graph", edges=EDGES)])
def test_an_episode_renders_to_frames_that_show_the_users_and_change(world):
    env = ChaseOrWaitGymEnv(**world, render_mode="rgb_array", max_slots=40)
    frames = _episode_frames(env, 40)
    first = frames[0]
    assert first.dtype == np.uint8 and first.ndim == 3 and first.shape[2] == 3
    assert all(f.shape == first.shape for f in frames)
    for f in frames:  # not blank: many colours, not one flat value
        assert len(np.unique(f.reshape(-1, 3), axis=0)) > 20 and f.std() > 10
    changed = sum(not np.array_equal(a, b) for a, b in zip(frames, frames[1:], strict=False))
    assert changed == len(frames) - 1  # the slot counter alone changes every frame
    # each user's pixel has the colour of its hidden state now (the UAV is drawn above its user)
    core = env.pettingzoo_env.core
    frame = env.render()
    for j, (r, c) in enumerate(_user_pixels(env)):
        want = _rgb(ACTIVE if core.user_state[0, j] == 1 else IDLE)
        assert np.abs(frame[r, c].astype(int) - want).max() <= 8, (j, frame[r, c], want)


def test_a_fleet_frame_shows_every_uav():
    env = ChaseOrWaitEnv(topology="ring", n_users=8, n_uavs=3, render_mode="rgb_array", passive_users=False)
    env.reset(seed=1)
    frame = env.render()
    for m in range(3):
        colour = _rgb(FLEET_COLOURS[m])
        assert (np.abs(frame.astype(int) - colour).max(axis=2) <= 4).sum() > 30, f"UAV {m}'s colour is missing"
    env.close()


def test_ansi_and_human_renders_follow_the_render_api(capsys):
    env = ChaseOrWaitEnv(topology="ring", n_users=4, render_mode="human")
    env.reset(seed=0)
    assert env.render() is None
    assert "slot    0" in capsys.readouterr().out
    env.step({"uav_0": 1})
    assert "return" in capsys.readouterr().out


def test_record_video_writes_an_mp4_of_the_episode(tmp_path):
    imageio = pytest.importorskip("imageio.v3")
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo

    env = RecordVideo(ChaseOrWaitGymEnv(topology="ring", n_users=6, render_mode="rgb_array", max_slots=30),
                      str(tmp_path / "videos"), episode_trigger=lambda e: True, disable_logger=True)
    env.reset(seed=0)
    done = False
    while not done:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        done = term or trunc
    env.close()
    (video,) = (tmp_path / "videos").glob("*.mp4")
    frames = imageio.imread(video, plugin="pyav") if _has_pyav() else imageio.imread(video)
    assert len(frames) == 31  # the reset frame and one per slot
    assert frames[0].std() > 10


def _has_pyav() -> bool:
    try:
        import av  # noqa: F401
    except ImportError:
        return False
    return True


def test_the_torchrl_env_renders_through_pixel_render_transform():
    import torch
    from torchrl.record import PixelRenderTransform

    from cw_marl.envs.torchrl_env import ChaseOrWaitTorchEnv

    env = ChaseOrWaitTorchEnv(batch_size=3, topology="ring", n_users=5, seed=0)
    env = env.append_transform(PixelRenderTransform(preproc=lambda x: x.copy()))

    def stay(td):
        td["uav", "action"] = torch.from_numpy(env.base_env.core.position.copy())
        return td

    rollout = env.rollout(4, stay)
    pixels = np.asarray(rollout.get(("next", "pixels")).tolist())  # [copies, time, H, W, 3]: copy 0's frame
    assert pixels.shape[:2] == (3, 4) and pixels.shape[-1] == 3 and pixels.dtype == np.uint8
    assert not np.array_equal(pixels[0, 0], pixels[0, -1]) and pixels[0, -1].std() > 10
    with pytest.raises(ValueError, match="copy must be an integer in"):
        env.base_env.render(copy=3)


def test_bad_render_input_is_refused():
    with pytest.raises(ValueError, match="render_mode must be None, 'ansi', 'human' or 'rgb_array'"):
        ChaseOrWaitGymEnv(render_mode="video")
    from cw_marl.model.config import make_world
    from cw_marl.viz.frames import FrameDrawer

    with pytest.raises(ValueError, match="render_size must be two integers"):
        FrameDrawer(make_world("ring", 4), size=(10, 10))


# ------------------------------------------------------------------ gymnasium.make


def _python(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd="/")
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def test_gymnasium_make_finds_the_id_without_an_import_of_cw_marl():
    out = _python(
        "import sys, gymnasium\n"
        "from gymnasium.utils.env_checker import check_env\n"
        "assert 'cw_marl' not in sys.modules\n"
        "env = gymnasium.make('cw_marl:cw_marl/ChaseOrWait-v1', topology='ring', n_users=6,"
        " render_mode='rgb_array')\n"
        "check_env(env.unwrapped)\n"
        "print(env.spec.id, type(env.unwrapped).__name__)\n")
    assert out.splitlines()[-1].split() == ["cw_marl/ChaseOrWait-v1", "ChaseOrWaitGymEnv"]


def test_importing_cw_marl_registers_the_id_whenever_gymnasium_loads():
    out = _python(
        "import sys, cw_marl\n"
        "assert 'gymnasium' not in sys.modules  # cw_marl alone does not import gymnasium\n"
        "import gymnasium\n"
        "env = gymnasium.make('cw_marl/ChaseOrWait-v1', topology='line', n_users=4)\n"
        "print(env.reset(seed=0)[0]['action_mask'].tolist())\n")
    assert out.strip() == "[1, 1, 0]"  # at the line's end user 0: stay or its one neighbour


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_make_vec_steps_copies_of_the_registered_env(mode):
    import cw_marl  # noqa: F401

    envs = gymnasium.make_vec("cw_marl/ChaseOrWait-v1", num_envs=3, vectorization_mode=mode, topology="ring",
                              n_users=5)
    obs, _ = envs.reset(seed=[0, 1, 2])
    assert obs["observation"].shape[0] == 3
    total = np.zeros(3)
    for _ in range(50):
        obs, reward, term, trunc, _ = envs.step(envs.action_space.sample())
        total += reward
    envs.close()
    assert total.shape == (3,) and (total >= 0).all()
    # the same seeds give the same episode as three single envs
    singles = []
    for s in range(3):
        env = gymnasium.make("cw_marl/ChaseOrWait-v1", topology="ring", n_users=5)
        singles.append(env.reset(seed=s)[0]["observation"])
    envs = gymnasium.make_vec("cw_marl/ChaseOrWait-v1", num_envs=3, vectorization_mode=mode, topology="ring",
                              n_users=5)
    np.testing.assert_array_equal(envs.reset(seed=[0, 1, 2])[0]["observation"], np.stack(singles))
    envs.close()


def test_the_pettingzoo_env_has_its_module_form():
    from pettingzoo.test import parallel_api_test

    from cw_marl.envs import chase_or_wait_v1

    env = chase_or_wait_v1.parallel_env(topology="ring", n_users=4)
    assert env.metadata["name"] == "chase_or_wait_v1"
    parallel_api_test(env, num_cycles=50)
    assert chase_or_wait_v1.raw_env is ChaseOrWaitEnv
    aec = chase_or_wait_v1.env(topology="ring", n_users=4, passive_users=False)
    aec.reset(seed=0)
    assert aec.possible_agents == ["uav_0"] and aec.agent_selection == "uav_0"


# ------------------------------------------------------------------ cw-marl render


def test_render_writes_a_frame_and_a_video_of_the_inspected_episode(capsys, tmp_path):
    import json

    from helpers import run

    edges = tmp_path / "g.csv"
    edges.write_text("\n".join(",".join(map(str, e)) for e in EDGES) + "\n")
    flags = ["--policy", "myopic", "--topology", "graph", "--edges", str(edges)]
    rc, out, _ = run(capsys, "render", *flags, "--slot", "7", "--out", str(tmp_path / "f.png"), "--json")
    assert rc == 0 and json.loads(out)["slots"] == 8
    import matplotlib.image

    png = matplotlib.image.imread(tmp_path / "f.png")
    env = ChaseOrWaitGymEnv(topology="graph", edges=EDGES, render_mode="rgb_array")
    env.reset(seed=0)
    assert png.shape[:2] == env.render().shape[:2] and png.std() > 0.05
    pytest.importorskip("imageio")
    rc, out, _ = run(capsys, "render", *flags, "--slots", "12", "--out", str(tmp_path / "e.mp4"), "--json")
    assert rc == 0 and (tmp_path / "e.mp4").stat().st_size > 1000
    rc, _, err = run(capsys, "render", *flags, "--out", str(tmp_path / "e.avi"))
    assert rc == 2 and "--out must end in .mp4, .gif, .png" in err
    rc, _, err = run(capsys, "render", *flags, "--slots", "5", "--slot", "9", "--out", str(tmp_path / "f.png"))
    assert rc == 2 and "slot" in err
