"""Configuration of each curriculum strategy (defaults: thesis §4.3, §5.2 and Table C.1).

Every config is a frozen (hashable) dataclass, so it can sit in a jitted closure and be written
into a run's resolved config with `dataclasses.asdict`. Bad values raise `UserError` naming the
field.
"""

from __future__ import annotations

from dataclasses import dataclass

from vsfl.errors import UserError


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise UserError(message)


@dataclass(frozen=True)
class DRConfig:
    """Domain randomisation (and V-Uniform): every episode on a fresh level from the source."""

    resample_per_episode: bool = True
    """Draw a fresh level at every episode reset (thesis §5.2). False: each env keeps the level it
    got at the start of the PPO iteration for all its episodes of that rollout."""


@dataclass(frozen=True)
class PLRConfig:
    """Robust PLR (PLR⊥, the thesis' PLR+) and V-PLR (Table C.1)."""

    buffer_size: int = 1000
    """Level buffer capacity N."""
    replay_prob: float = 0.5
    """Probability of a replay iteration (train on buffer levels) once the buffer is filled
    enough; otherwise the iteration scores fresh levels without any gradient update."""
    staleness_coef: float = 0.5
    """rho: weight of the staleness distribution P_C in P = (1 - rho) P_S + rho P_C."""
    temperature: float = 0.3
    """beta: rank prioritisation h_i = rank_i ** (-1 / beta)."""
    score_function: str = "positive_value_loss"
    """The `LevelScores` field levels are ranked by: positive_value_loss, l1_value_loss or max_mc."""
    min_fill_ratio: float = 0.5
    """Replay only once this fraction of the buffer is filled (not given in the thesis; 0.5 as
    in JaxUED's PLR examples)."""
    duplicate_check: bool = True
    """A level already in the buffer refreshes its slot instead of taking a second one (a finite
    pool offers the same level again and again)."""

    def __post_init__(self):
        _check(self.buffer_size >= 1, f"plr buffer_size must be at least 1, got {self.buffer_size}")
        _check(0.0 <= self.replay_prob <= 1.0, f"plr replay_prob must be in [0, 1], got {self.replay_prob}")
        _check(0.0 <= self.staleness_coef <= 1.0, f"plr staleness_coef must be in [0, 1], got {self.staleness_coef}")
        _check(self.temperature > 0.0, f"plr temperature must be positive, got {self.temperature}")
        _check(0.0 <= self.min_fill_ratio <= 1.0, f"plr min_fill_ratio must be in [0, 1], got {self.min_fill_ratio}")
        from vsfl.curriculum.scores import SCORE_FUNCTIONS

        _check(self.score_function in SCORE_FUNCTIONS,
               f"unknown plr score_function {self.score_function!r}; known: {', '.join(SCORE_FUNCTIONS)}")


@dataclass(frozen=True)
class ACCELConfig(PLRConfig):
    """ACCEL and V-ACCEL: PLR⊥ whose replayed levels are edited into children (Table C.1)."""

    edit_prob: float = 1.0
    """Probability that a replay iteration edits its replayed levels (one child per level)."""
    num_edits: int = 1
    """Edits applied to each parent to make its child."""

    def __post_init__(self):
        super().__post_init__()
        _check(0.0 <= self.edit_prob <= 1.0, f"accel edit_prob must be in [0, 1], got {self.edit_prob}")
        _check(self.num_edits >= 1, f"accel num_edits must be at least 1, got {self.num_edits}")


@dataclass(frozen=True)
class SFLConfig:
    """Sampling For Learnability (Rutherford et al.), counts as in the thesis' §5.2 text."""

    update_interval: int = 10
    """PPO iterations between learnability re-evaluations (the first is at iteration 0)."""
    num_candidates: int = 1000
    """N: fresh levels whose success rate is estimated at each re-evaluation."""
    buffer_size: int = 100
    """K: candidates kept, those of highest learnability p(1 - p) (Table C.1; never-finished
    candidates are excluded)."""
    num_buffer_envs: int = 32
    """Training envs per iteration given a level drawn uniformly (with replacement) from the top
    K; the other envs get fresh levels (§5.2: 32 + 32 of 64; Table C.1's "staleness 0.5")."""

    def __post_init__(self):
        _check(self.update_interval >= 1, f"sfl update_interval must be at least 1, got {self.update_interval}")
        _check(self.num_candidates >= 1, f"sfl num_candidates must be at least 1, got {self.num_candidates}")
        _check(1 <= self.buffer_size <= self.num_candidates,
               f"sfl buffer_size must be in [1, num_candidates={self.num_candidates}], got {self.buffer_size}")
        _check(self.num_buffer_envs >= 0, f"sfl num_buffer_envs must be non-negative, got {self.num_buffer_envs}")


@dataclass(frozen=True)
class VSFLConfig:
    """V-SFL (thesis §4.3): pool levels sampled by the weight p^alpha (1 - p)^(1 - alpha)."""

    update_interval: int = 10
    """I: PPO iterations between re-evaluations of the subsample (the first is at iteration 0)."""
    subsample_size: int = 1000
    """N': pool levels drawn (without replacement) into the buffer B at each re-evaluation
    (the whole pool when it is smaller)."""
    alpha: float = 0.3
    """The weight's peak: levels with success rate near alpha are sampled most (0 < alpha < 1)."""
    uniform_prob: float = 0.1
    """rho: each training level is drawn uniformly from the whole pool with this probability,
    from B by weight otherwise (Table C.1's "staleness 0.1")."""

    def __post_init__(self):
        _check(self.update_interval >= 1, f"v-sfl update_interval must be at least 1, got {self.update_interval}")
        _check(self.subsample_size >= 1, f"v-sfl subsample_size must be at least 1, got {self.subsample_size}")
        _check(0.0 < self.alpha < 1.0, f"v-sfl alpha must be in (0, 1), got {self.alpha}")
        _check(0.0 <= self.uniform_prob <= 1.0, f"v-sfl uniform_prob must be in [0, 1], got {self.uniform_prob}")
