"""Rerun recordings of episodes (``cw-marl inspect``): one ``.rrd`` per episode, timeline ``slot``.

Entities (all on the ``slot`` timeline, logged in columns with ``send_columns``; positions, labels and
series names static):

- ``world/edges``: the graph's edges; ``world/users``: users as 2-D points (ring: a circle, line: a row)
  coloured by their hidden state (green active, grey idle); ``world/uav``: the UAV, interpolated along the
  edge while in flight;
- ``belief``: the UAV's belief that each user is active, ``T^k(u)`` from its own memory (eq. 3; ``b_H``
  for users never seen), one series per user;
- a fleet (``n_uavs = M > 1``): ``world/uav/m`` for every UAV (its own colour and label), ``world/route/m``
  its route (the last :data:`ROUTE_TAIL` slots of its path, a line strip per slot), and its memory:
  ``belief/uav_m`` per UAV (decentralised) or one ``belief/team`` (``share_observations``, the team memory);
  decision lines start ``UAV m:``; Q-values are recorded for one UAV only;
- ``q_values``: the policy's Q-values per action (stay, neighbour 1, neighbour 2 ...) at decision slots,
  for policies that have them (the DQN, the optimum);
- ``reward``: the reward of each slot; ``return``: the discounted return so far;
- ``decisions``: a text log line per decision, e.g. ``stay: user 3 idle, k_4 = 5 < k_th = 6``;
- a battery world: ``battery`` (each UAV's battery left, slots) and ``recharging`` (1 while a UAV recharges
  at the base); a recharging UAV is drawn in :data:`CHARGING` over the base, and a landing is a decision
  line (``land at the base (battery 3): recharge 5 slots``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cw_marl.core import BatchedCore
from cw_marl.model.config import WorldConfig
from cw_marl.model.validation import ConfigError
from cw_marl.policies.base import belief

ACTIVE = 0x2CA02CFF
IDLE = 0x9A9A9AFF
UAV = 0xD62728FF
#: a UAV recharging at the base
CHARGING = 0xFFBF00FF
#: a fleet's UAV colours (UAV 0 keeps the single UAV's red), cycled past eight UAVs
FLEET_COLOURS = (UAV, 0x1F77B4FF, 0xFF7F0EFF, 0x9467BDFF, 0x8C564BFF, 0xE377C2FF, 0x17BECFFF, 0xBCBD22FF)
#: slots of path drawn as a fleet UAV's route
ROUTE_TAIL = 24


def layout(world: WorldConfig) -> np.ndarray:
    """``[N, 2]`` drawing positions: a line on the x axis from -1 to 1; any other graph at its topology's own
    drawing (a ring on the unit circle, user 0 at the top, clockwise; a grid or geometric world at its
    users' places), centred and scaled into the unit square."""
    N = world.n_users
    if world.topology.name in ("line", "two_user"):
        return np.stack([np.linspace(-1.0, 1.0, N), np.zeros(N)], axis=1)
    pos = np.asarray(world.topology.positions, dtype=np.float64)
    pos = pos - (pos.max(axis=0) + pos.min(axis=0)) / 2
    return pos / max(float(np.abs(pos).max()), 1e-12)


def uav_xy(core: BatchedCore, xy: np.ndarray, copy: int = 0) -> np.ndarray:
    """``[M, 2]`` drawing positions of the UAVs of copy ``copy``: over their user while hovering, a straight
    line's fraction ``(slots flown) / (edge slots)`` from origin to target in flight."""
    rem, n = core.remaining[copy], core.edge_slots[copy]
    frac = np.where(rem == 0, 1.0, (n - rem) / np.maximum(n, 1))[:, None]
    a, b = xy[core.origin[copy]], xy[core.position[copy]]
    return a + frac * (b - a)


@dataclass
class EpisodeTrace:
    """Everything one episode shows, one row per slot (``T`` slots)."""

    user_state: np.ndarray     # [T, N]
    belief: np.ndarray         # [T, N] one UAV; a fleet: [T, M, N] one memory per UAV, [T, 1, N] the team's
    uav_xy: np.ndarray         # [T, 2] one UAV; a fleet: [T, M, 2]
    reward: np.ndarray         # [T]
    q_values: np.ndarray       # [T, A] (nan where not deciding / not available)
    decisions: list[tuple[int, str]]
    ret: float
    battery: np.ndarray | None = None    # [T, M] battery left (a battery world only)
    charging: np.ndarray | None = None   # [T, M] 1 while recharging


def q_values_of(policy, core: BatchedCore) -> np.ndarray | None:
    """``[1 + max_degree]`` Q-values of UAV 0 in copy 0 by action index, if the policy exposes them."""
    topo = core.world.topology
    z = int(core.position[0, 0])
    targets = topo.action_targets[z]
    legal = np.r_[True, targets[1:] != z]
    if hasattr(policy, "last_q_values") and policy.last_q_values is not None:  # the DQN: by target user
        q = np.asarray(policy.last_q_values)[0]
        return np.where(legal, q[targets], np.nan)
    if hasattr(policy, "solution") and hasattr(policy.solution, "q_values"):  # the optimum (a belief-MDP table)
        sol = policy.solution
        flat = sol.state_of(core.position[:1, 0], core.covered[:1, 0], core.last_seen[:1, 0],
                            core.k_since_seen[:1, 0])
        q = sol.q_values(core.position[:1, 0], np.maximum(core.covered[:1, 0], 0), flat)[0]
        return np.where(np.isfinite(q) & legal, q, np.nan)
    return None


def describe(core: BatchedCore, target: int, k_th: int | None, uav: int = 0) -> str:
    """The text-log line of UAV ``uav``'s decision, in the paper's terms."""
    z = int(core.position[0, uav])
    x = int(core.covered[0, uav])
    k = core.k_since_seen[0, uav]
    state = "active" if x == 1 else "idle"
    nbrs = [int(j) for j in core.world.topology.neighbours(z)]
    ks = ", ".join(f"k_{j} = {'never' if k[j] < 0 else int(k[j])}" for j in nbrs)
    if core.world.has_battery and target == core.world.land_action:
        return (f"land at the base (battery {int(core.battery[0, uav])}): recharge {core.world.recharge_slots} "
                f"slots; user {z} {state}")
    if target == z:
        verb = f"stay: user {z} {state}"
    else:
        verb = f"move to user {target} ({int(core.world.topology.travel[z, target])} slots): user {z} {state}"
    line = f"{verb}, {ks}" if ks else verb
    if k_th is not None and x == 0 and nbrs:
        oldest = max((np.inf if k[j] < 0 else k[j]) for j in nbrs)
        line += f" {'<' if oldest < k_th else '>='} k_th = {k_th}"
    return line


def run_episode(world: WorldConfig, policy, gamma: float, slots: int, seed: int) -> EpisodeTrace:
    if world.n_uavs != 1:
        return run_fleet_episode(world, policy, gamma, slots, seed)
    core = BatchedCore(world, 1, np.random.default_rng(seed))
    policy.reset(core)
    xy = layout(world)
    N = world.n_users
    A = world.topology.action_targets.shape[1]
    k_th = getattr(policy, "k_th", None)
    T = slots
    out = EpisodeTrace(np.empty((T, N), np.int8), np.empty((T, N)), np.empty((T, 2)), np.empty(T),
                       np.full((T, A), np.nan), [], 0.0)
    if world.has_battery:
        out.battery, out.charging = np.empty((T, 1)), np.empty((T, 1))
    discount = 1.0
    for t in range(T):
        out.user_state[t] = core.user_state[0]
        out.belief[t] = belief(core)[0, 0]
        out.uav_xy[t] = uav_xy(core, xy)[0]
        if out.battery is not None:
            out.battery[t], out.charging[t] = core.battery[0], core.charging[0]
        deciding = core.remaining[0, 0] == 0
        action = policy.act(core)
        if deciding:
            q = q_values_of(policy, core)
            if q is not None:
                out.q_values[t] = q
            out.decisions.append((t, describe(core, int(action[0, 0]), k_th)))
        r = float(core.step(action).uav_reward.sum())
        out.reward[t] = r
        out.ret += discount * r
        discount *= gamma
    return out


def run_fleet_episode(world: WorldConfig, policy, gamma: float, slots: int, seed: int) -> EpisodeTrace:
    """One episode of a fleet (``M = world.n_uavs``): every UAV's drawing position, its memory (one per UAV,
    or the team memory once with ``share_observations``), the team reward and each UAV's decisions."""
    core = BatchedCore(world, 1, np.random.default_rng(seed))
    policy.reset(core)
    xy = layout(world)
    N, M = world.n_users, world.n_uavs
    K = 1 if world.share_observations else M
    A = world.topology.action_targets.shape[1]
    k_th = getattr(policy, "k_th", None)
    T = slots
    out = EpisodeTrace(np.empty((T, N), np.int8), np.empty((T, K, N)), np.empty((T, M, 2)), np.empty(T),
                       np.full((T, A), np.nan), [], 0.0)
    if world.has_battery:
        out.battery, out.charging = np.empty((T, M)), np.empty((T, M))
    discount = 1.0
    for t in range(T):
        out.user_state[t] = core.user_state[0]
        out.belief[t] = belief(core)[0, :K]
        out.uav_xy[t] = uav_xy(core, xy)
        if out.battery is not None:
            out.battery[t], out.charging[t] = core.battery[0], core.charging[0]
        deciding = core.remaining[0] == 0
        action = policy.act(core)
        for m in np.flatnonzero(deciding):
            out.decisions.append((t, f"UAV {m}: {describe(core, int(action[0, m]), k_th, int(m))}"))
        r = float(core.step(action).uav_reward.sum())
        out.reward[t] = r
        out.ret += discount * r
        discount *= gamma
    return out


def memory_entities(world: WorldConfig) -> list[str]:
    """The belief entities of a recording: ``belief`` (one UAV), ``belief/team`` (a fleet with one team
    memory) or ``belief/uav_0`` ... (a fleet, one memory per UAV)."""
    if world.n_uavs == 1:
        return ["belief"]
    if world.share_observations:
        return ["belief/team"]
    return [f"belief/uav_{m}" for m in range(world.n_uavs)]


def blueprint(world: WorldConfig, has_q_values: bool):
    """The default layout: the graph (users, UAV) above the decision log on the left; the belief plot, large,
    above the Q-values (only where the policy has them), the reward and the return on the right. Paused on the
    ``slot`` timeline, side panels folded, so the episode is what a viewer first sees."""
    import rerun.blueprint as rrb

    N = world.n_users
    if world.n_uavs == 1:
        plots = [rrb.TimeSeriesView(origin="belief", name="belief b_j that each user is active (UAV's memory, eq. 3)",
                                    axis_y=rrb.ScalarAxis(range=(0.0, 1.0)),
                                    plot_legend=rrb.PlotLegend(visible=N <= 12))]
        shares = [3.0]
    else:  # a fleet: one belief plot per memory (each UAV's, or the team's)
        mems = memory_entities(world)
        plots = [rrb.TimeSeriesView(origin=e, name=("team memory: belief b_j (any UAV's latest observation, eq. 3)"
                                                    if e == "belief/team" else
                                                    f"UAV {e.rsplit('_', 1)[1]}'s memory: belief b_j (eq. 3)"),
                                    axis_y=rrb.ScalarAxis(range=(0.0, 1.0)),
                                    plot_legend=rrb.PlotLegend(visible=N <= 12 and i == 0))
                 for i, e in enumerate(mems)]
        shares = [3.0 / len(mems) + 0.5] * len(mems)
    if has_q_values:
        plots.append(rrb.TimeSeriesView(origin="q_values", name="Q-values per action (at decisions)"))
        shares.append(1.5)
    if world.has_battery:
        plots.append(rrb.TimeSeriesView(origin="battery", name=f"battery left (of {world.battery_slots} slots; "
                                        f"recharge at user {world.base})",
                                        axis_y=rrb.ScalarAxis(range=(0.0, float(world.battery_slots)))))
        shares.append(1.2)
    plots += [rrb.TimeSeriesView(origin="reward", name="reward", plot_legend=rrb.PlotLegend(visible=False)),
              rrb.TimeSeriesView(origin="return", name="discounted return so far",
                                 plot_legend=rrb.PlotLegend(visible=False))]
    shares += [1.0, 1.0]
    who = "the UAV (red)" if world.n_uavs == 1 else f"{world.n_uavs} UAVs (labelled) and their routes"
    graph = rrb.Spatial2DView(origin="world", name=f"{world.topology.name}: users (green active, grey idle), {who}")
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(graph, rrb.TextLogView(origin="decisions", name="decisions"), row_shares=[3, 2]),
            rrb.Vertical(*plots, row_shares=shares),
            column_shares=[2, 3],
        ),
        rrb.TimePanel(state="collapsed", timeline="slot", play_state="paused"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


def write_recording(world: WorldConfig, trace: EpisodeTrace, path: Path, recording_id: str, gamma: float) -> Path:
    import rerun as rr

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    T, N = trace.belief.shape[0], trace.belief.shape[-1]
    xy = layout(world)
    ts = rr.TimeColumn("slot", sequence=np.arange(T))
    with rr.RecordingStream("cw-marl", recording_id=recording_id) as rec:
        has_q = bool(np.isfinite(trace.q_values).any())
        rec.save(str(path), default_blueprint=blueprint(world, has_q))
        edges = [[xy[i], xy[j]] for i, j, _ in world.topology.edges]
        rec.log("world/edges", rr.LineStrips2D(edges, colors=[0x555555FF], radii=0.005), static=True)
        rec.log("world/users", rr.Points2D(xy, labels=[f"user {i}" for i in range(N)], radii=0.05,
                                           show_labels=N <= 16), static=True)
        fleet = trace.uav_xy.ndim == 3
        if not fleet:
            rec.log("world/uav", rr.Points2D.from_fields(draw_order=40.0), static=True)  # above the users
            rec.log("belief", rr.SeriesLines(names=[f"user {i}" for i in range(N)]), static=True)
        else:
            _log_fleet(rec, world, trace, ts)
        A = trace.q_values.shape[1]
        rec.log("q_values", rr.SeriesLines(names=["stay"] + [f"neighbour {a}" for a in range(1, A)]), static=True)
        colors = np.where(trace.user_state == 1, ACTIVE, IDLE).astype(np.uint32)
        rec.send_columns("world/users", indexes=[ts],
                         columns=rr.Points2D.columns(colors=colors.reshape(-1)).partition([N] * T))
        if not fleet:
            colour = np.full(T, UAV, dtype=np.uint32)
            if trace.charging is not None:
                colour[trace.charging[:, 0] > 0] = CHARGING
            rec.send_columns("world/uav", indexes=[ts],
                             columns=rr.Points2D.columns(positions=trace.uav_xy, radii=np.full(T, 0.08),
                                                         colors=colour))
            rec.send_columns("belief", indexes=[ts], columns=rr.Scalars.columns(scalars=trace.belief))
        if trace.battery is not None:
            M = trace.battery.shape[1]
            rec.log("battery", rr.SeriesLines(names=[f"UAV {m}" for m in range(M)]), static=True)
            rec.send_columns("battery", indexes=[ts], columns=rr.Scalars.columns(scalars=trace.battery))
            rec.log("recharging", rr.SeriesLines(names=[f"UAV {m}" for m in range(M)]), static=True)
            rec.send_columns("recharging", indexes=[ts], columns=rr.Scalars.columns(scalars=trace.charging))
        decided = ~np.isnan(trace.q_values).all(axis=1)
        if decided.any():
            rec.send_columns("q_values", indexes=[rr.TimeColumn("slot", sequence=np.flatnonzero(decided))],
                             columns=rr.Scalars.columns(scalars=trace.q_values[decided]))
        rec.send_columns("reward", indexes=[ts], columns=rr.Scalars.columns(scalars=trace.reward))
        running = np.cumsum(trace.reward * gamma ** np.arange(T))
        rec.send_columns("return", indexes=[ts], columns=rr.Scalars.columns(scalars=running))
        if trace.decisions:
            t_dec, text = zip(*trace.decisions, strict=True)
            rec.send_columns("decisions", indexes=[rr.TimeColumn("slot", sequence=np.array(t_dec))],
                             columns=rr.TextLog.columns(text=list(text), level=["INFO"] * len(text)))
    return path


def _log_fleet(rec, world: WorldConfig, trace: EpisodeTrace, ts) -> None:
    """A fleet's entities: ``world/uav/m`` (position per slot), ``world/route/m`` (the last
    :data:`ROUTE_TAIL` slots of its path, one strip per slot) and one belief entity per memory."""
    import rerun as rr

    T, M = trace.uav_xy.shape[:2]
    N = trace.belief.shape[-1]
    for m in range(M):
        colour = FLEET_COLOURS[m % len(FLEET_COLOURS)]
        rec.log(f"world/uav/{m}", rr.Points2D.from_fields(labels=[f"UAV {m}"], show_labels=True, draw_order=40.0,
                                                          radii=0.08, colors=[colour]), static=True)
        rec.send_columns(f"world/uav/{m}", indexes=[ts], columns=rr.Points2D.columns(positions=trace.uav_xy[:, m]))
        rec.log(f"world/route/{m}", rr.LineStrips2D.from_fields(colors=[colour], radii=0.012, draw_order=30.0),
                static=True)
        path = trace.uav_xy[:, m]
        for t in range(1, T):
            rec.set_time("slot", sequence=t)
            rec.log(f"world/route/{m}", rr.LineStrips2D.from_fields(strips=[path[max(0, t - ROUTE_TAIL):t + 1]]))
    rec.reset_time()
    for k, entity in enumerate(memory_entities(world)):
        rec.log(entity, rr.SeriesLines(names=[f"user {i}" for i in range(N)]), static=True)
        rec.send_columns(entity, indexes=[ts], columns=rr.Scalars.columns(scalars=trace.belief[:, k]))


def episode_paths(out: Path, episodes: int) -> list[Path]:
    """``out`` itself for one episode; ``NAME_ep0.rrd``, ``NAME_ep1.rrd`` ... for several."""
    out = Path(out)
    if out.suffix != ".rrd":
        raise ConfigError(f"--out must end in .rrd, got {str(out)!r}")
    if episodes == 1:
        return [out]
    return [out.with_name(f"{out.stem}_ep{i}.rrd") for i in range(episodes)]


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """The users' seeds of episodes ``0 .. episodes-1`` of ``cw-marl inspect --seed seed`` (and of
    ``cw-marl render``, so its frames are the recording's episode 0)."""
    return [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(episodes)]


def record(world: WorldConfig, policy, gamma: float, out: Path, episodes: int = 1, slots: int | None = None,
           seed: int = 0, name: str = "episode") -> list[dict]:
    """Run and record ``episodes`` episodes; returns one summary per file."""
    from cw_marl.evaluate import horizon_for
    from cw_marl.model.validation import check_int

    check_int("episodes", episodes, 1, 1000)
    T = check_int("slots", slots if slots is not None else horizon_for(gamma), 1, 1_000_000)
    if world.horizon is not None:  # a finite mission: nothing after its end
        T = min(T, world.horizon)
    summaries = []
    seeds = episode_seeds(seed, episodes)
    for i, path in enumerate(episode_paths(out, episodes)):
        trace = run_episode(world, policy, gamma, T, seeds[i])
        write_recording(world, trace, path, f"{name}-episode-{i}", gamma)
        summaries.append({"path": str(path), "slots": T, "return": trace.ret,
                          "decisions": len(trace.decisions), "served": int(trace.reward.sum())})
    return summaries
