"""Level generators and test suites.

Generators are ``Callable[[PRNGKey], LevelArrays]``: pure, jittable and vmappable, so that
domain randomisation draws a fresh level per episode and ACCEL mutates inside jitted training.

* ``template``          the thesis sample game (``hole_hard``), `make_template_generator`
* ``random``            §5.1: each object moved with probability 0.3, `make_random_generator`
* ``procedural-shift``  Appendix B Shift, `make_procedural_shift`
* ``procedural-rotate`` Appendix B Rotate, `make_procedural_rotate`
* the ACCEL mutator     §5.2, ``(key, level, n_edits) -> level``, `make_mutator` / `mutate_level`

`make_generator(name)` builds one by name, `sample_levels(name, seed, n)` draws validated
`Level`s on the host, `load_suite(name)` / `list_suites()` read the frozen test suites.
"""

from vsfl.generators.geometry import is_valid
from vsfl.generators.mutator import make_mutator, mutate_level
from vsfl.generators.procedural import make_procedural_rotate, make_procedural_shift
from vsfl.generators.random_offsets import make_random_generator
from vsfl.generators.registry import (
    GENERATOR_FACTORIES,
    check_levels,
    generator_names,
    make_generator,
    register_generator,
    sample_arrays,
    sample_levels,
)
from vsfl.generators.suites import SuiteInfo, list_suites, load_suite, read_suite, suite_levels, write_suite
from vsfl.generators.template import Generator, make_template_generator, template_arrays

__all__ = [
    "GENERATOR_FACTORIES",
    "Generator",
    "SuiteInfo",
    "check_levels",
    "generator_names",
    "is_valid",
    "list_suites",
    "load_suite",
    "make_generator",
    "make_mutator",
    "make_procedural_rotate",
    "make_procedural_shift",
    "make_random_generator",
    "make_template_generator",
    "mutate_level",
    "read_suite",
    "register_generator",
    "sample_arrays",
    "sample_levels",
    "suite_levels",
    "template_arrays",
    "write_suite",
]
