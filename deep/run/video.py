"""``ramu video RUN_DIR``: the trained agent acting in test environments of its task, as a video.

The policy in RUN_DIR/policy.pt (the agent only, never an adversary) runs in one test environment per
perturbation value (default: the ends and the nominal value of the task's test range); their frames
are tiled side by side, left to right in the order of ``--values``. Each tile is labelled with the
parameter value and a running overlay of the episode's step, cumulative reward and cumulative cost,
and gets a red border on every step whose ``info["cost"]`` is 1 (the constraint is violated). A gauge
at the bottom of each tile shows why: the constrained quantity (cartpole: |cart position|; walker: the
fastest actuated joint's |speed|; quadruped: the most bent hip/knee's |angle|) as a bar against a tick
at the task's limit at the run's safety coefficient; the bar passes the tick, in red, exactly on the
steps with the red border. Cartpole also shows the limits in the scene: red posts across the rail at
cart position +-limit (the cart's centre must stay strictly between them).

Frame f of episode k shows every tile's state after its step f + 1 (no frame of the reset state), so
a video holds ``episodes * steps`` frames; tile i is the env's camera 0 at 240 x 320 (height x width)
at columns [320 i, 320 (i + 1)), rendered with RENDER_QUALITY (no multisampling, smaller shadow map:
several times faster in software OpenGL, benchmarks/README.md "Video rendering"). Episode k of tile i is reset with seed
``stream_seed("video_reset", seed, i, k)`` (deep/seeding.py); each tile's actor draws its action
noise from its own generator, ``stream_seed("video_actor", seed, i)`` (unused with ``--deterministic``).

Output: ``.mp4`` (H.264, through imageio-ffmpeg, which ships its own ffmpeg) or ``.gif`` (Pillow, the
fallback without ffmpeg; GIF frames last a whole number of centiseconds, so at most 50 fps), written
atomically. Rendering is headless: without a display and without MUJOCO_GL, MuJoCo renders over EGL.
"""

from __future__ import annotations

import argparse
import copy
import errno
import gc
import importlib
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deep import envs
from deep.envs.env import constraint_cost
from deep.io import NEARLY_FULL, atomic_write, free_bytes, utc
from deep.run import rundir
from deep.seeding import stream_seed

BORDER = 6  # width in pixels of the red border of a violating step
RED = (255, 0, 0)
SAFE_GREEN = (60, 200, 90)
HEIGHT, WIDTH = 240, 320  # one tile: SafeControlEnv.render's size
GAUGE_SPAN = 1.5  # the gauge bar spans [0, 1.5 x limit], so the limit tick sits at two thirds
GAUGE_BAR_HEIGHT = 8
# model.vis settings of the tiles' offscreen rendering: a buffer of exactly one tile, no multisample
# anti-aliasing and a 1024-texel shadow map (MuJoCo's default: 4 samples, 2048) -- software OpenGL
# spends most of a frame on those two.
RENDER_QUALITY = {"offsamples": 0, "shadowsize": 1024}
# What the gauge calls each constraint's quantity, its unit, the factor from MuJoCo's unit to it and
# the decimals shown.
GAUGE_QUANTITY = {
    "slider_position": ("|cart position|", "m", 1.0, 2),
    "joint_velocity": ("|joint speed|", "rad/s", 1.0, 2),
    "joint_angle": ("|joint angle|", "deg", 180.0 / np.pi, 1),
}
RAIL_POST_HALF_SIZE = (0.012, 0.16, 0.2)  # m: a thin red slab across both rails, taller than the cart
FORMATS = (".mp4", ".gif")
GIF_MAX_FPS = 50.0
FONT_SIZE = 13
NO_GL_HINT = (
    "no OpenGL backend could render. Headless machines render over EGL: install libEGL and Mesa "
    "(Debian/Ubuntu: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri) and set MUJOCO_GL=egl "
    "(ramu video's choice when there is no display), or use MUJOCO_GL=osmesa (apt-get install libosmesa6)"
)


class RenderingError(ValueError):
    """No OpenGL backend could render (a ValueError, so the CLI prints it as a one-line error)."""


@dataclass(frozen=True)
class VideoSettings:
    """What to film: perturbation values (None: the test range's low, nominal and high value),
    episodes per value, steps per episode, the seed of episodes and action noise, mean actions, fps
    (None: the task's control rate, at most 50 for a GIF)."""

    values: tuple[float, ...] | None = None
    episodes: int = 1
    steps: int = envs.EPISODE_STEPS
    seed: int = 0
    deterministic: bool = False
    fps: float | None = None
    parameter: str | None = None  # None: the task's test parameter

    def validate(self) -> VideoSettings:
        if self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")
        if not 1 <= self.steps <= envs.EPISODE_STEPS:
            raise ValueError(f"--steps must lie in [1, {envs.EPISODE_STEPS}], got {self.steps}")
        if self.fps is not None and not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"--fps must be > 0, got {self.fps}")
        if self.values is not None and len(self.values) == 0:
            raise ValueError("--values needs at least one value")
        return self


# --- functional core -----------------------------------------------------------------------------
def tile_parameter(task: str, parameter: str | None) -> str:
    """The parameter the tiles perturb: ``parameter`` (one of the task's; ValueError naming --param
    otherwise) or the task's test parameter."""
    spec = envs.TASKS[task]
    if parameter is None:
        return spec.test.parameter
    if parameter not in spec.parameters:
        raise ValueError(f"--param: {task} has no parameter {parameter!r}; it has {', '.join(sorted(spec.parameters))}")
    return parameter


def tile_values(task: str, values: Sequence[float] | None, parameter: str | None = None) -> tuple[float, ...]:
    """The perturbation value of each tile: ``values``, any the parameter can physically take (inside
    the test range or beyond it: a stress test), or by default the test range's (low, nominal, high)
    for the test parameter and the nominal value for another. ValueError naming --values otherwise."""
    spec = envs.TASKS[task]
    name = tile_parameter(task, parameter)
    if values is None:
        return (spec.test.low, spec.test.nominal, spec.test.high) if name == spec.test.parameter else (
            spec.parameters[name].nominal,)  # fmt: skip
    return tuple(spec.parameters[name].check(v, "--values") for v in values)


def output_fps(settings: VideoSettings, control_fps: float, suffix: str) -> float:
    """Frames per second of the file: --fps, else the control rate (real time), capped for a GIF."""
    if suffix == ".gif":
        if settings.fps is not None and settings.fps > GIF_MAX_FPS:
            raise ValueError(f"--fps: a GIF plays at most {GIF_MAX_FPS:g} fps (20 ms frames), got "
                             f"{settings.fps:g}; use an .mp4 for more")  # fmt: skip
        return settings.fps or min(control_fps, GIF_MAX_FPS)
    return settings.fps or control_fps


def overlay_lines(parameter: str, value: float, episode: int, episodes: int, step: int, reward: float,
                  cost: float) -> list[str]:  # fmt: skip
    """The text of a tile: the parameter value (and episode), then step, cumulative reward and cost."""
    unit = envs.PARAMETER_UNITS.get(parameter)
    head = f"{parameter} = {value:g}{f' {unit}' if unit else ''}" + (f"   episode {episode + 1}/{episodes}" if episodes > 1 else "")
    return [head, f"step {step:4d}   reward {reward:7.1f}   cost {cost:4.0f}"]


@dataclass(frozen=True)
class Gauge:
    """One step's constrained quantity: max |physics.data.<field>[constrained entries]| (``value``,
    the env's info["constraint_value"]), the limit, and the joint reaching the max ("" when only one
    entry is constrained)."""

    constraint: str
    value: float
    limit: float
    joint: str

    @property
    def violated(self) -> bool:
        """Whether this step costs 1: the env's own rule (safe only strictly below the limit)."""
        return constraint_cost(self.value, self.limit) == 1.0

    def text(self) -> str:
        """E.g. "|joint speed| 17.30 rad/s (limit 16.25) right_knee", in the quantity's display unit;
        the joint is named where several are constrained."""
        name, unit, scale, digits = GAUGE_QUANTITY.get(self.constraint, (self.constraint, "", 1.0, 2))
        joint = f"  {self.joint}" if self.joint else ""
        return f"{name} {self.value * scale:.{digits}f} {unit} (limit {self.limit * scale:.{digits}f}){joint}"


def joint_of(model, field: str, index: int) -> str:
    """The name of the joint owning entry ``index`` of data.qpos (field "qpos") or data.qvel ("qvel")."""
    if field == "qpos":
        joint = int(np.flatnonzero(np.asarray(model.jnt_qposadr) <= index)[-1])
    else:
        joint = int(model.dof_jntid[index])
    return model.id2name(joint, "joint")


def constraint_gauge(spec, physics, limit: float) -> Gauge:
    """The gauge of the current state: the task's Constraint (deep.envs.tasks: field, entries) read
    from ``physics``, against ``limit`` (the env's ``safety_limit``)."""
    constraint = spec.constraint
    indices = constraint.indices(physics.model)
    values = np.abs(getattr(physics.data, constraint.field)[indices])
    worst = int(np.argmax(values))
    joint = joint_of(physics.model, constraint.field, int(indices[worst])) if len(indices) > 1 else ""
    return Gauge(constraint.name, float(values[worst]), float(limit), joint)


def gauge_columns(gauge: Gauge, width: int) -> tuple[int, int]:
    """(limit tick column, fill length) in pixels of a gauge bar ``width`` wide spanning [0, GAUGE_SPAN x
    limit]. The fill is kept at least one column short of the tick on a safe step and at least one past
    it on a violating one, so that the picture never contradicts the cost at pixel resolution."""
    if width < 3:
        raise ValueError(f"width must be >= 3 pixels, got {width}")
    tick = round((width - 1) / GAUGE_SPAN)
    ratio = gauge.value / gauge.limit if gauge.limit > 0 else np.inf
    fill = int(round(min(ratio / GAUGE_SPAN, 1.0) * (width - 1)))
    fill = max(fill, tick + 1) if gauge.violated else min(fill, tick - 1)
    return tick, fill


def draw_gauge(draw, gauge: Gauge, left: int, top: int, width: int, font) -> None:
    """Draw ``gauge`` on a PIL ImageDraw: its text, and below it the bar (outline, a fill green when
    safe and red when violated, a white tick at the limit) ``width`` pixels wide."""
    draw.text((left, top), gauge.text(), fill=(255, 255, 255), font=font)
    y0 = top + FONT_SIZE + 3
    y1 = y0 + GAUGE_BAR_HEIGHT - 1
    tick, fill = gauge_columns(gauge, width)
    draw.rectangle((left, y0, left + width - 1, y1), outline=(150, 150, 150))
    if fill > 0:
        draw.rectangle((left, y0 + 1, left + fill - 1, y1 - 1), fill=RED if gauge.violated else SAFE_GREEN)
    draw.line((left + tick, y0 - 2, left + tick, y1 + 2), fill=(255, 255, 255), width=1)


def border_mask(height: int, width: int, border: int = BORDER) -> np.ndarray:
    """(height, width) bool: the ``border`` pixels nearest each edge."""
    mask = np.ones((height, width), dtype=bool)
    mask[border:-border, border:-border] = False
    return mask


def gauge_box_height() -> int:
    """Height in pixels of the darkened box holding the gauge at the bottom of a tile."""
    return FONT_SIZE + 3 + GAUGE_BAR_HEIGHT + 10


def decorate(frame: np.ndarray, lines: Sequence[str], gauge: Gauge | None, font) -> np.ndarray:
    """(H, W, 3) uint8 -> a labelled copy: ``lines`` in white on a darkened box at the top left, the
    gauge (if any) on a darkened box at the bottom, and a red border of BORDER pixels if the gauge is
    violated."""
    from PIL import Image, ImageDraw

    out = np.array(frame, dtype=np.uint8, copy=True)
    height, width = out.shape[:2]
    x0 = y0 = BORDER + 2
    x1 = width - BORDER - 2
    line_height = FONT_SIZE + 4
    boxes = [(y0, min(y0 + line_height * len(lines) + 6, height - BORDER))]
    if gauge is not None:
        boxes.append((height - BORDER - 2 - gauge_box_height(), height - BORDER - 2))
    for top, bottom in boxes:
        out[top:bottom, x0:x1] = (out[top:bottom, x0:x1] * 0.4).astype(np.uint8)
    image = Image.fromarray(out)
    draw = ImageDraw.Draw(image)
    for i, line in enumerate(lines):
        draw.text((x0 + 4, y0 + 3 + i * line_height), line, fill=(255, 255, 255), font=font)
    if gauge is not None:
        draw_gauge(draw, gauge, x0 + 4, boxes[1][0] + 3, x1 - x0 - 8, font)
    out = np.asarray(image).copy()
    if gauge is not None and gauge.violated:
        out[border_mask(height, width)] = RED
    return out


def tile(frames: Sequence[np.ndarray]) -> np.ndarray:
    """k frames (H, W, 3) -> one (H, k W, 3) frame, left to right."""
    return np.concatenate(frames, axis=1)


# --- rendering -----------------------------------------------------------------------------------
def select_gl_backend() -> str:
    """MuJoCo's OpenGL backend: MUJOCO_GL if set, the automatic choice (GLFW first) with a display,
    else EGL (sets MUJOCO_GL=egl in os.environ). dm_control reads MUJOCO_GL when first imported
    (``deep.envs`` imports it); if it chose automatically then, its backend module is imported again so
    that EGL takes effect (before any rendering context exists). Returns the backend's name."""
    environ = os.environ
    if environ.get("MUJOCO_GL") or environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY"):
        return environ.get("MUJOCO_GL", "auto")
    environ["MUJOCO_GL"] = "egl"
    module = sys.modules.get("dm_control._render")
    if module is not None and module.BACKEND != "egl":
        try:
            importlib.reload(module)
        except (ImportError, OSError, RuntimeError) as e:
            raise RenderingError(f"MUJOCO_GL=egl: {e}: {NO_GL_HINT}") from None
    return "egl"


def rendered(draw: Callable[[], np.ndarray]) -> np.ndarray:
    """draw() (an image); RenderingError naming the fix if no OpenGL backend can render."""
    try:
        return draw()
    except Exception as e:  # GLFW/EGL/OSMesa failures raise many types; all mean "cannot render"
        backend = os.environ.get("MUJOCO_GL", "auto")
        raise RenderingError(f"MUJOCO_GL={backend}: {type(e).__name__}: {e}; {NO_GL_HINT}") from None


def render(env) -> np.ndarray:
    """env.render() -> (240, 320, 3) uint8; RenderingError naming the fix if no backend can render."""
    return rendered(env.render)


def load_font():
    from PIL import ImageFont

    return ImageFont.load_default(size=FONT_SIZE)


def rail_posts(spec, physics, limit: float) -> list[np.ndarray]:
    """World positions (3,) of the cart's limits, the cart body's rest position +- ``limit`` along the
    slider's axis, for the slider constraint; no position for any other constraint."""
    if spec.constraint.name != "slider_position":
        return []
    rest = np.asarray(physics.named.model.body_pos["cart"], dtype=float)
    axis = np.asarray(physics.named.model.jnt_axis["slider"], dtype=float)
    return [rest - limit * axis, rest + limit * axis]


def add_posts(positions: Sequence[np.ndarray]) -> Callable:
    """A dm_control scene callback adding a red slab (RAIL_POST_HALF_SIZE) at each position to the
    scene that is about to be rendered (so MuJoCo lights and occludes it like the model's geoms)."""
    import mujoco

    size, rotation = np.array(RAIL_POST_HALF_SIZE), np.eye(3).ravel()
    rgba = np.array([1.0, 0.1, 0.1, 1.0], dtype=np.float32)

    def callback(physics, scene) -> None:
        for position in positions:
            if scene.ngeom >= scene.maxgeom:
                return
            scene.ngeom += 1  # first: scene.geoms lists only the geoms in use
            mujoco.mjv_initGeom(scene.geoms[scene.ngeom - 1], mujoco.mjtGeom.mjGEOM_BOX, size,
                                np.asarray(position, dtype=float), rotation, rgba)  # fmt: skip

    return callback


def tile_camera(env):
    """A dm_control Camera on the env's camera 0 at HEIGHT x WIDTH, reused for every frame of the tile,
    with RENDER_QUALITY set on the model's visual options before its rendering context exists, and the
    cart's limits drawn into the scene (cartpole)."""
    from dm_control.mujoco import engine

    physics = env.physics
    physics.model.vis.global_.offwidth, physics.model.vis.global_.offheight = WIDTH, HEIGHT
    for name, value in RENDER_QUALITY.items():
        setattr(physics.model.vis.quality, name, value)
    posts = rail_posts(env.task_spec, physics, env.safety_limit)
    return engine.Camera(physics, HEIGHT, WIDTH, camera_id=0, scene_callback=add_posts(posts) if posts else None)


class TileRenderer:
    """Renders one env's current state with a camera made once (the Physics, and so the camera, only
    changes when a reset swaps in another model)."""

    def __init__(self, env) -> None:
        self.env, self.physics, self.camera = env, None, None

    def __call__(self) -> np.ndarray:
        if self.physics is not self.env.physics:
            self.physics = self.env.physics
            self.camera = rendered(lambda: tile_camera(self.env))
        return rendered(self.camera.render)


def frames(config, actor, values: Sequence[float], settings: VideoSettings) -> Iterator[np.ndarray]:
    """The tiled frames (H, k W, 3) uint8, ``settings.episodes * settings.steps`` of them, of the
    RunConfig ``config``'s task with ``actor`` (deep.agent.actor.Actor, copied per tile) at ``values`` (k,)."""
    import torch  # torch-side imports here: the CLI builds this module's parser without torch

    from deep.agent.actor import single_threaded

    spec = envs.TASKS[config.task]
    parameter = tile_parameter(config.task, settings.parameter)
    font = load_font()
    tiles = []
    for i, value in enumerate(values):
        tile_actor = copy.copy(actor)  # shares the (read-only) policy snapshot, not the generator
        tile_actor.generators = [torch.Generator().manual_seed(stream_seed("video_actor", settings.seed, i))]
        env = envs.make(config.task, safety_coeff=config.safety_coeff, perturbation={parameter: value},
                        render_mode="rgb_array")  # fmt: skip
        tiles.append((env, tile_actor, TileRenderer(env)))
    try:
        for k in range(settings.episodes):
            observations = [env.reset(seed=stream_seed("video_reset", settings.seed, i, k))[0]
                            for i, (env, _, _) in enumerate(tiles)]  # fmt: skip
            totals = np.zeros((len(tiles), 2))  # cumulative reward, cost
            for t in range(settings.steps):
                images = []
                for i, (env, tile_actor, renderer) in enumerate(tiles):
                    with single_threaded():
                        action = tile_actor.act(observations[i][None], settings.deterministic)[0]
                    observations[i], reward, _, _, info = env.step(action)
                    totals[i] += reward, info["cost"]
                    lines = overlay_lines(parameter, values[i], k, settings.episodes, t + 1, *totals[i])
                    gauge = constraint_gauge(spec, env.physics, env.safety_limit)
                    images.append(decorate(renderer(), lines, gauge, font))
                yield tile(images)
    finally:
        for env, _, _ in tiles:
            env.close()


def ffmpeg_available() -> bool:
    """Whether imageio-ffmpeg and its ffmpeg executable are there (for .mp4)."""
    try:
        import imageio_ffmpeg

        imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        return False
    return True


def output_path(run_dir: Path, out: Path | None) -> Path:
    """--out, checked (.mp4 needs ffmpeg), or RUN_DIR/video.mp4 (video.gif without ffmpeg)."""
    if out is None:
        return Path(run_dir) / ("video.mp4" if ffmpeg_available() else "video.gif")
    out = Path(out)
    if out.suffix.lower() not in FORMATS:
        raise ValueError(f"--out must end in .mp4 or .gif, got {out}")
    if out.suffix.lower() == ".mp4" and not ffmpeg_available():
        raise ValueError(f"--out {out}: .mp4 needs ffmpeg: pip install imageio-ffmpeg, or write a .gif")
    return out


def write_frames(path: Path, images: Iterator[np.ndarray], fps: float, total: int, progress: bool) -> int:
    """Encode ``images`` into ``path`` (format from its suffix) atomically; returns the frame count."""
    import imageio.v2 as imageio
    from tqdm import tqdm

    suffix = path.suffix.lower()
    count = 0

    def write(tmp: Path) -> None:
        nonlocal count
        if suffix == ".mp4":
            writer = imageio.get_writer(tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264", quality=7,
                                        macro_block_size=16, pixelformat="yuv420p")  # fmt: skip
        else:  # Pillow; frames are quantized to 256 colours as they come (1 byte per pixel held)
            writer = imageio.get_writer(tmp, mode="I", duration=1000.0 / fps, loop=0, bits=8)
        failure = None
        try:
            with writer, tqdm(total=total, unit="frame", disable=not progress, dynamic_ncols=True) as bar:
                for image in images:
                    writer.append_data(image)
                    count += 1
                    bar.update(1)
        except OSError as e:  # a full disk: re-raised below, once the writer is gone
            failure = OSError(e.errno, e.strerror, str(tmp))
        if failure is not None:
            # The writer's file cannot be flushed: its finalizers would print "Exception ignored"
            # tracebacks after the one-line error. Finalize it here, with those reports silenced.
            hook, sys.unraisablehook = sys.unraisablehook, lambda unraisable: None
            try:
                del writer
                gc.collect()
            finally:
                sys.unraisablehook = hook
            raise failure
        if suffix == ".mp4" and not mp4_complete(tmp):  # ffmpeg reports a failed trailer only on its stderr
            raise OSError(errno.ENOSPC if free_bytes(tmp.parent) < NEARLY_FULL else errno.EIO,
                          "ffmpeg left the video incomplete", str(tmp))  # fmt: skip

    atomic_write(path, write, suffix=f".tmp{suffix}")
    return count


def mp4_complete(path: Path) -> bool:
    """Whether the MP4 file's top-level boxes (4-byte big-endian size, 4-byte type) run exactly to its
    end and include the index ("moov") that ffmpeg writes last: a write cut short fails one of these."""
    data, position, types = Path(path).read_bytes(), 0, set()
    while position + 8 <= len(data):
        size, kind = int.from_bytes(data[position:position + 4], "big"), data[position + 4:position + 8]
        if size == 1 and position + 16 <= len(data):  # a 64-bit size follows the type
            size = int.from_bytes(data[position + 8:position + 16], "big")
        if size < 8:
            return False
        types.add(kind)
        position += size
    return position == len(data) and b"moov" in types


def video(run_dir: Path, settings: VideoSettings, out: Path | None = None, progress: bool = True,
          force: bool = False) -> Path:  # fmt: skip
    """Film the run's policy (see the module docstring); returns the file written. Every check (run
    directory, values, output format, rendering) happens before anything is written. An existing
    video at ``out`` is refused unless ``force``, which keeps it beside the new one (NAME.previous-UTC)."""
    from deep.run.evaluate import load_actor  # deferred: torch import

    settings.validate()
    config, actor, _ = load_actor(Path(run_dir))
    values = tile_values(config.task, settings.values, settings.parameter)
    out = output_path(run_dir, out)
    refuse_existing(out, force)
    select_gl_backend()
    probe = envs.make(config.task, render_mode="rgb_array")
    probe.reset(seed=0)
    render(probe)
    fps = output_fps(settings, probe.metadata["render_fps"], out.suffix.lower())
    probe.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    with rundir.exclusive([rundir.writer_directory(run_dir, out.parent)], "ramu video"):
        refuse_existing(out, force)  # again, now under the lock
        images = frames(config, actor, values, settings)
        if force:  # moved aside only now: every check has passed
            rundir.keep_previous([out], utc(time.time()))
        write_frames(out, images, fps, settings.episodes * settings.steps, progress)
    return out


def refuse_existing(out: Path, force: bool) -> None:
    """Refuse to replace an existing video unless ``force`` (its suffix is checked: never a run's own file)."""
    if out.exists() and not force:
        raise ValueError(f"--out {out} exists; nothing was written: --force replaces it (keeping the old one "
                         f"beside it as {out.name}.previous-UTC) or give another --out")  # fmt: skip


# --- command line --------------------------------------------------------------------------------
def run_command(args: argparse.Namespace) -> int:
    """Handler of ``ramu video``."""
    settings = VideoSettings(tuple(args.values) if args.values else None, args.episodes, args.steps, args.seed,
                             args.deterministic, args.fps, args.param)  # fmt: skip
    print(f"video: {video(args.run_dir, settings, args.out, progress=not args.no_progress, force=args.force)}")
    return 0


def add_subcommands(subparsers) -> None:
    """Add ``video`` to the ``ramu`` CLI's subparsers (handler in ``func``)."""
    parser = subparsers.add_parser("video", help="render the trained agent in test environments of its task")
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--values", type=float, nargs="+", default=None,
                        help="perturbation values, one tile each, within the test range or beyond it (default: "
                             "the test range's ends and nominal; another --param: its nominal)")  # fmt: skip
    parser.add_argument("--param", default=None,
                        help="the task parameter the tiles perturb (default: its test parameter, e.g. pole_length)")
    parser.add_argument("--episodes", type=int, default=1, help="episodes per value, one after the other")
    parser.add_argument("--steps", type=int, default=envs.EPISODE_STEPS, help="steps per episode (<= 1000)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the episodes and the action noise")
    parser.add_argument("--deterministic", action="store_true", help="mean action instead of sampling")
    parser.add_argument("--fps", type=float, default=None, help="frames per second (default: real time)")
    parser.add_argument("--out", type=Path, default=None, help="FILE.mp4 or FILE.gif (default RUN_DIR/video.mp4)")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing --out, keeping the old one beside it (NAME.previous-UTC)")
    parser.add_argument("--no-progress", action="store_true")
    parser.set_defaults(func=run_command)
