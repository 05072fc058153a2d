"""Headless rendering of the plant: PNG snapshots (top-down and perspective) and videos (MP4 or GIF).

Requires: an OpenGL backend MuJoCo can use off-screen. On these machines that is EGL (``MUJOCO_GL=egl``).
``MUJOCO_GL`` is honoured when set; when it is unset on a Linux host without a display the renderer makes an
EGL context itself, so neither the CLI nor a test has to set the variable before mujoco is first imported
(mujoco reads it only at import).
Provides: ``Renderer`` (one off-screen context for a ``PlantSim``), ``render_snapshot``, ``Recorder`` (frames
on simulated time, streamed to MP4 through imageio-ffmpeg or collected for a GIF) and ``render_main``, the
entry point of ``microfab render SCENARIO --out DIR [--seconds S]``.

Robots, machines, stations and walls are coloured per id (``plant.scene.entity_rgba``) and labelled with their
ids (MuJoCo site labels).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Literal, Protocol

import mujoco
import numpy as np

from fabcore.errors import MicrofabError, PlantError, ScenarioError
from fabcore.scenario import Scenario, load_scenario
from plant.scene import VISUAL_GROUP
from plant.sim import PlantSim

View = Literal["top", "perspective"]
VIEWS: tuple[View, ...] = ("top", "perspective")


@dataclass(frozen=True, kw_only=True)
class RenderParams:
    """Appearance of renders.

    Provides: ``labels`` (draw entity ids), ``top_margin`` (extra view around the floor in the top view),
    ``shadows``.
    """

    labels: bool = True
    top_margin: float = 1.06
    shadows: bool = False


class _GLContext(Protocol):
    def make_current(self) -> None: ...
    def free(self) -> None: ...


def _make_gl_context(width: int, height: int) -> _GLContext:
    """An off-screen GL context: the backend named by MUJOCO_GL (egl, osmesa, glfw), EGL when it is unset on a
    Linux host without a display, otherwise the one mujoco picked at import."""
    backend = os.environ.get("MUJOCO_GL", "").strip().lower()
    if (
        not backend
        and sys.platform.startswith("linux")
        and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    ):
        backend = "egl"
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext
        else:
            GLContext = mujoco.GLContext
        context: _GLContext = GLContext(width, height)
        return context
    except Exception as err:  # ImportError, RuntimeError, OSError, or EGL errors, depending on the backend
        raise PlantError(
            f"cannot create an off-screen OpenGL context with MUJOCO_GL={backend or '(default)'} ({err}); "
            "on a headless Linux host set MUJOCO_GL=egl (GPU or Mesa EGL) or osmesa"
        ) from err


class Renderer:
    """One off-screen MuJoCo renderer bound to a simulator.

    Requires: ``width``/``height`` within the model's off-screen buffer (``SceneParams.offscreen_*_px``).
    Provides: ``render(view) -> np.ndarray`` (H x W x 3 uint8) of the simulator's current state; ``close()``.
    Raises: PlantError when no OpenGL context can be made or the size is too large.
    """

    def __init__(
        self, sim: PlantSim, *, width: int = 640, height: int = 480, params: RenderParams | None = None
    ) -> None:
        self.sim = sim
        self.params = params or RenderParams()
        m = sim.model
        if width <= 0 or height <= 0 or width > m.vis.global_.offwidth or height > m.vis.global_.offheight:
            raise PlantError(
                f"render size {width}x{height} must be positive and within the off-screen buffer "
                f"{m.vis.global_.offwidth}x{m.vis.global_.offheight}"
            )
        self._gl = _make_gl_context(width, height)
        try:
            self._gl.make_current()
            self._con = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_150)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        except Exception as err:  # mujoco raises plain Exception / FatalError from the GL layer
            self._gl.free()
            raise PlantError(f"cannot set up MuJoCo rendering ({err})") from err
        self._scene = mujoco.MjvScene(m, maxgeom=max(1000, 4 * m.ngeom + 100))
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), dtype=np.uint8)
        self._closed = False
        self.width, self.height = width, height
        self._cam = {v: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, v) for v in VIEWS}
        if min(self._cam.values()) < 0:
            raise PlantError("plant model lacks the 'top' and 'perspective' cameras")
        # Fit the orthographic top camera's vertical extent to the floor for this aspect ratio.
        floor = sim.scenario.floor
        aspect = width / height
        m.cam_fovy[self._cam["top"]] = self.params.top_margin * max(floor.height_m, floor.width_m / aspect)
        opt = mujoco.MjvOption()
        opt.geomgroup[VISUAL_GROUP] = 1
        opt.sitegroup[:] = 1
        if self.params.labels:
            opt.label = mujoco.mjtLabel.mjLABEL_SITE
        self._opt = opt
        self._site_names_visible()

    def _site_names_visible(self) -> None:
        # Only sites named exactly by an entity id carry labels; other sites are hidden (group 5).
        m = self.sim.model
        sc = self.sim.scenario
        ids = {*self.sim.robot_ids, *(w.id for w in sc.walls), *(x.id for x in sc.machines)}
        ids |= {x.id for x in sc.stations}
        for s in range(m.nsite):
            if mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SITE, s) not in ids:
                m.site_group[s] = 5
        self._opt.sitegroup[5] = 0

    def render(self, view: View = "top") -> np.ndarray:
        """An RGB frame of the current state seen from ``view``."""
        if view not in self._cam:
            raise PlantError(f"unknown view {view!r} (views: {', '.join(VIEWS)})")
        # NOTE: refresh kinematics so that moved pallets (mocap) and the last integration step are drawn;
        # this does not change the next physics step.
        if self._closed:
            raise PlantError("render called after close")
        m, d = self.sim.model, self.sim.data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        cam.fixedcamid = self._cam[view]
        self._gl.make_current()
        mujoco.mjv_updateScene(m, d, self._opt, None, cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.params.shadows
        mujoco.mjr_render(self._rect, self._scene, self._con)
        mujoco.mjr_readPixels(self._rgb, None, self._rect, self._con)
        return np.flipud(self._rgb).copy()

    def close(self) -> None:
        """Free the GL context (idempotent)."""
        if not self._closed:
            self._closed = True
            self._con.free()
            self._gl.free()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def write_png(path: str | Path, frame: np.ndarray) -> Path:
    """Write an RGB frame as PNG; return the path. Raises PlantError if it cannot be written. (Pillow: part of the
    core install through matplotlib; videos need the ``[video]`` extra.)"""
    from PIL import Image

    p = Path(path)
    try:
        Image.fromarray(np.ascontiguousarray(frame, dtype=np.uint8)).save(p, format="PNG")
    except OSError as err:
        raise PlantError(f"cannot write {p}: {err}") from err
    return p


def render_snapshot(
    sim: PlantSim,
    path: str | Path,
    *,
    view: View = "top",
    width: int = 640,
    height: int = 480,
    params: RenderParams | None = None,
) -> Path:
    """Render the simulator's current state from ``view`` and write it as PNG to ``path``.

    Requires: an off-screen GL backend (``MUJOCO_GL=egl``). Provides: the written path.
    """
    with Renderer(sim, width=width, height=height, params=params) as r:
        return write_png(path, r.render(view))


class Recorder:
    """Frames of a run at ``fps`` of simulated time, written as MP4 (H.264, imageio-ffmpeg) or GIF.

    Requires: a path ending in ``.mp4`` or ``.gif``; even ``width`` and ``height`` for MP4 (multiples of 16
    avoid any rescaling).
    Provides: ``capture()`` (a frame now), ``maybe_capture()`` (a frame if the simulated time reached the next
    frame's time; call it after every ``sim.step``), ``frames``, ``close()`` (finishes the file; also on
    ``with`` exit).
    """

    def __init__(
        self,
        sim: PlantSim,
        path: str | Path,
        fps: float = 25.0,
        *,
        view: View = "top",
        width: int = 640,
        height: int = 480,
        params: RenderParams | None = None,
    ) -> None:
        try:
            import imageio.v2 as iio2
        except ImportError:
            raise PlantError("a video needs imageio: pip install 'microfab[video]'") from None

        self.sim = sim
        self.path = Path(path)
        self.view: View = view
        if not (math.isfinite(fps) and fps > 0):
            raise PlantError(f"fps={fps} must be positive")
        self.fps = fps
        suffix = self.path.suffix.lower()
        if suffix not in (".mp4", ".gif"):
            raise PlantError(f"video {self.path} must end in .mp4 or .gif")
        if suffix == ".mp4" and (width % 2 or height % 2):
            raise PlantError(f"MP4 needs an even width and height, not {width}x{height}")
        self._renderer = Renderer(sim, width=width, height=height, params=params)
        self._gif_frames: list[np.ndarray] | None = None
        self._writer = None
        if suffix == ".mp4":
            try:
                self._writer = iio2.get_writer(
                    self.path,
                    format="FFMPEG",
                    mode="I",
                    fps=fps,
                    codec="libx264",
                    quality=7,
                    macro_block_size=1,
                    pixelformat="yuv420p",
                    ffmpeg_log_level="error",
                )
            except (OSError, RuntimeError) as err:
                self._renderer.close()
                raise PlantError(f"cannot open video {self.path}: {err}") from err
        else:
            self._gif_frames = []
        self.frames = 0
        self._next_t_s = sim.time_s

    def capture(self, repeat: int = 1) -> None:
        """Append a frame of the current state (``repeat`` times: frame times that passed unseen)."""
        frame = self._renderer.render(self.view)
        for _ in range(repeat):
            if self._writer is not None:
                self._writer.append_data(frame)
            elif self._gif_frames is not None:
                self._gif_frames.append(frame)
        self.frames += repeat
        self._next_t_s += repeat / self.fps

    def maybe_capture(self) -> bool:
        """Capture if the simulated time has reached the next frame's time; say whether it did.

        Called less often than ``fps``, it repeats the frame for every frame time that passed, so that the
        video keeps simulated time.
        """
        due = math.floor((self.sim.time_s + 1e-9 - self._next_t_s) * self.fps) + 1
        if due <= 0:
            return False
        self.capture(due)
        return True

    def close(self) -> None:
        """Finish the video file."""
        try:
            if self._writer is not None:
                self._writer.close()
                self._writer = None
            elif self._gif_frames is not None:
                import imageio.v3 as iio

                if self._gif_frames:
                    iio.imwrite(
                        self.path,
                        np.stack(self._gif_frames),
                        extension=".gif",
                        duration=1000.0 / self.fps,
                        loop=0,
                    )
                self._gif_frames = None
        except OSError as err:
            raise PlantError(f"cannot write video {self.path}: {err}") from err
        finally:
            self._renderer.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


# Demo script ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class DemoScript:
    """The scripted commands of ``microfab render``.

    Every robot picks up its pallet at ``pick_at_s``, drives a gentle S-curve at ``v_mps`` with turn rate
    ``omega_amp_radps`` · sin(2π t / ``period_s``), first turning towards the floor's centre, and drops the
    pallet ``drop_before_end_s`` before the end. ``idle`` keeps every robot still.
    """

    v_mps: float = 0.25
    omega_amp_radps: float = 0.5
    period_s: float = 8.0
    pick_at_s: float = 0.5
    drop_before_end_s: float = 1.5
    idle: bool = False


def run_demo(
    sim: PlantSim,
    seconds: float,
    *,
    script: DemoScript,
    recorder: Recorder | None = None,
    snapshot: Callable[[], None] | None = None,
    snapshot_at_s: float | None = None,
) -> int:
    """Drive ``sim`` by ``script`` for ``seconds`` of simulated time at the scenario's control period.

    Requires: a fresh or running simulator. Provides: the number of contacts that started; calls ``snapshot``
    once, at the first control tick at or after ``snapshot_at_s`` (default: the end of the run).
    """
    tick_steps = max(1, round(sim.scenario.plant.control_period_s / sim.timestep_s))
    tick_s = tick_steps * sim.timestep_s
    ticks = round(seconds / tick_s)
    pick_tick = round(script.pick_at_s / tick_s)
    drop_tick = ticks - round(script.drop_before_end_s / tick_s)
    snap_tick = ticks if snapshot_at_s is None else min(ticks, round(snapshot_at_s / tick_s))
    floor = sim.scenario.floor
    signs = []
    for rid in sim.robot_ids:
        start = sim.scenario.robot(rid).start
        cross = math.cos(start.yaw_rad) * (floor.height_m / 2 - start.y_m) - math.sin(start.yaw_rad) * (
            floor.width_m / 2 - start.x_m
        )
        signs.append(1.0 if cross >= 0 else -1.0)
    contacts = 0
    if recorder is not None:
        recorder.capture()
    for k in range(ticks + 1):
        if k == snap_tick and snapshot is not None:
            snapshot()
        if k == ticks:
            break
        if not script.idle:
            if k == pick_tick:
                for rid in sim.robot_ids:
                    if not sim.carrying(rid):
                        sim.attach_pallet(rid)
            if k == drop_tick and k > pick_tick:
                for rid in sim.robot_ids:
                    if sim.carrying(rid):
                        sim.detach_pallet(rid)
            turn = script.omega_amp_radps * math.sin(2 * math.pi * sim.time_s / script.period_s)
            for sign, rid in zip(signs, sim.robot_ids, strict=True):
                sim.set_command(rid, script.v_mps, sign * turn)
        for _ in range(tick_steps):
            contacts += len(sim.step())
            if recorder is not None:
                recorder.maybe_capture()
    return contacts


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="microfab render",
        description="Render a scenario headless: PNG snapshots (top, perspective) and a video of a "
        "scripted demo drive (not a run of the cell).",
        allow_abbrev=False,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  microfab render --scenario scenarios/paper.toml --out out/render\n"
        "  microfab render scenarios/paper.toml --out out/render --seconds 5 --video gif --view top\n"
        "  microfab render --scenario scenarios/cell.toml --out out/render --idle --video none",
    )
    ap.add_argument("scenario", type=Path, help="scenario TOML file (or --scenario FILE)")
    ap.add_argument("--out", type=Path, required=True, help="output directory (created if missing)")
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds to run (default 10)")
    ap.add_argument("--fps", type=float, default=25.0, help="video frames per simulated second (default 25)")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--video", choices=("mp4", "gif", "none"), default="mp4")
    ap.add_argument("--view", choices=VIEWS, default="perspective", help="camera of the video")
    ap.add_argument("--idle", action="store_true", help="keep the robots still instead of the demo script")
    ap.add_argument(
        "--snapshot-at",
        type=float,
        default=None,
        help="simulated time of the snapshots (default: the end of the run)",
    )
    return ap.parse_args(argv)


def render_main(argv: list[str] | None = None) -> int:
    """``microfab render SCENARIO --out DIR [--seconds S]``: snapshots ``<name>_top.png``,
    ``<name>_perspective.png`` and the video ``<name>.mp4`` (or ``.gif``) in DIR.

    Returns 0 on success, 2 on an invalid scenario or arguments (message on stderr naming the file and field),
    1 when rendering fails.
    """
    try:
        args = _parse_args(argv)
    except SystemExit as exc:  # argparse exits 2 on bad arguments, 0 on --help
        return int(exc.code or 0)
    if not (math.isfinite(args.seconds) and args.seconds >= 0):
        print(
            f"microfab render: --seconds must be a non-negative number, not {args.seconds}", file=sys.stderr
        )
        return 2
    try:
        scenario: Scenario = load_scenario(args.scenario)
    except ScenarioError as err:
        print(f"microfab render: {err}", file=sys.stderr)
        return 2
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        written = _render_run(scenario, args)
    except (MicrofabError, OSError) as err:
        print(f"microfab render: {err}", file=sys.stderr)
        return 1
    for p in written:
        print(p)
    return 0


def _render_run(scenario: Scenario, args: argparse.Namespace) -> list[Path]:
    sim = PlantSim(scenario)
    out: Path = args.out
    written: list[Path] = []

    def snapshots() -> None:
        with Renderer(sim, width=args.width, height=args.height) as r:
            for view in VIEWS:
                written.append(write_png(out / f"{scenario.name}_{view}.png", r.render(view)))

    recorder = None
    if args.video != "none":
        recorder = Recorder(
            sim,
            out / f"{scenario.name}.{args.video}",
            args.fps,
            view=args.view,
            width=args.width,
            height=args.height,
        )
    try:
        run_demo(
            sim,
            args.seconds,
            script=DemoScript(idle=args.idle),
            recorder=recorder,
            snapshot=snapshots,
            snapshot_at_s=args.snapshot_at,
        )
    finally:
        if recorder is not None:
            recorder.close()
    if recorder is not None:
        written.append(recorder.path)
    return written
