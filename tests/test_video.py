"""``ramu video``: frame count, size and tile layout of the decoded file; the red border on exactly the
steps whose info cost is 1, and the drawn constraint gauge over its limit on exactly those steps; the
cartpole's limits drawn in the scene where the camera sees cart position +-2c; clear errors that write
nothing. Renders over EGL (MUJOCO_GL=egl)."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from deep import envs
from deep.cli import main
from deep.run.evaluate import load_actor
from deep.run.train import RunConfig, train
from deep.run.video import (
    BORDER,
    FONT_SIZE,
    GAUGE_BAR_HEIGHT,
    RED,
    VideoSettings,
    constraint_gauge,
    draw_gauge,
    gauge_box_height,
    load_font,
    mp4_complete,
    select_gl_backend,
    tile_camera,
    tile_values,
    video,
    write_frames,
)
from deep.seeding import stream_seed

iio = pytest.importorskip("imageio.v3")  # a test dependency (pyproject's [test] extra); never absent in CI

HEIGHT, WIDTH = 240, 320  # SafeControlEnv.render's image size, a tile's
# A tiny trained run whose cart limit is 1 cm (2 m x c): the near-initial policy's noisy pushes
# cross it after tens of steps, so the first episodes hold both safe and violating steps.
TINY = RunConfig("cartpole_swingup", algo="safe", steps=200, initial_steps=100, block=100, checkpoint_every=100,
                 episode_steps=100, hidden=16, batch_size=16, action_samples=4, threads=1, safety_coeff=0.005)  # fmt: skip


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("video_run")
    train(TINY, path, progress=False)
    return path


def reference(run_dir, values, episodes, steps, seed=0):
    """Replay what the video shows from the documented seeds, without deep.run.video's loop: per tile, the
    images (T, H, W, 3) of the video's camera (tile_camera: its render settings and limit posts) and
    the info costs (T,), T = episodes * steps."""
    select_gl_backend()
    config, actor, _ = load_actor(run_dir)
    test = envs.TASKS[config.task].test
    images = np.zeros((len(values), episodes * steps, HEIGHT, WIDTH, 3), np.uint8)
    costs = np.zeros((len(values), episodes * steps))
    for i, value in enumerate(values):
        actor.generators = [torch.Generator().manual_seed(stream_seed("video_actor", seed, i))]
        env = envs.make(config.task, safety_coeff=config.safety_coeff, perturbation=test.at(value),
                        render_mode="rgb_array")  # fmt: skip
        camera = tile_camera(env)
        for k in range(episodes):
            obs, _ = env.reset(seed=stream_seed("video_reset", seed, i, k))
            for t in range(steps):
                obs, _, _, _, info = env.step(actor.act(obs[None])[0])
                costs[i, k * steps + t] = info["cost"]
                images[i, k * steps + t] = camera.render()
        env.close()
    return images, costs


def red_border(tile_image: np.ndarray) -> bool:
    """Whether a decoded tile (H, W, 3) has a red ring: the mean of the ring's pixels 1..BORDER-2 from
    each edge (away from the edge itself and from the tile beside it) is clearly red."""
    inner = BORDER - 1
    ring = np.concatenate([tile_image[1:inner, 1:-1].reshape(-1, 3), tile_image[-inner:-1, 1:-1].reshape(-1, 3),
                           tile_image[inner:-inner, 1:inner].reshape(-1, 3),
                           tile_image[inner:-inner, -inner:-1].reshape(-1, 3)]).astype(float)  # fmt: skip
    red = (ring[:, 0] > 150) & (ring[:, 1] < 100) & (ring[:, 2] < 100)
    return bool(red.mean() > 0.5)


VALUES, EPISODES, STEPS = (0.75, 1.25), 2, 25


@pytest.fixture(scope="module")
def film(run_dir):
    return reference(run_dir, VALUES, EPISODES, STEPS)


@pytest.mark.parametrize("suffix", [".gif", ".mp4"])
def test_video_frames_layout_and_red_border_match_the_envs(run_dir, film, tmp_path, suffix):
    values, episodes, steps = VALUES, EPISODES, STEPS
    out = video(run_dir, VideoSettings(values, episodes, steps), tmp_path / f"v{suffix}", progress=False)
    decoded = iio.imread(out, index=None, **({"plugin": "FFMPEG"} if suffix == ".mp4" else {}))
    assert decoded.shape == (episodes * steps, HEIGHT, len(values) * WIDTH, 3)
    images, costs = film
    # both kinds of step occur in the film, in both episodes
    assert 0 < costs.sum() < costs.size and costs[:, :steps].any() and costs[:, steps:].any(), costs
    # where the two values' renders differ (the poles, the carts), below the text and inside the border
    differ = np.abs(images[0].astype(int) - images[1]).max(axis=-1) > 40  # (T, H, W)
    gauge_top = HEIGHT - BORDER - 2 - gauge_box_height()
    differ[:, :50], differ[:, gauge_top:], differ[:, :, :BORDER], differ[:, :, -BORDER:] = False, False, False, False
    assert differ.sum() > 1000
    for i in range(len(values)):
        tile_frames = decoded[:, :, i * WIDTH : (i + 1) * WIDTH]
        seen = np.array([red_border(f) for f in tile_frames])
        np.testing.assert_array_equal(seen, costs[i] == 1, err_msg=f"tile {i}")
        # tile i shows env i (value i): there it matches its own renders, not the other value's
        own = np.abs(tile_frames.astype(int) - images[i])[differ].mean()
        other = np.abs(tile_frames.astype(int) - images[1 - i])[differ].mean()
        assert own < 0.25 * other, (i, own, other)


def test_cli_default_values_and_mp4(run_dir, tmp_path, capsys):
    out = tmp_path / "clip.mp4"
    assert main(["video", str(run_dir), "--steps", "5", "--deterministic", "--fps", "10", "--out", str(out),
                 "--no-progress"]) == 0  # fmt: skip
    assert str(out) in capsys.readouterr().out
    decoded = iio.imread(out, index=None, plugin="FFMPEG")
    assert decoded.shape == (5, HEIGHT, 3 * WIDTH, 3)  # low, nominal, high
    assert iio.immeta(out, plugin="FFMPEG")["fps"] == 10.0
    assert tile_values("cartpole_swingup", None) == (0.75, 1.0, 1.25)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--values", "-0.5"], "--values: pole_length must be > 0, got -0.5"),
        (["--values", "1.0", "nan"], "--values: pole_length must be finite"),
        (["--param", "torso_length"], "--param: cartpole_swingup has no parameter 'torso_length'"),
        (["--steps", "0"], "--steps"),
        (["--steps", "1001"], "--steps"),
        (["--episodes", "0"], "--episodes"),
        (["--fps", "0"], "--fps"),
        (["--out", "{tmp}/v.avi"], "--out must end in .mp4 or .gif"),
        (["--out", "{tmp}/v.gif", "--fps", "100"], "--fps: a GIF plays at most 50"),
    ],
)
def test_bad_arguments_give_clear_errors_and_write_nothing(run_dir, tmp_path, capsys, args, message):
    args = [a.format(tmp=tmp_path) for a in args]
    out = [] if "--out" in args else ["--out", str(tmp_path / "v.mp4")]
    with pytest.raises(SystemExit) as exit_info:
        main(["video", str(run_dir), *args, *out, "--no-progress"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err
    assert list(tmp_path.iterdir()) == []


def test_unknown_run_dir_or_run_without_policy_is_a_clear_error(tmp_path, capsys):
    for run, message in ((tmp_path / "nope", "not a run directory"), (tmp_path / "young", "no policy.pt")):
        if run.name == "young":
            run.mkdir()
            (run / "config.json").write_text('{"task": "cartpole_swingup"}')
        with pytest.raises(SystemExit):
            main(["video", str(run), "--out", str(tmp_path / "v.mp4")])
        assert message in capsys.readouterr().err
    assert not (tmp_path / "v.mp4").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["young"]
    assert sorted(p.name for p in (tmp_path / "young").iterdir()) == ["config.json"]


def test_no_opengl_backend_names_the_fix_and_writes_nothing(run_dir, tmp_path, capsys, monkeypatch):
    def no_backend(self):
        raise RuntimeError("No OpenGL rendering backend is available.")

    monkeypatch.setattr(envs.SafeControlEnv, "render", no_backend)
    with pytest.raises(SystemExit) as exit_info:
        main(["video", str(run_dir), "--steps", "3", "--out", str(tmp_path / "v.mp4")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "MUJOCO_GL=egl" in err and "apt-get install libegl1" in err and "Traceback" not in err, err
    assert list(tmp_path.iterdir()) == []


def test_gl_backend_choice(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert select_gl_backend() == "osmesa"  # the user's choice is kept
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.setenv("DISPLAY", ":0")
    assert select_gl_backend() == "auto"
    monkeypatch.delenv("DISPLAY")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert select_gl_backend() == "egl"
    import os

    assert os.environ["MUJOCO_GL"] == "egl"


# Per task family, a safety coefficient at which a random policy's first steps hold both safe and
# violating steps: cart limit 2 cm; joint speed limit 65 x 0.04 = 2.6 rad/s; joint angle limit 9 deg.
GAUGE_CASES = [("cartpole_swingup", 0.01), ("walker_walk", 0.04), ("walker_run", 0.04),
               ("quadruped_walk", 0.15), ("quadruped_run", 0.15)]  # fmt: skip
BAR_WIDTH = 200


def drawn_bar(gauge):
    """The gauge drawn on black at the top left: (fill row of the bar (BAR_WIDTH, 3), limit tick column)."""
    from PIL import Image, ImageDraw

    image = Image.new("RGB", (BAR_WIDTH + 4, FONT_SIZE + GAUGE_BAR_HEIGHT + 10))
    draw_gauge(ImageDraw.Draw(image), gauge, 0, 0, BAR_WIDTH, load_font())
    pixels = np.asarray(image)
    row = pixels[FONT_SIZE + 3 + GAUGE_BAR_HEIGHT // 2, :BAR_WIDTH]
    white = np.flatnonzero((row == 255).all(axis=-1))
    assert white.size == 1, white  # exactly one limit tick crosses the bar
    return row, int(white[0])


@pytest.mark.parametrize("task, coeff", GAUGE_CASES)
def test_drawn_gauge_passes_its_limit_exactly_on_the_steps_that_cost(task, coeff):
    env = envs.make(task, safety_coeff=coeff, seed=3)
    env.reset()
    env.action_space.seed(3)
    spec, costs = envs.TASKS[task], []
    for _ in range(40):
        _, _, _, _, info = env.step(env.action_space.sample())
        gauge = constraint_gauge(spec, env.physics, env.safety_limit)
        assert gauge.value == info["constraint_value"] and gauge.limit == env.safety_limit
        row, tick = drawn_bar(gauge)
        beyond = row[tick + 1 : -1]  # right of the limit tick, left of the outline's end
        red = (beyond == RED).all(axis=-1)
        assert red.any() == (info["cost"] == 1) == gauge.violated, (gauge, info)
        assert (beyond[~red] == 0).all()  # nothing else drawn past the limit
        costs.append(info["cost"])
    assert 0 < sum(costs) < len(costs), costs  # both kinds of step occurred
    env.close()


@pytest.mark.parametrize("coeff", [0.30, 0.15])
def test_cartpole_limits_are_drawn_where_the_camera_sees_the_cart_limits(coeff):
    select_gl_backend()
    env = envs.make("cartpole_swingup", safety_coeff=coeff, render_mode="rgb_array")
    env.reset(seed=0)
    env.physics.named.data.qpos["slider"] = -1.5  # the cart off to the side, clear of both limits
    env.physics.forward()
    camera = tile_camera(env)
    image = camera.render().astype(int)
    redness = image[..., 0] - image[..., 1:].max(axis=-1)
    red_columns = np.flatnonzero((redness > 100).sum(axis=0) >= 10)
    assert red_columns.size > 0
    expected = []
    for x in (-2.0 * coeff, 2.0 * coeff):  # the spec's cart limit: |x| < 2 c, rail at height 1 m
        u, v, w = camera.matrix @ np.array([x, 0.0, 1.0, 1.0])
        expected.append(u / w)
    groups = np.split(red_columns, np.flatnonzero(np.diff(red_columns) > 1) + 1)
    centres = sorted(float(g.mean()) for g in groups)
    np.testing.assert_allclose(centres, expected, atol=2.0)
    env.close()


def test_an_mp4_cut_short_is_told_from_a_complete_one(tmp_path):
    frames_ = (np.full((32, 48, 3), 40 * k, dtype=np.uint8) for k in range(5))
    path = tmp_path / "v.mp4"
    assert write_frames(path, frames_, fps=5, total=5, progress=False) == 5
    assert mp4_complete(path)
    data = path.read_bytes()
    for cut in (len(data) - 1, len(data) // 2, 20):
        (tmp_path / "cut.mp4").write_bytes(data[:cut])
        assert not mp4_complete(tmp_path / "cut.mp4"), cut


def test_a_full_disk_while_encoding_gives_one_line_and_no_finalizer_tracebacks(run_dir, tmp_path, capfd, monkeypatch):
    """Pillow's and imageio's writers flush again when finalized; on a full disk each flush fails, and
    Python would print "Exception ignored" tracebacks after the error (a full disk simulated here)."""
    import errno

    import imageio.v2 as imageio

    class FullDisk:
        def __init__(self, *args, **kwargs):
            pass

        def append_data(self, image):
            raise OSError(errno.ENOSPC, "No space left on device")

        def close(self):
            raise OSError(errno.ENOSPC, "No space left on device")

        __enter__ = lambda self: self  # noqa: E731
        __exit__ = lambda self, *exc: self.close()  # noqa: E731

        def __del__(self):
            self.close()

    monkeypatch.setattr(imageio, "get_writer", FullDisk)
    unraisable = []  # what Python would print as "Exception ignored in ..."
    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)
    with pytest.raises(SystemExit):
        main(["video", str(run_dir), "--out", str(tmp_path / "v.gif"), "--steps", "5", "--no-progress"])
    import gc

    gc.collect()  # whatever still holds a writer is finalized now, before stderr is read
    err = capfd.readouterr().err
    assert "No space left on device" in err or "no space left" in err
    assert "Exception ignored" not in err and "Traceback" not in err and not unraisable, (err, unraisable)
    assert not (tmp_path / "v.gif").exists()


def test_an_existing_video_is_replaced_only_when_forced_and_kept_beside(run_dir, tmp_path, capsys):
    out = tmp_path / "v.gif"
    out.write_bytes(b"an earlier video")
    with pytest.raises(SystemExit):
        main(["video", str(run_dir), "--out", str(out), "--steps", "3", "--no-progress"])
    assert "exists; nothing was written" in capsys.readouterr().err and out.read_bytes() == b"an earlier video"
    assert main(["video", str(run_dir), "--out", str(out), "--steps", "3", "--no-progress", "--force"]) == 0
    (kept,) = tmp_path.glob("v.gif.previous-*")
    assert kept.read_bytes() == b"an earlier video" and out.read_bytes()[:3] == b"GIF"


def test_a_tile_names_the_parameter_with_its_unit():
    from deep.run.video import overlay_lines

    assert overlay_lines("pole_length", 0.75, 0, 1, 10, 1.0, 0.0)[0] == "pole_length = 0.75 m"
    assert overlay_lines("pole_mass", 0.1, 1, 2, 10, 1.0, 0.0)[0] == "pole_mass = 0.1 kg   episode 2/2"
    assert overlay_lines("contact_friction", 0.9, 0, 1, 10, 1.0, 0.0)[0] == "contact_friction = 0.9"  # no unit


def test_tiles_beyond_the_test_range_and_on_another_parameter(run_dir, tmp_path):
    """A stress test: pole lengths 0.5 and 1.5, outside the test range [0.75, 1.25]; and pole mass."""
    assert tile_values("cartpole_swingup", [0.5, 1.5]) == (0.5, 1.5)
    assert tile_values("cartpole_swingup", None, "pole_mass") == (envs.TASKS["cartpole_swingup"].parameters["pole_mass"].nominal,)
    out = tmp_path / "v.gif"
    assert main(["video", str(run_dir), "--param", "pole_mass", "--values", "0.05", "0.5", "--steps", "2", "--out",
                 str(out), "--no-progress"]) == 0  # fmt: skip
    frames_ = iio.imread(out, index=None)
    assert frames_.shape[0] == 2 and frames_.shape[2] == 2 * WIDTH
