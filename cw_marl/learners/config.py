"""The settings every off-policy learner shares, and their checks, in one place.

:class:`OffPolicyConfig` holds the fields the training loop (:mod:`cw_marl.learners.offpolicy`) reads:
the collection and update rhythm, the replay's slices, the optimiser and exploration schedules, the
evaluations, the final selection and the seed. Each algorithm's config subclasses it, changes defaults
where its MDP differs, and adds its own network fields: :class:`cw_marl.learners.dqn.DQNConfig` (one UAV,
a frame is one decision) and :class:`cw_marl.learners.fleet_dqn.FleetDQNConfig` (a fleet, a frame is one
slot of one env copy). A ``[learner]`` / ``[fleet_learner]`` table of a TOML config is one of them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import ClassVar

from cw_marl.model.validation import ConfigError, check_int, check_real


def check_optimiser(cfg) -> None:
    """The optimiser and exploration settings (``lr``, ``lr_end``, ``grad_clip``, ``tau``, ``weight_average``,
    ``eps_start``, ``eps_end``): one-line ConfigErrors naming the field."""
    check_real("lr", cfg.lr, 0.0, 1.0, low_open=True)
    check_real("lr_end", cfg.lr_end, 0.0, cfg.lr, low_open=True)
    check_real("grad_clip", cfg.grad_clip, 0.0, 1e9, low_open=True)
    check_real("tau", cfg.tau, 0.0, 1.0, low_open=True)
    check_real("weight_average", cfg.weight_average, 0.0, 1.0, high_open=True)
    check_real("eps_start", cfg.eps_start, 0.0, 1.0)
    check_real("eps_end", cfg.eps_end, 0.0, cfg.eps_start)


@dataclass(frozen=True)
class OffPolicyConfig:
    """The fields of every learner config; a frame is what the algorithm steps (a decision or a slot)."""

    #: what ``from_dict`` calls these keys in its message ("learner", "fleet learner")
    WHAT: ClassVar[str] = "learner"
    #: layer sizes that may be None, "the chosen network's own" (the one-UAV learner's ``network = "auto"``)
    SIZED_BY_NETWORK: ClassVar[tuple[str, ...]] = ()

    gamma: float = 0.9
    batch_envs: int = 64                  # parallel env copies (B)
    steps_per_collect: int = 8            # frames per copy between updates
    updates_per_collect: int | None = 2   # gradient steps per collection
    n_step: int = 1                       # TD target n frames ahead (1: one-step)
    learning_starts: int = 5_000          # frames before the first update
    replay_frames: int = 200_000
    slice_len: int = 20
    slices_per_batch: int = 32
    burn_in: int = 4
    lr: float = 1e-3
    lr_end: float = 1e-4                  # linear decay to this over the run (frames or --minutes, first to end)
    grad_clip: float = 10.0
    tau: float = 0.02                     # soft target update per gradient step
    weight_average: float = 0.0           # > 0: evaluations, checkpoints and the selection use an exponential
                                          # average of the online weights, avg <- w avg + (1 - w) online after
                                          # every gradient step (Polyak averaging; acting still uses online)
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_frames: int = 200_000
    encoder: int | None = 64
    hidden: int = 64
    head: int | None = 64
    previous_position: bool = False       # the user before the current one, one-hot, as an input
    total_frames: int = 5_000_000         # --minutes stops earlier
    eval_every_frames: int = 100_000
    eval_episodes: int = 1_000
    select_top: int = 0                   # at the end, the select_top best-evaluated networks and the last one
                                          # are evaluated again on select_episodes new episodes, and best.pt is
                                          # the best of them there (0: the best training-time evaluation;
                                          # offpolicy.select_best, docs/dqn.md "The final selection")
    select_episodes: int = 4_000
    max_slots: int = 100                  # training episode length in slots
    random_start: float = 0.0             # probability that a training episode starts over uniformly drawn
                                          # users (exploring starts; evaluation always starts at the standard one)
    torch_threads: int = 1                # 1 measured fastest here: the 2 cores also run the env
    seed: int = 0

    def validated(self):
        """This config, or a one-line :class:`ConfigError` naming the first bad field and its range."""
        check_real("gamma", self.gamma, 0.0, 1.0, low_open=True, high_open=True)
        for name in ("batch_envs", "steps_per_collect", "updates_per_collect", "replay_frames", "slice_len",
                     "slices_per_batch", "eps_frames", "encoder", "hidden", "head", "total_frames",
                     "eval_every_frames", "eval_episodes", "max_slots", "torch_threads"):
            if getattr(self, name) is None and name in self.SIZED_BY_NETWORK:
                continue  # the network's own size, resolved where the network is chosen
            check_int(name, getattr(self, name), 1)
        check_int("learning_starts", self.learning_starts, 0)
        check_int("select_top", self.select_top, 0)
        check_int("select_episodes", self.select_episodes, 1)
        check_int("n_step", self.n_step, 1, self.slice_len - 1)
        check_int("burn_in", self.burn_in, 0, self.slice_len - 1 - self.n_step)
        check_int("seed", self.seed, 0)
        check_real("random_start", self.random_start, 0.0, 1.0)
        if not isinstance(self.previous_position, bool):
            raise ConfigError(f"previous_position must be true or false, got {self.previous_position!r}")
        check_optimiser(self)
        return self

    @classmethod
    def from_dict(cls, d: dict):
        """The config of a ``[learner]``-style table: unknown keys refused by name, then :meth:`validated`."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown {cls.WHAT} key(s) {unknown}; known keys: {sorted(known)}")
        return cls(**d).validated()

    def to_dict(self) -> dict:
        return asdict(self)
