"""Built-in levels: the thesis template and the I-PHYRE package's games.

The template (thesis Appendix B, called ``hole_hard`` in the prompts) ships as
``vsfl/data/levels/hole_hard.json``. The thesis prints its ``dynamic`` list with ten entries
for nine objects; the file has the nine that I-PHYRE's convention implies (blocks static, the
ball dynamic).
"""

from __future__ import annotations

from functools import cache
from importlib import resources

from vsfl.game.level import Level, fast_backend_refusal

TEMPLATE_NAME = "hole_hard"


@cache
def template() -> Level:
    """The thesis sample game ("hole_hard"): the ball rolls down an eliminable ramp held by an
    eliminable stopper, above a floor with a hole."""
    text = resources.files("vsfl").joinpath("data/levels/hole_hard.json").read_text()
    return Level.from_json(text).check(TEMPLATE_NAME)


IPHYRE_SPLIT_SIZE = 10
"""Games per I-PHYRE split: the package lists its 40 games as four folds of ten, in `FOLD_LIST` order."""


def _iphyre_module():
    try:
        import os

        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        from iphyre import games
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            f"the I-PHYRE games need the iphyre package ({exc}); install it with: pip install 'iphyre==0.2.3' pygame"
        ) from None
    return games


def iphyre_games() -> dict[str, Level]:
    """The 40 games of the `iphyre` package (I-PHYRE 0.2.3), by name, in its order.

    Needs the test extra: ``pip install 'vsfl[test]'`` (iphyre, pygame)."""
    games = _iphyre_module()
    return {name: Level.from_dict(games.PARAS[name]) for name in games.GAMES}


def iphyre_splits() -> dict[str, str]:
    """Game name -> its I-PHYRE split (basic, noisy, compositional, multi_ball): game i of the
    package's `GAMES` order is in split `FOLD_LIST[i // 10]` (the package's own comments head
    each block of ten: "Basic 10", "Noisy 10", "Compositional 10", "Multi-ball 10")."""
    games = _iphyre_module()
    folds = list(games.FOLD_LIST)
    if len(games.GAMES) != IPHYRE_SPLIT_SIZE * len(folds):
        raise ImportError(f"the iphyre package lists {len(games.GAMES)} games for {len(folds)} folds of "
                          f"{IPHYRE_SPLIT_SIZE}; vsfl knows iphyre==0.2.3")
    return {name: folds[i // IPHYRE_SPLIT_SIZE] for i, name in enumerate(games.GAMES)}


def iphyre_fast_games() -> dict[str, Level]:
    """The 12 I-PHYRE games the fast backend can run (one ball, only static blocks)."""
    return {name: lv for name, lv in iphyre_games().items() if fast_backend_refusal(lv) is None}
