"""RGB frames of an episode (``render_mode="rgb_array"``), for ``RecordVideo``, dashboards and notebooks.

A frame (``uint8[H, W, 3]``) shows, left, the graph: its edges, each user green when active and grey when
idle, every UAV in its own colour over its user or part-way along the edge it flies (the flown fraction of
the edge's travel slots); right, each UAV's belief that each user is active (``T^k(u)``, eq. 3, ``b_H``
for users never seen) as bars, one group of bars per memory (one UAV's, a fleet's per UAV, or the team
memory); above, the slot, the last slot's reward and the rewards so far (undiscounted: an env has no
gamma). Positions, colours, the flight
interpolation and the beliefs come from the Rerun recording's own code (:mod:`cw_marl.viz.episode_recording`),
so a video and a recording of the same episode agree.

One :class:`FrameDrawer` per env keeps one matplotlib figure (Agg, no display, no pyplot state) and updates
its artists in place, a few milliseconds per frame.
"""

from __future__ import annotations

import numpy as np

from cw_marl.core import BatchedCore
from cw_marl.model.config import WorldConfig
from cw_marl.policies.base import belief
from cw_marl.viz.episode_recording import ACTIVE, FLEET_COLOURS, IDLE, layout, uav_xy

#: frame size in pixels (width, height) unless the env is given another
DEFAULT_SIZE = (640, 368)  # both divisible by 16, the video codecs' macro block
_DPI = 80


def _rgb(rgba: int) -> str:
    return f"#{rgba >> 8:06x}"


class FrameDrawer:
    """Draws frames of one world (``world.n_users`` users, ``world.n_uavs`` UAVs) from a core's copy."""

    def __init__(self, world: WorldConfig, size: tuple[int, int] = DEFAULT_SIZE):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.collections import LineCollection
        from matplotlib.figure import Figure

        width, height = size
        if not (isinstance(width, int) and isinstance(height, int) and 64 <= width <= 4096 and 64 <= height <= 4096):
            raise ValueError(f"render_size must be two integers (width, height) in [64, 4096], got {size!r}")
        self.world = world
        N, M = world.n_users, world.n_uavs
        self.memories = 1 if (M == 1 or world.share_observations) else M
        self.xy = layout(world)
        fig = Figure(figsize=(width / _DPI, height / _DPI), dpi=_DPI)
        self.canvas = FigureCanvasAgg(fig)
        self.fig = fig
        graph = fig.add_axes((0.01, 0.02, 0.46, 0.84))
        graph.set_aspect("equal")
        graph.set_xlim(-1.15, 1.15)
        graph.set_ylim(-1.15, 1.15)
        graph.axis("off")
        edges = [(self.xy[i], self.xy[j]) for i, j, _ in world.topology.edges]
        graph.add_collection(LineCollection(edges, colors="#555555", linewidths=1.0, zorder=1))
        marker = max(12.0, min(160.0, 4000.0 / N))
        self.users = graph.scatter(self.xy[:, 0], self.xy[:, 1], s=marker, c=[_rgb(IDLE)] * N, zorder=2,
                                   edgecolors="none")
        colours = [_rgb(FLEET_COLOURS[m % len(FLEET_COLOURS)]) for m in range(M)]
        self.uavs = graph.scatter(np.zeros(M), np.zeros(M), s=2.5 * marker, marker="^", c=colours, zorder=3,
                                  edgecolors="black", linewidths=0.6)
        if N <= 16:
            for j, (x, y) in enumerate(self.xy):
                graph.annotate(str(j), (x, y), xytext=(0, -11), textcoords="offset points", ha="center",
                               fontsize=7, color="#333333")
        bars = fig.add_axes((0.56, 0.14, 0.42, 0.70))
        bars.set_ylim(0.0, 1.0)
        bars.set_xlim(-0.6, N - 0.4)
        bars.set_ylabel("belief b_j (eq. 3)", fontsize=8)
        bars.set_xlabel("user", fontsize=8)
        bars.tick_params(labelsize=7)
        if N <= 16:
            bars.set_xticks(range(N))
        w = 0.8 / self.memories
        offsets = (np.arange(self.memories) - (self.memories - 1) / 2) * w
        bar_colours = colours if self.memories > 1 else ["#1f77b4"]
        self.bars = [bars.bar(np.arange(N) + offsets[k], np.zeros(N), width=w, color=bar_colours[k])
                     for k in range(self.memories)]
        self.title = fig.text(0.02, 0.94, "", fontsize=10, family="monospace")

    def draw(self, core: BatchedCore, slot: int, reward: float, episode_return: float, copy: int = 0) -> np.ndarray:
        """``uint8[H, W, 3]``: copy ``copy`` of ``core`` now, after ``slot`` slots, with the last slot's
        ``reward`` and the ``episode_return`` so far."""
        battery = (core.battery[copy], core.charging[copy]) if self.world.has_battery else (None, None)
        return self.draw_state(core.user_state[copy], uav_xy(core, self.xy, copy),
                               belief(core)[copy, : self.memories], slot, reward, episode_return, *battery)

    def draw_state(self, user_state: np.ndarray, uavs_xy: np.ndarray, beliefs: np.ndarray, slot: int,
                   reward: float, episode_return: float, battery: np.ndarray | None = None,
                   charging: np.ndarray | None = None) -> np.ndarray:
        """``uint8[H, W, 3]`` from the arrays an episode trace holds: ``user_state [N]``, ``uavs_xy [M, 2]``
        (drawing coordinates, :func:`~cw_marl.viz.episode_recording.uav_xy`), ``beliefs [memories, N]``;
        on a battery world each UAV's ``battery [M]`` left and ``charging [M]`` flag (in the title)."""
        N = self.world.n_users
        state = np.asarray(user_state)
        self.users.set_facecolors(np.where(state[:, None] == 1, _hex_rgba(ACTIVE), _hex_rgba(IDLE)))
        self.uavs.set_offsets(np.asarray(uavs_xy).reshape(-1, 2) + (0.0, 0.1))  # just above: the user stays visible
        b = np.asarray(beliefs).reshape(self.memories, N)
        for k, group in enumerate(self.bars):
            for j, rect in enumerate(group):
                rect.set_height(float(b[k, j]))
        text = (f"slot {slot:4d}   reward {reward:g}   rewards so far {episode_return:g}   "
                f"active users {int(state.sum())}/{N}")
        if battery is not None:
            levels = ",".join(f"{int(e)}" + ("+" if c else "") for e, c in
                              zip(np.ravel(battery), np.ravel(charging), strict=True))
            text += f"   battery {levels}/{self.world.battery_slots}" + (" (+ charging)" if np.any(charging) else "")
        self.title.set_text(text)
        self.canvas.draw()
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        self.fig.clear()


def _hex_rgba(rgba: int) -> np.ndarray:
    return np.array([(rgba >> s & 0xFF) / 255.0 for s in (24, 16, 8, 0)])


def episode_frames(world: WorldConfig, trace, size: tuple[int, int] = DEFAULT_SIZE):
    """The frames (``uint8[H, W, 3]``, one per slot) of an episode recorded by
    :func:`cw_marl.viz.episode_recording.run_episode`: what the users, the UAVs and their memories were at
    the start of each slot, with the reward of the slot before it."""
    drawer = FrameDrawer(world, size)
    T = len(trace.reward)
    fleet = trace.uav_xy.ndim == 3
    total = 0.0
    try:
        for t in range(T):
            last = float(trace.reward[t - 1]) if t else 0.0
            total += last
            beliefs = trace.belief[t] if fleet else trace.belief[t][None]
            battery = (None, None) if trace.battery is None else (trace.battery[t], trace.charging[t])
            yield drawer.draw_state(trace.user_state[t], trace.uav_xy[t], beliefs, t, last, total, *battery)
    finally:
        drawer.close()
