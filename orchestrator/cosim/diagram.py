"""The block diagram of a system, drawn from its connection list (the paper's Simulink figure).

:func:`diagram_of` reduces a system's components and connections -- those of
:func:`orchestrator.cosim.system.build_system`, which the master steps, or those
an SSD declares (:func:`orchestrator.cosim.ssp.read_ssp`) -- to blocks and
arrows: one block per instance, one arrow per source, destination and
connection group (:func:`connection_group`: ``references + preview``,
``neighbour references``, ``measured state``, ``neighbour states``, ``torques``,
``plans``, ``obstacle states``), labelled with how many scalar connections it carries.
:func:`draw_diagram` lays the blocks out in columns as the paper's figure does
(planner and moving obstacles, controllers, robots; each controller in its robot's
row, the obstacles below the planner) and writes the picture with matplotlib (SVG
with searchable text, PNG, ...).
"""
from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Iterable, Sequence

from controllers import registry
from controllers.interface import PLAN_T0, STATE_SIGNALS, TORQUES, nb_prefix, plan_array, ref_array
from wmr import obstacles

from ..scenario import Scenario
from .master import ComponentSpec, Connection
from .system import OBSTACLE_MODEL, build_system

__all__ = ["GROUPS", "DIAGRAM_FORMATS", "Block", "Arrow", "Diagram", "connection_group", "diagram_of",
           "scenario_diagram", "draw_diagram"]

#: file formats :func:`draw_diagram` writes (by the file's suffix)
DIAGRAM_FORMATS = ("svg", "png", "pdf")

#: the connection groups, in legend order
GROUPS = ("references + preview", "neighbour references", "measured state", "neighbour states", "torques", "plans",
          "obstacle states", "other signals")
_NEIGHBOUR = re.compile("^" + re.escape(nb_prefix(0)).replace("1", r"\d+"))
_PLAN = plan_array("")  # "plan_e": every plan array starts so
_REF = ref_array("")  # "ref_"
_MOVING = re.compile("^" + re.escape(obstacles.planner_port(0, "")).replace("1", r"\d+"))  # "moving<k>_"


def connection_group(c: Connection) -> str:
    """The group of one scalar connection, from its destination port (controllers/interface.py names)."""
    port = c.dst_var
    neighbour = _NEIGHBOUR.match(port)
    if neighbour:
        rest = port[neighbour.end():]
        if rest.startswith(_PLAN) or rest == PLAN_T0:
            return "plans"
        return "neighbour references" if rest.startswith(_REF) else "neighbour states"
    if port.startswith(_REF):
        return "references + preview"
    if _MOVING.match(port):
        return "obstacle states"
    if port in TORQUES:
        return "torques"
    if port in STATE_SIGNALS:
        return "measured state"
    return "other signals"


@dataclass(frozen=True)
class Block:
    """One instance: ``name``, its FMU ``model``, and where it is drawn (``column``, ``row``)."""

    name: str
    model: str
    column: int
    row: float


@dataclass(frozen=True)
class Arrow:
    """The connections of one group from ``src`` to ``dst``: ``count`` scalar connections."""

    src: str
    dst: str
    group: str
    count: int


@dataclass(frozen=True)
class Diagram:
    """Blocks and arrows of a system."""

    blocks: tuple[Block, ...]
    arrows: tuple[Arrow, ...]

    def groups(self) -> dict[str, int]:
        """Group -> number of scalar connections, in :data:`GROUPS` order (groups present only)."""
        totals = Counter()
        for a in self.arrows:
            totals[a.group] += a.count
        return {g: totals[g] for g in GROUPS if totals[g]}


def _column_of(model: str) -> int:
    """0 the planner and the obstacles, 1 a controller (a registered kind's model, or anything unknown), 2 a robot."""
    if model in ("Planner", OBSTACLE_MODEL):
        return 0
    if model == "Robot":
        return 2
    return 1


def diagram_of(components: Sequence[ComponentSpec], connections: Iterable[Connection]) -> Diagram:
    """Blocks and grouped arrows of a system.

    Parameters
    ----------
    components : sequence of ComponentSpec
        The instances (their FMU file's stem is the model name).
    connections : iterable of Connection
        The scalar connections, as the master or the SSD has them.

    Returns
    -------
    Diagram
        Robots in the order given, each controller in the row of the robot it drives
        (by its torque connections), the planner in the middle of the rows, the moving
        obstacles below them, under the planner.
    """
    models = {c.name: Path(c.fmu).stem for c in components}
    connections = list(connections)
    drives = {c.src: c.dst for c in connections if connection_group(c) == "torques"}
    robots = [c.name for c in components if _column_of(models[c.name]) == 2]
    rows = {name: float(k) for k, name in enumerate(robots)}
    others = [c.name for c in components if _column_of(models[c.name]) == 1]
    for k, name in enumerate(others):
        rows[name] = rows.get(drives.get(name), float(len(robots) + k))
    middle = (max(rows.values()) / 2.0) if rows else 0.0
    below = max(rows.values(), default=-1.0) + 1.0
    for k, name in enumerate(c.name for c in components if models[c.name] == OBSTACLE_MODEL):
        rows[name] = below + k
    blocks = tuple(Block(c.name, models[c.name], _column_of(models[c.name]), rows.get(c.name, middle))
                   for c in components)
    counts = Counter((c.src, c.dst, connection_group(c)) for c in connections)
    arrows = tuple(Arrow(src, dst, group, n) for (src, dst, group), n in counts.items())
    return Diagram(blocks, arrows)


def scenario_diagram(s: Scenario) -> Diagram:
    """The diagram of scenario ``s``: :func:`~orchestrator.cosim.system.build_system`'s components and
    connections, the very list the master steps (the FMU files are named, not needed)."""
    models = ("Planner", "Robot", OBSTACLE_MODEL, registry.get(s.controller.kind).model)
    system = build_system(s, {m: Path(f"{m}.fmu") for m in models})
    return diagram_of(system.components, system.connections)


# --------------------------------------------------------------------------- drawing
_COLOURS = dict(zip(GROUPS, ("#1b9e77", "#7570b3", "#d95f02", "#e7298a", "#000000", "#66a61e", "#a6761d",
                             "#999999")))
_X = (0.0, 4.6, 9.2)  # column centres
_DY = 2.4  # row spacing
_W, _H = 2.6, 1.0  # block size


def _label(block: Block) -> str:
    kind = registry.by_model(block.model)
    what = f"{block.model}\n({kind.name} controller)" if kind else block.model
    return f"{block.name}\n{what}"


def _anchor(block: Block, towards: Block, lane: float) -> tuple[float, float]:
    """A point on the edge of ``block`` facing ``towards``, shifted by ``lane`` along that edge."""
    x, y = _X[block.column], -_DY * block.row
    if towards.column > block.column:
        return x + _W / 2, y + lane
    if towards.column < block.column:
        return x - _W / 2, y + lane
    if abs(towards.row - block.row) > 1:  # round the blocks between: from the left edge
        return x - _W / 2, y - 0.3 * _H if towards.row > block.row else y + 0.3 * _H
    return x + lane, y - _H / 2 if towards.row > block.row else y + _H / 2


#: (lane offset on the edges, curvature) per group: arrows of different groups between the same blocks apart
_ROUTES = {"references + preview": (0.2, 0.0), "neighbour references": (-0.25, 0.12), "torques": (0.25, 0.0),
           "measured state": (-0.25, 0.0), "neighbour states": (-0.4, -0.18), "plans": (0.6, 0.55),
           "obstacle states": (0.0, 0.6), "other signals": (0.0, 0.2)}


def draw_diagram(diagram: Diagram, path: str | PathLike, title: str = "") -> Path:
    """Draw ``diagram`` into ``path`` (its suffix chooses the format; SVG text stays text).

    Every block is a box with its instance and model name; every arrow is coloured by
    its group, the first arrow of each group carries the group's name, and the legend
    gives each group's number of scalar connections.

    Returns
    -------
    pathlib.Path
    """
    import matplotlib  # ~0.4 s to import: only when drawing

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

    blocks = {b.name: b for b in diagram.blocks}
    n_rows = max([b.row for b in diagram.blocks] + [0.0]) + 1
    with plt.rc_context({"svg.fonttype": "none"}):
        fig, ax = plt.subplots(figsize=(11.5, 1.2 + 2.0 * n_rows))
        for b in diagram.blocks:
            x, y = _X[b.column], -_DY * b.row
            ax.add_patch(FancyBboxPatch((x - _W / 2, y - _H / 2), _W, _H, boxstyle="round,pad=0.05",
                                        facecolor="#f4f4f4", edgecolor="#333333", linewidth=1.3, zorder=3))
            ax.text(x, y, _label(b), ha="center", va="center", fontsize=8.5, zorder=4)
        labelled = set()
        for a in sorted(diagram.arrows, key=lambda a: (GROUPS.index(a.group), blocks[a.dst].row, blocks[a.src].row)):
            src, dst = blocks[a.src], blocks[a.dst]
            lane, rad = _ROUTES[a.group]
            if src.column == dst.column:
                rows = abs(dst.row - src.row)
                if a.group == "obstacle states":  # up the left of the planner's column, bulging the same whatever the rows
                    rad = rad / max(rows, 1.0)
                elif rows > 1:
                    rad = 0.9
                rad *= 1 if dst.row > src.row else -1
            start, end = _anchor(src, dst, lane), _anchor(dst, src, lane)
            colour = _COLOURS[a.group]
            ax.add_patch(FancyArrowPatch(start, end, connectionstyle=f"arc3,rad={rad}", arrowstyle="-|>",
                                         mutation_scale=11, color=colour, linewidth=1.2, zorder=2,
                                         shrinkA=2, shrinkB=2))
            if a.group not in labelled:
                labelled.add(a.group)
                mx, my = (start[0] + end[0]) / 2, (start[1] + end[1]) / 2
                ax.text(mx, my + 0.12, f"{a.group} ({a.count})", color=colour, fontsize=7.5, ha="center",
                        va="bottom", zorder=5, bbox=dict(facecolor="white", edgecolor="none", alpha=0.8, pad=0.5))
        handles = [Line2D([], [], color=_COLOURS[g], linewidth=2, label=f"{g}: {n} scalar connections")
                   for g, n in diagram.groups().items()]
        ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.01), ncol=3, fontsize=8,
                  frameon=False)
        ax.set_xlim(_X[0] - _W, _X[-1] + _W)
        ax.set_ylim(-_DY * (n_rows - 1) - 1.5, 1.3)
        ax.set_aspect("equal")
        ax.axis("off")
        if title:
            ax.set_title(title, fontsize=10)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fig.savefig(path, bbox_inches="tight", dpi=110)
        finally:
            plt.close(fig)
    return path
