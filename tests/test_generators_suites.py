"""Frozen test suites: presence, validity, reproducibility of the files, handmade plans, loader errors."""

import json
import subprocess
import sys

import pytest
from PIL import Image

from vsfl.constants import MAX_ELIMINABLE
from vsfl.errors import UserError
from vsfl.game.level import fast_backend_refusal
from vsfl.game.level_arrays import UnsupportedLevel, from_level
from vsfl.generators import suites as S
from vsfl.generators.handmade import DESIGNS, design_levels
from vsfl.generators.plan_search import play_plan, play_plans_jax

PRESENT = {"procedural-shift": 100, "procedural-rotate": 100, "handmade": 15, "vlm-shift": 46, "vlm-rotate": 47,
           "dr-fresh": 200, "iphyre": 40}


def test_list_suites_names_and_counts():
    infos = {info.name: info for info in S.list_suites()}
    assert list(infos)[:5] == ["procedural-shift", "procedural-rotate", "handmade", "vlm-shift", "vlm-rotate"]
    for name, count in PRESENT.items():
        assert infos[name].present and infos[name].count == count


@pytest.mark.parametrize("name", [info.name for info in S.list_suites() if info.present])
def test_every_present_suite_loads_valid_fast_backend_levels(name):
    """Every level runs on the batched simulator, except in a pymunk_fallback suite (iphyre),
    whose entries say which ones are played on pymunk and why."""
    data = S.read_suite(name)
    pairs = S.load_suite(name)
    assert len(pairs) == len(data["levels"]) > 0
    names = [n for n, _ in pairs]
    assert len(set(names)) == len(names)
    for entry, (_, level) in zip(data["levels"], pairs):
        assert level.is_valid()
        assert entry["hash"] == level.stable_hash()
        if S.pymunk_fallback(data) and entry["backend"] == "pymunk":
            assert fast_backend_refusal(level).startswith(entry["refusal"])
            with pytest.raises(UnsupportedLevel):
                from_level(level)
        else:
            from_level(level)  # raises if the JAX backend cannot run it


@pytest.mark.parametrize("name", ["procedural-shift", "procedural-rotate"])
def test_procedural_files_are_what_the_regenerate_command_makes(name):
    data = S.read_suite(name)
    assert data["made_by"]["seed"] == S.PROCEDURAL_SEEDS[name]
    assert data["made_by"]["command"] == S.REGENERATE_PROCEDURAL
    fresh = S.procedural_entries(name, len(data["levels"]))
    for entry, new in zip(data["levels"], fresh):
        assert entry["name"] == new["name"]
        assert entry["level"] == new["level"].to_dict()
    for _, level in S.load_suite(name):
        x, y, _ = level.balls[0]
        assert 20 <= x <= 580 and 20 <= y <= 580  # Appendix B's exclusion rule


def test_handmade_file_matches_the_designs_and_has_rationales():
    data = S.read_suite("handmade")
    assert [e["name"] for e in data["levels"]] == [d.name for d in DESIGNS]
    for entry, (name, level) in zip(data["levels"], design_levels()):
        assert entry["level"] == level.to_dict(), name
        assert entry["rationale"].strip() and "\n" not in entry["rationale"]
        assert entry["min_clicks"] == len(entry["plan"]) >= 1
        assert 0.0 <= entry["template_habit_share"] <= 1.0
        assert len(level.eliminable_blocks) <= MAX_ELIMINABLE and len(level.blocks) <= 11


def test_handmade_plans_solve_and_noops_fail_on_pymunk():
    for entry, (name, level) in zip(S.read_suite("handmade")["levels"], S.load_suite("handmade")):
        outcome = play_plan(level, entry["plan"], stop_at_rest=False)
        assert outcome.solved, name
        assert outcome.clicks_missed == 0 and sorted(outcome.removed) == sorted(b for _, b in entry["plan"]), name
        assert abs(outcome.time_s - entry["checks"]["plan"]["pymunk"]["time_s"]) < 1e-3, name
        assert not play_plan(level, [], stop_at_rest=False).solved, name


def test_handmade_plans_solve_and_noops_fail_on_the_jax_game():
    entries = S.read_suite("handmade")["levels"]
    levels = S.suite_levels("handmade")
    solved = play_plans_jax(levels, [e["plan"] for e in entries])
    noop = play_plans_jax(levels, [[] for _ in levels])
    assert [o.solved for o in solved] == [True] * len(levels)
    assert [o.solved for o in noop] == [False] * len(levels)


def test_handmade_is_adversarial_to_the_template_habit():
    """Most levels are solved by none of the template's own 2-click solutions."""
    shares = [e["template_habit_share"] for e in S.read_suite("handmade")["levels"]]
    assert sum(share == 0.0 for share in shares) >= 10 and sorted(shares)[-2] < 0.1


def _isolated(monkeypatch, tmp_path):
    monkeypatch.setattr(S, "suites_dir", lambda: tmp_path)


def test_missing_unknown_and_broken_suites_are_one_line_user_errors(monkeypatch, tmp_path):
    _isolated(monkeypatch, tmp_path)
    with pytest.raises(UserError, match="suite vlm-shift is not present .* made by the VLM pipeline"):
        S.load_suite("vlm-shift")
    with pytest.raises(UserError, match="unknown suite 'nope'; known: dr-fresh, handmade"):
        S.load_suite("nope")
    (tmp_path / "handmade.json").write_text("{not json")
    with pytest.raises(UserError, match="suite handmade .*not JSON"):
        S.load_suite("handmade")
    (tmp_path / "handmade.json").write_text(json.dumps({"levels": []}))
    with pytest.raises(UserError, match="not a vsfl-suite/1 file"):
        S.load_suite("handmade")
    bad = {"format": S.SUITE_FORMAT, "suite": "handmade",
           "levels": [{"name": "x", "level": {"block": [[[0, 0], [700, 0]]], "ball": [[1, 1, 1]], "eli": [0, 0]}}]}
    (tmp_path / "handmade.json").write_text(json.dumps(bad))
    with pytest.raises(UserError, match=r"suite handmade level x: .*block\[0\]\[1\]\[0\]: 700 is outside"):
        S.load_suite("handmade")
    with pytest.raises(UserError, match="no such suite file"):
        S.load_suite(str(tmp_path / "absent.json"))


def test_write_suite_round_trip_and_listing(monkeypatch, tmp_path):
    _isolated(monkeypatch, tmp_path)
    levels = design_levels()[:3]
    S.write_suite("vlm-shift", "test", {"command": "test"},
                  [{"name": n, "level": lv, "prompt": "shift"} for n, lv in levels])
    assert [(n, lv) for n, lv in S.load_suite("vlm-shift")] == levels
    assert S.read_suite("vlm-shift")["levels"][0]["prompt"] == "shift"
    assert S.load_suite(str(tmp_path / "vlm-shift.json")) == levels
    S.write_suite("extra", "other suite", {}, [{"name": "a", "level": levels[0][1]}])
    (tmp_path / "extra.headroom.json").write_text("{}")  # a sidecar file beside a suite is not a suite
    infos = {i.name: i for i in S.list_suites()}
    assert "extra.headroom" not in infos
    assert infos["vlm-shift"].present and infos["vlm-shift"].count == 3
    assert infos["extra"].count == 1 and not infos["handmade"].present
    assert not list(tmp_path.glob(".*.tmp"))  # the temporary file was renamed
    with pytest.raises(ValueError, match="duplicate level name"):
        S.write_suite("dup", "", {}, [{"name": "a", "level": levels[0][1]}, {"name": "a", "level": levels[1][1]}])


def test_regenerate_command_writes_dr_fresh_as_shipped(tmp_path):
    from vsfl.commands.suites import remake

    assert remake("dr-fresh", None, tmp_path) == [tmp_path / "dr-fresh.json"]
    assert (tmp_path / "dr-fresh.json").read_text() == S.suite_path("dr-fresh").read_text().replace(
        S.read_suite("dr-fresh")["made_by"]["jax_version"], __import__("jax").__version__)


def test_regenerate_command_writes_loadable_procedural_suites(tmp_path):
    from tests import cli_inprocess

    result = cli_inprocess.run("suites", "--regenerate", "procedural", "--out-dir", tmp_path, "--count", 5)
    assert result.code == 0 and f"wrote {tmp_path / 'procedural-rotate.json'}" in result.stdout, result.stderr
    data = json.loads((tmp_path / "procedural-rotate.json").read_text())
    assert len(data["levels"]) == 5
    # the first 5 of a 5-level file are the first 5 of the shipped 100-level file
    shipped = S.read_suite("procedural-rotate")["levels"][:5]
    assert [e["level"] for e in data["levels"]] == [e["level"] for e in shipped]


def test_vsfl_suites_command_lists_and_draws(tmp_path):
    from typer.testing import CliRunner

    from vsfl.cli import app

    result = CliRunner().invoke(app, ["suites", "--suite", "handmade", "--sheet", str(tmp_path), "--columns", "5",
                                      "--tile", "100"])
    assert result.exit_code == 0, result.output
    assert "handmade" in result.output and "15" in result.output
    image = Image.open(tmp_path / "handmade.png")
    assert image.size[0] == 8 + 5 * (100 + 8)  # gap + columns x (tile + gap), render.contact_sheet's layout
    assert len(image.convert("L").getcolors(maxcolors=65536)) > 2


def test_vsfl_suites_unknown_suite_exits_2_with_one_line():
    proc = subprocess.run([sys.executable, "-m", "vsfl.cli", "suites", "--suite", "nope"], capture_output=True,
                          text=True, timeout=120, check=False)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "unknown suite 'nope'" in proc.stderr
