"""`vsfl train --online`'s option errors: one line on stderr, exit 2, before any work."""

from __future__ import annotations

import pytest
from cli_inprocess import run


@pytest.mark.parametrize(("args", "message"), [
    (["--method", "dr", "--online"], "--online re-grounds the pool of v-sfl, not dr"),
    (["--method", "v-sfl", "--base-url", "http://127.0.0.1:1/v1"], "--base-url, --model and --online-setting go with --online"),
    (["--method", "v-sfl", "--online", "--model", "m"], "--model needs --base-url"),
    (["--method", "v-sfl", "--online", "--base-url", "http://127.0.0.1:1/v1"], "--model is required with --base-url"),
    (["--method", "v-sfl", "--online", "--online-setting", "colour=red"], "expected KEY=VALUE with KEY one of"),
    (["--method", "v-sfl", "--online", "--online-setting", "band=0.5"], "band=0.5: not a valid value"),
    (["--method", "v-sfl", "--online", "--online-setting", "band=0.9,0.1"], "0 <= low <= high <= 1"),
    (["--method", "v-sfl", "--online", "--online-setting", "capacity=10"], "less than the pool's 1001 levels"),
    (["--method", "v-sfl", "--online", "--online-setting", "variant=variation-think"], "not an online prompt variant"),
    (["--method", "v-sfl,dr", "--online"], "--online is for one v-sfl run, not a grid"),
])
def test_bad_online_options_are_one_line_and_exit_2(tmp_path, args, message):
    result = run("train", *args, "--preset", "tiny", "--eval-suites", "none", "--out", tmp_path / "run", "--quiet")
    assert result.code == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vsfl: error: ") and message in lines[0], result.stderr
    assert not (tmp_path / "run").exists()
