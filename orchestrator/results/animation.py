"""An animation of one run (``formation animate``): the formation moving round the obstacles.

:func:`animate_run` reads a run folder -- ``trajectories.csv`` (the robots' poses, their
references, the virtual centre) and ``scenario.toml`` (obstacles, robots, body radius;
written by the pipeline when the run starts) -- and writes a GIF (Pillow, from the
package registry) or an MP4 (the ffmpeg binary that ``imageio-ffmpeg`` ships).  The
frames are matplotlib's, blitted: the obstacles, axes and legend are drawn once and only
the moving artists are redrawn per frame (drawing whole frames, as matplotlib's
``FuncAnimation`` writers do, took 35 s of CPU time for the paper run here).  Every frame shows the obstacles (a moving one where it
is at that time, its whole track faint), each robot's body (a
disc of ``body_radius`` with a heading tick) and the path it has driven so far, its slot
(the reference it tracks, a cross), the virtual centre's path so far, and the time.

Frames: ``fps`` frames per second of the animation, each ``speed / fps`` simulated
seconds apart (default 10 frames/s at 5x: a frame every 0.5 s of simulated time, about
140 frames for a 70 s run), at 80 dots per inch (480 x 480 pixels).
"""
from __future__ import annotations

import math
from os import PathLike
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)
import numpy as np  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from orchestrator.outputs import replacing  # noqa: E402
from orchestrator.results.metrics import RunTable, obstacle_tracks  # noqa: E402
from orchestrator.results.plots import (_OBSTACLE_EDGE, _OBSTACLE_FACE, _TRACK, _draw_obstacles, _limits,  # noqa: E402
                                        controller_label)
from orchestrator.scenario import Scenario, ScenarioError, load_scenario  # noqa: E402

__all__ = ["ANIMATION_FORMATS", "AnimationInputError", "animate_run", "frame_indices"]

#: file formats by suffix
ANIMATION_FORMATS = ("gif", "mp4")
#: the files of a run folder the animation needs
TRAJECTORIES, SCENARIO = "trajectories.csv", "scenario.toml"
_FIGSIZE = (6.0, 6.0)  # in


class AnimationInputError(ValueError):
    """A run folder or output file the animation cannot use (one line, naming it)."""


def frame_indices(time: np.ndarray, fps: float, speed: float) -> np.ndarray:
    """Sample indices of the frames: one every ``speed / fps`` simulated seconds, and the last sample.

    Parameters
    ----------
    time : (T,) array [s]
    fps : float
        Frames per second of the animation.
    speed : float
        Simulated seconds per second of the animation.
    """
    if time.size == 0:
        return np.zeros(0, dtype=int)
    marks = np.arange(time[0], time[-1], speed / fps)
    index = np.unique(np.searchsorted(time, marks - 1e-9))
    return np.unique(np.append(index, time.size - 1))


def _read(run_dir: Path) -> tuple[RunTable, Scenario]:
    if not run_dir.is_dir():
        raise AnimationInputError(f"formation animate: {run_dir}: no such run folder")
    for name in (TRAJECTORIES, SCENARIO):
        if not (run_dir / name).is_file():
            why = (" (written by `formation run` since scenario files were kept in run folders; run again)"
                   if name == SCENARIO else "")
            raise AnimationInputError(f"formation animate: {run_dir}: no {name} in the run folder{why}")
    try:
        scenario = load_scenario(run_dir / SCENARIO)
    except ScenarioError as exc:
        raise AnimationInputError(f"formation animate: {exc}") from None
    try:
        table = RunTable.from_csv(run_dir / TRAJECTORIES)
    except (OSError, ValueError) as exc:
        raise AnimationInputError(f"formation animate: {exc}") from None
    needed = [f"{r.name}.{s}" for r in scenario.robots for s in ("x", "y", "phi")]
    missing = [c for c in needed if not table.has(c)]
    if missing or len(table) < 2:
        what = f"no column {missing[0]}" if missing else "fewer than two rows"
        raise AnimationInputError(f"formation animate: {run_dir / TRAJECTORIES}: {what} (the robots of "
                                  f"{SCENARIO}: {', '.join(r.name for r in scenario.robots)})")
    return table, scenario


def _column(table: RunTable, name: str) -> np.ndarray | None:
    return table.column(name) if table.has(name) else None


def animate_run(run_dir: str | PathLike, out: str | PathLike | None = None, *, fps: float = 10.0,
                speed: float = 5.0, dpi: int = 80) -> Path:
    """Write the animation of the run in ``run_dir``.

    Parameters
    ----------
    run_dir : str or path-like
        A run folder with ``trajectories.csv`` and ``scenario.toml``.
    out : str or path-like, optional
        ``.gif`` or ``.mp4`` file (default ``run_dir/run.gif``).
    fps : float
        Frames per second.
    speed : float
        Simulated seconds per second of animation.
    dpi : int
        Dots per inch of the 6 x 6 in frames.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    AnimationInputError
        A missing or unreadable run folder or file, an output suffix other than
        :data:`ANIMATION_FORMATS`, or MP4 without imageio-ffmpeg (nothing is written).
    """
    run_dir = Path(run_dir)
    out = Path(out) if out is not None else run_dir / "run.gif"
    fmt = out.suffix.lower().lstrip(".")
    if fmt not in ANIMATION_FORMATS:
        raise AnimationInputError(f"formation animate: --out {out}: expected a file name ending in "
                                  + " or ".join(f".{f}" for f in ANIMATION_FORMATS))
    if not (fps > 0 and speed > 0 and math.isfinite(fps) and math.isfinite(speed)):
        raise AnimationInputError(f"formation animate: expected --fps and --speed > 0, got {fps!r}, {speed!r}")
    if fmt == "mp4":
        _ffmpeg(out)  # refused before anything is drawn
    table, scenario = _read(run_dir)
    frames = _frames(table, scenario, frame_indices(table.time, fps, speed), dpi)
    out.parent.mkdir(parents=True, exist_ok=True)
    with replacing(out) as partial:  # renamed when whole: never half a file
        (_write_gif if fmt == "gif" else _write_mp4)(frames, partial, fps)
    return out


def _ffmpeg(out: Path):
    try:
        import imageio_ffmpeg  # the ffmpeg binary shipped in its wheel
    except ImportError:
        raise AnimationInputError(f"formation animate: --out {out}: MP4 needs the imageio-ffmpeg package "
                                  "(pip install imageio-ffmpeg), or write a .gif") from None
    return imageio_ffmpeg


def _write_gif(frames, path: Path, fps: float) -> None:
    from PIL import Image  # Pillow: matplotlib's own dependency

    images = [Image.fromarray(f).quantize(colors=64, method=Image.Quantize.MEDIANCUT) for f in frames]
    images[0].save(path, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0,
                   optimize=True)


def _write_mp4(frames, path: Path, fps: float) -> None:
    frames = iter(frames)
    first = next(frames)
    writer = _ffmpeg(path).write_frames(str(path), (first.shape[1], first.shape[0]), fps=fps, codec="libx264",
                                        pix_fmt_out="yuv420p", macro_block_size=8, output_params=["-f", "mp4"])
    writer.send(None)
    writer.send(first)
    for frame in frames:
        writer.send(frame)
    writer.close()


def _frames(table: RunTable, scenario: Scenario, indices: np.ndarray, dpi: int):
    """RGB frames (H, W, 3) uint8 at the sample indices: the static scene drawn once, the moving
    artists blitted onto it for each frame."""
    fig, update, moving = _scene(table, scenario)
    try:
        fig.set_dpi(dpi)
        canvas = fig.canvas
        for artist in moving:
            artist.set_animated(True)
        canvas.draw()
        background = canvas.copy_from_bbox(fig.bbox)
        for k in indices:
            canvas.restore_region(background)
            update(int(k))
            for artist in moving:
                fig.draw_artist(artist)
            yield np.asarray(canvas.buffer_rgba())[..., :3].copy()
    finally:
        plt.close(fig)


def _scene(table: RunTable, scenario: Scenario):
    """The figure, its ``update(k)`` that moves everything to sample ``k``, and the artists it moves."""
    fig, ax = plt.subplots(figsize=_FIGSIZE)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    radius = scenario.robot.body_radius
    _draw_obstacles(ax, scenario, moving=False)
    _limits(ax, table, scenario)
    obstacles = _moving_obstacles(ax, table, scenario)
    goal = scenario.planner.goal
    ax.plot(goal[0], goal[1], "*", color="black", markersize=14, zorder=6, label="goal")
    vc = (_column(table, "planner.vc_x"), _column(table, "planner.vc_y"))
    centre_path, = ax.plot([], [], "--", color="black", linewidth=1.2, zorder=3, label="virtual centre")
    robots = []
    for i, spec in enumerate(scenario.robots):
        colour = colours[i % len(colours)]
        xy = np.stack([table.column(f"{spec.name}.{s}") for s in ("x", "y", "phi")], -1)
        ref = (_column(table, f"planner.r{i + 1}_ref_x[1]"), _column(table, f"planner.r{i + 1}_ref_y[1]"))
        trail, = ax.plot([], [], "-", color=colour, linewidth=1.0, alpha=0.7, zorder=3)
        body = ax.add_patch(Circle(xy[0, :2], radius, facecolor=colour, edgecolor=colour, alpha=0.45, zorder=5,
                                   label=spec.name))
        heading, = ax.plot([], [], "-", color=colour, linewidth=1.6, zorder=6)
        slot, = ax.plot([], [], "x", color=colour, markersize=7, markeredgewidth=1.6, zorder=6)
        robots.append((xy, ref, trail, body, heading, slot))
    clock = ax.text(0.02, 0.97, "", transform=ax.transAxes, ha="left", va="top", fontsize=10,
                    bbox=dict(facecolor="white", edgecolor="#bbbbbb", alpha=0.9))
    ax.plot([], [], "x", color="#555555", label="slot (reference)")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, linewidth=0.5, alpha=0.5)
    ax.set_title(controller_label(scenario), fontsize=9)
    ax.legend(loc="lower right", fontsize=7, framealpha=0.8)
    fig.tight_layout()

    def update(k: int):
        if vc[0] is not None and vc[1] is not None:
            centre_path.set_data(vc[0][:k + 1], vc[1][:k + 1])
        for xy, ref, trail, body, heading, slot in robots:
            x, y, phi = xy[k]
            trail.set_data(xy[:k + 1, 0], xy[:k + 1, 1])
            body.center = (x, y)
            heading.set_data([x, x + radius * math.cos(phi)], [y, y + radius * math.sin(phi)])
            if ref[0] is not None and ref[1] is not None:
                slot.set_data([ref[0][k]], [ref[1][k]])
        for track, disc, label in obstacles:
            disc.center = label.xy = tuple(track[k])
        clock.set_text(f"t = {table.time[k]:6.2f} s")

    moving = [centre_path, clock] + [a for r in robots for a in r[2:]] + [a for o in obstacles for a in o[1:]]
    return fig, update, moving


def _moving_obstacles(ax, table: RunTable, scenario: Scenario) -> list:
    """Per moving obstacle: its recorded track (T, 2) [m], its disc and its label (moved by the update), and its
    whole track drawn faintly once."""
    out = []
    tracks = obstacle_tracks(table, scenario) if scenario.moving_obstacles() else None
    for n, (k, obstacle) in enumerate(scenario.moving_obstacles()):
        track = tracks[:, k]
        ax.plot(track[:, 0], track[:, 1], ":", color=_TRACK, linewidth=0.8, alpha=0.6, zorder=1,
                label="moving obstacle's track" if n == 0 else None)
        disc = ax.add_patch(Circle(track[0], obstacle.radius, facecolor=_OBSTACLE_FACE, edgecolor=_OBSTACLE_EDGE,
                                   linewidth=1.2, zorder=2))
        label = ax.annotate(f"Obs{k + 1}", track[0], ha="center", va="center", fontsize=9, color=_OBSTACLE_EDGE,
                            zorder=3)
        out.append((track, disc, label))
    return out
