"""Layers import only downward (docs/references.md §7): a module never imports a layer above its own."""

import ast
from pathlib import Path

ORDER = ["constants", "errors", "progress", "processes", "_jax_setup", "physics", "game", "generators", "grounding", "curriculum", "ppo",
         "experiments", "bench", "view", "commands", "cli"]
ROOT = Path(__file__).resolve().parents[1] / "src" / "vsfl"


def layer_of(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "vsfl" or len(parts) < 2:
        return None
    return parts[1]


def test_no_upward_imports():
    problems = []
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT)
        own = rel.parts[0].removesuffix(".py")
        if own not in ORDER:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            for name in names:
                target = layer_of(name)
                if target in ORDER and ORDER.index(target) > ORDER.index(own):
                    problems.append(f"{rel}: imports {name}")
    assert not problems, "\n".join(problems)
