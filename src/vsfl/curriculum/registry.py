"""`make_curriculum(method, ...)`: the eight methods of thesis §5.2 by name.

| method      | driver                 | level source                   | config        |
|-------------|------------------------|--------------------------------|---------------|
| dr          | `dr.make_dr`           | random generator               | `DRConfig`    |
| plr         | `plr.make_plr`         | random generator               | `PLRConfig`   |
| accel       | `accel.make_accel`     | random generator + mutator     | `ACCELConfig` |
| sfl         | `sfl.make_sfl`         | random generator               | `SFLConfig`   |
| v-uniform   | `dr.make_dr`           | uniform over the pool          | `DRConfig`    |
| v-plr       | `plr.make_plr`         | uniform over the pool          | `PLRConfig`   |
| v-accel     | `accel.make_accel`     | uniform over the pool + mutator| `ACCELConfig` |
| v-sfl       | `vsfl.make_vsfl`       | the pool itself                | `VSFLConfig`  |
"""

from __future__ import annotations

from vsfl.curriculum.accel import make_accel
from vsfl.curriculum.common import make_pool_source
from vsfl.curriculum.config import ACCELConfig, DRConfig, PLRConfig, SFLConfig, VSFLConfig
from vsfl.curriculum.dr import make_dr
from vsfl.curriculum.plr import make_plr
from vsfl.curriculum.sfl import make_sfl
from vsfl.curriculum.types import Curriculum, LevelSource, Mutator
from vsfl.curriculum.vsfl import make_vsfl
from vsfl.errors import UserError
from vsfl.game.level_arrays import LevelArrays

CONFIG_TYPES = {
    "dr": DRConfig,
    "plr": PLRConfig,
    "accel": ACCELConfig,
    "sfl": SFLConfig,
    "v-uniform": DRConfig,
    "v-plr": PLRConfig,
    "v-accel": ACCELConfig,
    "v-sfl": VSFLConfig,
}
"""Method name -> its config dataclass."""

METHODS = tuple(CONFIG_TYPES)
POOL_METHODS = ("v-uniform", "v-plr", "v-accel", "v-sfl")


def default_config(method: str):
    """The thesis' config of `method` (raises `UserError` for an unknown name)."""
    return _config_type(method)()


def _config_type(method: str):
    try:
        return CONFIG_TYPES[method]
    except KeyError:
        raise UserError(f"unknown curriculum method {method!r}; known: {', '.join(METHODS)}") from None


def make_curriculum(method: str, config=None, level_source: LevelSource | None = None,
                    pool: LevelArrays | None = None, mutator: Mutator | None = None,
                    pool_capacity: int | None = None) -> Curriculum:
    """The curriculum `method` (one of `METHODS`).

    config:       the method's config dataclass (`CONFIG_TYPES[method]`); None for the defaults.
    level_source: `key -> LevelArrays`. None: the random generator for dr/plr/accel/sfl, uniform
                  over `pool` for v-uniform/v-plr/v-accel (v-sfl reads `pool` directly).
    pool:         a stacked LevelArrays (leading axis P), required by the v- methods.
    mutator:      `(key, level, n_edits) -> level` for accel/v-accel; None: the thesis' editor
                  (`vsfl.generators.make_mutator()`).
    pool_capacity: v-sfl only: online V-SFL, the pool held in the state padded to this many
                  levels so that levels can be added between chunks (`vsfl.make_vsfl`).
    Raises `UserError` for an unknown method, a config of the wrong type, a missing pool or a
    pool capacity given to another method."""
    config_type = _config_type(method)
    config = config_type() if config is None else config
    if type(config) is not config_type:
        raise UserError(f"method {method!r} takes a {config_type.__name__}, got {type(config).__name__}")
    if pool_capacity is not None and method != "v-sfl":
        raise UserError(f"a growing pool (--online) is for v-sfl, not {method}")
    if method in POOL_METHODS:
        if pool is None:
            raise UserError(f"method {method!r} needs a level pool (--pool)")
        if method == "v-sfl":
            return make_vsfl(config, pool, name=method, capacity=pool_capacity)
        level_source = level_source or make_pool_source(pool)
    elif level_source is None:
        from vsfl.generators import make_generator

        level_source = make_generator("random")
    if method in ("dr", "v-uniform"):
        return make_dr(config, level_source, name=method)
    if method in ("plr", "v-plr"):
        return make_plr(config, level_source, name=method)
    if method in ("accel", "v-accel"):
        if mutator is None:
            from vsfl.generators import make_mutator

            mutator = make_mutator()
        return make_accel(config, level_source, mutator, name=method)
    return make_sfl(config, level_source, name=method)
