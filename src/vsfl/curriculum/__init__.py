"""Environment curricula: a level buffer and sampler, level scores, one driver per method.

* `buffer`   the PLR level buffer: insert, replay distribution, sampling, score updates
* `scores`   PLR scores from a rollout, learnability p(1-p), the V-SFL weight, SFL top-K
* `dr`, `plr`, `accel`, `sfl`, `vsfl`   one strategy each (`Curriculum(name, init, step)`)
* `fixed`    the curricula that do not adapt: a level source (plain PPO, multi-task
  fine-tuning) and a lane's own level (single-task fine-tuning)
* `contents` what a strategy's buffer holds (levels or pool indices, and their scores), read
  on the host for a run's record
* `registry` `make_curriculum(method, config, level_source, pool, mutator)` for
  dr | plr | accel | sfl | v-uniform | v-plr | v-accel | v-sfl

Strategies never import `vsfl.ppo`: PPO hands them `Callbacks` (see `types`). docs/curricula.md
describes each method and its flags.
"""

from vsfl.curriculum.config import ACCELConfig, DRConfig, PLRConfig, SFLConfig, VSFLConfig
from vsfl.curriculum.registry import CONFIG_TYPES, METHODS, POOL_METHODS, default_config, make_curriculum
from vsfl.curriculum.types import Callbacks, Curriculum, LevelScores

__all__ = [
    "CONFIG_TYPES",
    "METHODS",
    "POOL_METHODS",
    "ACCELConfig",
    "Callbacks",
    "Curriculum",
    "DRConfig",
    "LevelScores",
    "PLRConfig",
    "SFLConfig",
    "VSFLConfig",
    "default_config",
    "make_curriculum",
]
