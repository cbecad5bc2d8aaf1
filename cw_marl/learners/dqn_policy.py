"""Trained recurrent DQN checkpoints as policies: the file format, the loaded policy and the batched form.

Both forms act slot by slot: at a decision (the UAV hovers) the GRU takes the local observation and the
slots the previous decision took; in flight the only legal action is "continue" and the memory is left as
it is. That is the decision-level MDP the network was trained on.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from cw_marl.core import BatchedCore, ObservationLayout
from cw_marl.learners.dqn import DQNConfig, QNetwork, features, mission_of, n_max_of
from cw_marl.learners.loaded import LoadedPolicy
from cw_marl.learners.networks import PER_USER
from cw_marl.model.config import WorldConfig, make_world
from cw_marl.model.validation import ConfigError

FORMAT = "cw-marl-dqn"
FORMAT_VERSION = 1


def _as_built(net) -> dict:
    """A one-UAV network's own network name and layer sizes (``network = "auto"`` and sizes left at None, as
    the network resolved them); nothing for the fleet's learner, whose config holds its sizes."""
    built = getattr(net, "config", None)
    return {} if built is None else {k: getattr(built, k) for k in ("network", "encoder", "head")}


def save_checkpoint(path: str | Path, world: WorldConfig, cfg: DQNConfig, net: QNetwork, **extra) -> Path:
    """Weights, the full env and learner config and the format version; loadable with weights_only=True.

    Written to a temporary file of its own in the target's folder (``tempfile.mkstemp``), then moved over
    ``path`` with ``os.replace``: a reader sees the old file or the new one, never a torn one, and two
    writers of the same folder never share a temporary file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {"format": FORMAT, "format_version": FORMAT_VERSION, "world": world.env_kwargs(),
            "learner": {**cfg.to_dict(), **_as_built(net)}, "model": net.state_dict(), **extra}
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(blob, f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes it private; a checkpoint is an ordinary file
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_blob(path: str | Path):
    """The unpickled contents of a checkpoint file (``weights_only``), or a one-line :class:`ConfigError`
    where there is no file or it does not unpickle; the format checks are the caller's."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such checkpoint")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means "not our checkpoint"
        raise ConfigError(f"{path}: not a readable cw-marl checkpoint ({type(exc).__name__})") from None


def read_checkpoint(path: str | Path) -> dict:
    """Load and check a checkpoint; refuse (one-line :class:`ConfigError`) anything incompatible."""
    path = Path(path)
    blob = load_blob(path)
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise ConfigError(f"{path}: not a {FORMAT} checkpoint")
    if blob.get("format_version") != FORMAT_VERSION:
        raise ConfigError(f"{path}: format version {blob.get('format_version')!r}, this cw-marl reads "
                          f"version {FORMAT_VERSION}")
    for key in ("world", "learner", "model"):
        if key not in blob:
            raise ConfigError(f"{path}: checkpoint lacks {key!r}")
    return blob


def learner_as_trained(learner: dict) -> dict:
    """A recorded learner config (a checkpoint's, a study's marker) with the keys added since filled in with
    what runs from before them did, so it says what the run trained with."""
    learner = dict(learner)
    learner.setdefault("lr_end", learner.get("lr"))  # checkpoints from before lr_end trained at a constant rate
    learner.setdefault("loss", "huber")  # and with smooth L1
    learner.setdefault("opening_slices", 0)  # and without episode-opening slices
    learner.setdefault("previous_position", False)  # and without the previous position as an input
    learner.setdefault("n_step", 1)  # and with one-step targets
    learner.setdefault("random_start", 0.0)  # and from the standard start only
    learner.setdefault("user_model", False)  # and without the users' model as inputs
    learner.setdefault("value_unit", False)  # and with Q-values in reward units
    learner.setdefault("dueling", False)  # and with one output per target
    learner.setdefault("route_value", False)  # and without the route values
    learner.setdefault("index_scores", False)  # and without the index baselines' scores
    learner.setdefault("value_here", False)  # and with the state's value from the pooled users alone
    learner.setdefault("route_prior", False)  # and with Q from the layers alone
    learner.setdefault("clip_targets", False)  # and with unclamped TD targets
    learner.setdefault("network", "gru")  # and, from before "auto" and the other networks, with the GRU
    learner.setdefault("select_top", 0)  # and without the final selection
    learner.setdefault("select_episodes", 4_000)
    return learner


def network_from_checkpoint(blob: dict, path: str | Path = "checkpoint", world: WorldConfig | None = None,
                            gamma: float | None = None) -> tuple[WorldConfig, DQNConfig, QNetwork]:
    """The checkpoint's world, learner config and network; with ``world``, the network built for that world
    instead (refused in one line where the checkpoint's network cannot run there:
    :func:`cw_marl.learners.networks.check_world_override`).

    ``gamma``: the discount the policy acts for. Only a universal checkpoint (a ``universal`` entry,
    :mod:`cw_marl.learners.universal`) reads it, its network taking the discount as an input (default: its
    ``learner.gamma``), with a one-line warning where the world or ``gamma`` lies outside its trained range;
    any other network acts as it was trained, whatever discount it is scored at."""
    trained = make_world(**blob["world"])
    cfg = DQNConfig.from_dict(learner_as_trained(blob["learner"])).for_world(trained)
    if world is None:
        world = trained
    else:
        from cw_marl.learners.networks import check_world_override

        check_world_override(path, cfg.network, trained, world)
    if "universal" in blob:
        from dataclasses import replace

        from cw_marl.learners.world_range import warn_outside_range
        from cw_marl.model.validation import check_real

        if gamma is not None:
            cfg = replace(cfg, gamma=check_real("gamma", gamma, 0.0, 1.0, low_open=True, high_open=True))
        warn_outside_range(path, blob["universal"], world, cfg.gamma)
    net = QNetwork(world.n_users, cfg, world.obs_mode, travel=world.topology.travel,
                   activity=(world.activity.p, world.activity.q), mission=mission_of(world), reward=world.reward)
    try:
        net.load_state_dict(blob["model"], strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise ConfigError(f"{path}: weights do not fit the network of its own config ({first})") from None
    net.eval()
    return world, cfg, net


@dataclass
class RecurrentMemory:
    """What the policy carries between slots, per copy: the GRU state ``[B, 1, H]``, the slots the last
    decision took ``[B]``, the user of the last decision one-hot ``[B, N]`` (zeros before the first) and
    whether no decision was made yet ``[B, 1]``."""

    state: torch.Tensor
    elapsed: torch.Tensor
    previous: torch.Tensor
    first: torch.Tensor

    @classmethod
    def fresh(cls, batch: int, hidden_size: int, n_users: int, state_shape: tuple[int, ...] | None = None
              ) -> RecurrentMemory:
        """Zero memory; the state is ``[batch, *state_shape]`` (default ``[batch, 1, hidden_size]``, the GRU's;
        the per_user network's is ``[batch, N, H + 3]``, ``QNetwork.state_shape``)."""
        return cls(torch.zeros(batch, *(state_shape or (1, hidden_size))), torch.zeros(batch, dtype=torch.int64),
                   torch.zeros(batch, n_users), torch.ones(batch, 1, dtype=torch.bool))

    @classmethod
    def cat(cls, memories: list[RecurrentMemory]) -> RecurrentMemory:
        """One memory for the copies of ``memories``, in order (the policy service's batches)."""
        return cls(*(torch.cat([getattr(m, f) for m in memories]) for f in ("state", "elapsed", "previous", "first")))

    def row(self, i: int) -> RecurrentMemory:
        """Copy ``i`` alone, as a batch of one."""
        return RecurrentMemory(self.state[i:i + 1], self.elapsed[i:i + 1], self.previous[i:i + 1], self.first[i:i + 1])


@torch.no_grad()
def greedy_step(step: GreedyStep | torch.jit.ScriptModule, obs: np.ndarray, mask: np.ndarray, position: np.ndarray,
                deciding: np.ndarray, memory: RecurrentMemory) -> tuple[np.ndarray, np.ndarray, RecurrentMemory]:
    """One greedy slot for ``B`` copies: actions ``[B]``, Q-values ``[B, N]`` (``-inf`` where masked) and
    the new memory. Copies not ``deciding`` (in flight) keep their memory and their target. The batched
    evaluator, ``load_policy`` and the policy service all act through this one function; ``step`` is a
    policy's :class:`GreedyStep` (``DQNBatchedPolicy.step``) or the same computation traced
    (:func:`compiled_step`, the service's)."""
    args = (torch.from_numpy(np.asarray(obs, dtype=np.float32)), torch.from_numpy(np.asarray(mask, dtype=bool)),
            torch.from_numpy(np.asarray(position, dtype=np.int64)), torch.from_numpy(np.asarray(deciding, dtype=bool)),
            memory.state, memory.elapsed, memory.previous, memory.first)
    action, q, state, elapsed, previous, first = step(*args)
    return action.numpy(), q.numpy(), RecurrentMemory(state, elapsed, previous, first)


class GreedyStep(nn.Module):
    """:func:`greedy_step` on tensors: ``(obs, mask, position, deciding, state, elapsed, previous, first) ->
    (action, q, state, elapsed, previous, first)``, the memory moving where ``deciding``."""

    def __init__(self, net: QNetwork, n_max: int, obs_mode: str, travel: np.ndarray):
        super().__init__()
        # the network is not a submodule: tracing would visit the torchrl wrappers' attributes (one of them
        # raises, deprecated); a traced step holds the weights as they are (a served checkpoint's never change)
        object.__setattr__(self, "net", net)
        self.n_max, self.obs_mode = n_max, obs_mode
        self.register_buffer("travel", torch.tensor(action_slots(travel, net.mission), dtype=torch.int64),
                             persistent=False)
        # a battery world: while charging (the observation's last entry, the recharge left, > 0) the one legal
        # action is landing's N, not the position
        self.battery = net.battery

    def forward(self, obs, mask, position, deciding, state, elapsed, previous, first):
        net = self.net
        feats = features(obs, elapsed, self.n_max, self.obs_mode, previous if net.previous_position else None,
                         net.mission)
        if net.network in PER_USER:
            action, q, next_state = self._per_user_step(feats, mask, state, first)
        else:
            action, q, next_state = net.greedy_step(feats, mask, state, first)
        state = torch.where(deciding[:, None, None], next_state, state)
        took = torch.where(action == position, torch.ones_like(action), self.travel[position, action])
        elapsed = torch.where(deciding, took, elapsed)
        here = nn.functional.one_hot(position, net.n_users).to(previous.dtype)
        previous = torch.where(deciding[:, None], here, previous)
        first = first & ~deciding[:, None]
        keep = position
        if self.battery:
            keep = torch.where(obs[:, -1] > 0, torch.full_like(position, net.n_users), position)
        return torch.where(deciding, action, keep), q, state, elapsed, previous, first


    def _per_user_step(self, feats, mask, state, first):
        """``net.greedy_step`` of a per-user network in chunks of about :data:`PER_USER_CHUNK_ROWS` (copy,
        user) rows: the same numbers per copy, and faster at large ``N`` and batch, since a chunk's tensors
        stay in cache (1,000 copies of N = 128 in one pass took 2.6 times as long a row as 250)."""
        net = self.net
        step = max(1, PER_USER_CHUNK_ROWS // net.n_users)
        if feats.shape[0] <= step:
            return net.greedy_step(feats, mask, state, first)
        parts = [net.greedy_step(*args) for args in zip(feats.split(step), mask.split(step), state.split(step),
                                                          first.split(step), strict=True)]
        return tuple(torch.cat(x) for x in zip(*parts, strict=True))


#: (copy, user) rows of one chunk of a per-user network's batched step (:meth:`GreedyStep._per_user_step`)
PER_USER_CHUNK_ROWS = 32_768


def action_slots(travel: np.ndarray, mission: tuple[tuple[str, float], ...] = ()) -> np.ndarray:
    """``[N, A]`` slots each action takes from each user: the travel of a move (1 for a stay is set by the
    caller), and on a battery world (``mission`` of :func:`cw_marl.learners.dqn.mission_of`) a last column,
    the recharge's slots (landing)."""
    travel = np.asarray(travel, dtype=np.int64)
    recharge = dict(mission).get("recharge_left")
    if recharge is None:
        return travel
    return np.concatenate([travel, np.full((travel.shape[0], 1), int(recharge), dtype=np.int64)], axis=1)


def compiled_step(policy: DQNBatchedPolicy) -> torch.jit.ScriptModule | None:
    """:class:`GreedyStep` of a ``gru`` or ``mlp`` network traced with TorchScript (None for the per-user
    networks, ``per_user`` and ``belief``).

    The same operations in the same order, so the same numbers (tests/test_serve.py compares the service
    with ``load_policy``). What it buys is the GIL: eagerly every one of the step's ~30 small torch calls
    releases and retakes the GIL, and beside a busy event loop each retake waits; traced, the step waits
    a fifth as long (``cw-marl bench serve --profile``'s ``gil`` figures, docs/serve.md)."""
    net = policy.net
    if net.network not in ("gru", "mlp"):
        return None
    N = net.n_users
    D = ObservationLayout.of(policy.world, policy.obs_mode).size
    B = 2
    example = (torch.zeros(B, D), torch.ones(B, net.n_actions, dtype=torch.bool), torch.zeros(B, dtype=torch.int64),
               torch.ones(B, dtype=torch.bool), torch.zeros(B, *policy.state_shape), torch.zeros(B, dtype=torch.int64),
               torch.zeros(B, N), torch.ones(B, 1, dtype=torch.bool))
    example[0][:, 0] = 1.0  # hovering over user 0
    net.requires_grad_(False)  # a loaded policy only acts: its weights go into the trace as constants
    import warnings

    with torch.no_grad(), warnings.catch_warnings():
        # torch.jit.trace is deprecated in favour of torch.compile (whose compiled calls still release the GIL
        # per op); the GRU's own shape checks become constants, which is what they are for one network
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        return torch.jit.trace(GreedyStep(net, policy.n_max, policy.obs_mode, policy.travel).eval(), example,
                               check_trace=False)


class DQNBatchedPolicy:
    """The greedy recurrent policy on the batched core (``B`` copies, one UAV), for the evaluators."""

    name = "dqn"

    def __init__(self, world: WorldConfig, net: QNetwork):
        if world.n_uavs != 1:
            raise ValueError("the recurrent DQN drives one UAV")
        self.world = world
        self.net = net
        self.n_max = n_max_of(world)
        self.travel = world.topology.travel
        self.hidden_size = net.hidden_size
        self.state_shape = net.state_shape  # per copy: [1, H] (gru), [N, H + 3] (per_user), [N, 3] (belief)
        self.obs_mode = world.obs_mode
        self.step = GreedyStep(net, self.n_max, self.obs_mode, self.travel)  # made once, called every slot

    def check_world(self, world: WorldConfig) -> None:
        if world.n_users != self.world.n_users or not np.array_equal(world.topology.travel, self.travel):
            raise ValueError(f"the checkpoint was trained on a {self.world.topology.name} of {self.world.n_users} "
                             f"users; this world is a {world.topology.name} of {world.n_users}")
        mission = ("horizon", "battery_slots", "base", "recharge_slots")
        if any(getattr(world, k) != getattr(self.world, k) for k in mission):
            built = ", ".join(f"{k}={getattr(self.world, k)}" for k in mission)
            raise ValueError(f"this policy was built for another mission ({built}): build it for this world "
                             "(load_policy(path, world))")
        if self.net.user_model and not (
                np.array_equal(world.activity.p, self.world.activity.p)
                and np.array_equal(world.activity.q, self.world.activity.q)):
            raise ValueError("this policy's network holds its world's users' p and q (user_model); build it for "
                             "this world (load_policy(path, world))")

    def reset(self, core: BatchedCore) -> None:
        self.check_world(core.world)
        self.reset_memory(core.batch_size)

    def reset_memory(self, batch: int) -> None:
        """Fresh recurrent memory for ``batch`` copies (a new episode each)."""
        self.memory = RecurrentMemory.fresh(batch, self.hidden_size, self.world.n_users, self.state_shape)
        self.last_q_values: np.ndarray | None = None  # [B, N] by target user, from the latest act()

    def fork(self, rows: np.ndarray, repeats: int) -> DQNBatchedPolicy:
        """A policy for simulated copies: copy ``rows[i]``'s memory, each ``repeats`` times in a row (the
        planner's rollouts continue from the real history). The network is shared."""
        out = DQNBatchedPolicy(self.world, self.net)
        idx = torch.from_numpy(np.repeat(np.asarray(rows, dtype=np.int64), repeats))
        out.memory = RecurrentMemory(*(getattr(self.memory, f)[idx].clone() for f in ("state", "elapsed", "previous",
                                                                                      "first")))
        out.last_q_values = None
        return out

    def took(self, actions: np.ndarray, position: np.ndarray, deciding: np.ndarray) -> None:
        """Record that the copies ``deciding`` took ``actions`` [B] (not the ones :meth:`act` chose): the
        slots of that decision are the memory's only action-dependent part."""
        took = np.where(actions == position, 1, action_slots(self.travel, self.net.mission)[position, actions])
        self.memory.elapsed = torch.where(torch.from_numpy(np.asarray(deciding, dtype=bool)),
                                          torch.from_numpy(took.astype(np.int64)), self.memory.elapsed)

    def act_arrays(self, obs: np.ndarray, mask: np.ndarray, position: np.ndarray, deciding: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Actions ``[B]`` and Q-values ``[B, N]`` for local observations ``[B, D]`` and masks ``[B, N]``;
        only the copies in ``deciding`` advance their memory."""
        action, q, self.memory = greedy_step(self.step, obs, mask, position, deciding, self.memory)
        return action, q

    def act(self, core: BatchedCore) -> np.ndarray:
        obs = core.observations(self.obs_mode)[:, 0]
        mask = core.action_mask()[:, 0]
        pos = core.position[:, 0]
        actions, self.last_q_values = self.act_arrays(obs, mask, pos, core.remaining[:, 0] == 0)
        return actions[:, None]


class LoadedDQNPolicy(LoadedPolicy):
    """A ``cw-marl-dqn`` checkpoint (one UAV) as a :class:`~cw_marl.learners.loaded.LoadedPolicy`.

    ``act`` emits target users (``env_config`` names ``action_space="target"``); the recurrent memory moves
    at decisions only (in flight it stands), the decision-level MDP the network was trained on.
    """

    kind = "dqn"
    format_version = FORMAT_VERSION

    def __init__(self, path: str | Path, world: WorldConfig | None = None, gamma: float | None = None):
        blob = read_checkpoint(path)
        self.path = Path(path)
        # ``world``: run on another world than the checkpoint's own (per_user checkpoints: any N, any graph);
        # ``gamma``: the discount a universal network acts for (network_from_checkpoint)
        self.world, self.config, self.net = network_from_checkpoint(blob, path, world, gamma)
        self.universal = "universal" in blob
        self.uav_world = self.world
        self.env_config = {**self.world.env_kwargs(), "action_space": "target"}
        self.metadata = {k: blob[k] for k in blob if k not in ("model", "target", "optimizer", "rng", "candidates")}
        self.batched = DQNBatchedPolicy(self.world, self.net)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode (``seed`` is accepted for symmetry with env.reset; the policy is greedy)."""
        self.batched.reset_memory(1)
        self.last_q_values: np.ndarray | None = None

    def act(self, observations: dict) -> dict:
        if "uav_0" not in observations:
            raise ValueError("observations must hold 'uav_0' (a PettingZoo observation dict)")
        o = observations["uav_0"]
        obs, mask, position, deciding = check_uav_observation(self.world, o["observation"], o["action_mask"])
        actions, q = self.batched.act_arrays(obs[None], mask[None], np.array([position]), np.array([deciding]))
        self.last_q_values = q[0]
        return {"uav_0": int(actions[0])}

    def new_memory(self) -> RecurrentMemory:
        pol = self.batched
        return RecurrentMemory.fresh(1, pol.hidden_size, pol.world.n_users, pol.state_shape)

    def compile_for_serving(self) -> bool:
        """Trace the greedy step for :meth:`forward_rows` (:func:`compiled_step`); False where the network
        has no traced form (``per_user``, ``belief``), which then runs eagerly."""
        self._compiled = compiled_step(self.batched)
        return self._compiled is not None

    def forward_rows(self, uav, obs, mask, position, deciding, memories, others=None):
        pol = self.batched
        step = getattr(self, "_compiled", None) or pol.step
        action, q, memory = greedy_step(step, obs, mask, position, deciding, RecurrentMemory.cat(memories))
        return action, q, [memory.row(i) for i in range(len(memories))]


def check_uav_observation(world: WorldConfig, observation, action_mask) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """Validate one UAV's PettingZoo observation for this world; returns ``(obs, mask, position, deciding)``.

    Refuses (``ValueError`` naming the field) a wrong length, non-finite values, a position that is not
    one-hot, a mask that is not 0/1, has no legal action, or allows a target the UAV cannot take. Callers
    that check many observations of one world keep an :class:`ObservationChecker` (the policy service)."""
    return ObservationChecker(world)(observation, action_mask)


class ObservationChecker:
    """:func:`check_uav_observation` for one world, its layout and legal targets computed once.

    Lists (what a JSON body holds) are checked element by element in Python after one conversion to the
    float32 the network reads, so the rules are those of the array checks, on the same values; a dozen
    small NumPy reductions cost more than the whole forward pass of a micro-batch (the service's profile,
    docs/serve.md). Anything else takes the array path."""

    def __init__(self, world: WorldConfig):
        self.world = world
        self.layout = ObservationLayout.of(world)
        N = world.n_users
        self.n_actions = A = world.n_actions
        # legal actions by position: hovering (stay, a neighbour; on a battery world landing at the base; the
        # battery's own limits are the core's to enforce), in flight (the target), charging (landing's N)
        self._hover_legal = [tuple(bool(v) for v in row) + ((z == world.base,) if A > N else ())
                             for z, row in enumerate(world.topology.stay_or_neighbour)]
        self._flight_legal = [tuple(j == z for j in range(A)) for z in range(N)]
        self._charging_legal = tuple(j == N for j in range(A))
        self._mask_values = frozenset((0, 1))

    def __call__(self, observation, action_mask) -> tuple[np.ndarray, np.ndarray, int, bool]:
        if type(observation) is list and type(action_mask) is list:
            try:
                return self._lists(observation, action_mask)
            except (TypeError, ValueError):  # not all numbers, or a rule broken: the array path says which
                pass
        return self._arrays(observation, action_mask)

    def _lists(self, observation: list, action_mask: list) -> tuple[np.ndarray, np.ndarray, int, bool]:
        layout, N = self.layout, self.world.n_users
        if len(observation) != layout.size or len(action_mask) != self.n_actions:
            raise ValueError("shape")
        obs = np.array(observation, dtype=np.float32)
        values = obs.tolist()
        if not all(map(math.isfinite, values)):
            raise ValueError("finite")
        onehot = values[layout.position]
        if onehot.count(1.0) != 1 or onehot.count(0.0) != N - 1:
            raise ValueError("one-hot")
        position = onehot.index(1.0)
        flight = values[layout.in_flight]
        if flight != 0.0 and flight != 1.0:
            raise ValueError("in flight")
        charging = layout.recharge_left is not None and values[layout.recharge_left] > 0
        deciding = flight == 0.0 and not charging
        if not set(action_mask) <= self._mask_values or 1 not in action_mask:
            raise ValueError("mask")
        legal = (self._charging_legal if charging else self._hover_legal[position] if deciding
                 else self._flight_legal[position])
        if any(m and not ok for m, ok in zip(action_mask, legal, strict=True)):
            raise ValueError("reach")
        return obs, np.array(action_mask, dtype=np.int8), position, deciding

    def _arrays(self, observation, action_mask) -> tuple[np.ndarray, np.ndarray, int, bool]:
        world = self.world
        N = world.n_users
        layout = self.layout
        D = layout.size
        try:
            obs = np.asarray(observation, dtype=np.float32)
            mask = np.asarray(action_mask)
        except (TypeError, ValueError):
            raise ValueError("observation and action_mask must be arrays of numbers") from None
        if obs.shape != (D,):
            raise ValueError(f"observation must have length {D} ({world.obs_mode} mode, N={N}), got shape {obs.shape}")
        if not np.all(np.isfinite(obs)):
            raise ValueError("observation must hold finite numbers")
        onehot = obs[layout.position]
        if not (np.all((onehot == 0) | (onehot == 1)) and onehot.sum() == 1):
            raise ValueError(f"observation[0:{N}] must be a one-hot position (exactly one 1, the rest 0)")
        position = int(onehot.argmax())
        if obs[layout.in_flight] not in (0.0, 1.0):
            raise ValueError(f"observation[{layout.in_flight}] (in flight) must be 0 or 1")
        charging = layout.recharge_left is not None and bool(obs[layout.recharge_left] > 0)
        deciding = bool(obs[layout.in_flight] == 0.0) and not charging
        A = self.n_actions
        if mask.shape != (A,) or not np.all((mask == 0) | (mask == 1)):
            raise ValueError(f"action_mask must be {A} values of 0 or 1, one per target (a PettingZoo env for this "
                             f"policy takes action_space='target'), got shape {mask.shape}")
        mask = mask.astype(np.int8)
        if not mask.any():
            raise ValueError("action_mask must allow at least one action (it has no 1)")
        legal = np.array(self._charging_legal if charging else self._hover_legal[position] if deciding
                         else self._flight_legal[position])
        if np.any(mask.astype(bool) & ~legal):
            what = ("while charging only landing's continue" if charging else "stay or a neighbour" if deciding
                    else "in flight only the target")
            raise ValueError(f"action_mask allows a target user {position} cannot reach ({what})")
        return obs, mask, position, deciding
