"""TensorBoard event files follow a run's JSONL logs: lanes, scalars, partial lines, the rewrite
on a resumed run, and the errors. Event files are read back with a TFRecord reader written
here against tensorboardX's own protobuf (no TensorFlow needed)."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest

from vsfl.errors import UserError
from vsfl.experiments.tensorboard import TensorBoardLog, export_run, lane_name, scalars

pytest.importorskip("tensorboardX")


def read_scalars(folder: Path) -> list[tuple[str, int, float]]:
    """(tag, step, value) of every scalar in the event files under `folder`, sorted."""
    from tensorboardX.proto.event_pb2 import Event

    found = []
    for path in sorted(folder.glob("events.out.tfevents.*")):
        data = path.read_bytes()
        offset = 0
        while offset < len(data):
            (length,) = struct.unpack("<Q", data[offset: offset + 8])
            record = data[offset + 12: offset + 12 + length]
            offset += 12 + length + 4
            event = Event.FromString(record)
            for value in event.summary.value:
                found.append((value.tag, event.step, round(value.simple_value, 6)))
    return sorted(found)


def metric(iteration: int, seed: int, loss: float) -> str:
    return json.dumps({"iteration": iteration, "seed": seed, "losses/value": loss, "charts/train_steps": 64 * iteration,
                       "losses/entropy": None, "flag/bool": True}) + "\n"


def test_lane_names_and_scalars_of_log_lines():
    assert lane_name({"iteration": 3, "seed": 1, "losses/value": 0.5}) == "seed-1"
    assert lane_name({"iteration": 0, "seed": 0, "level": 4, "train_steps": 0, "episodes": 20}) == "level-4-seed-0"
    line = {"iteration": 2, "seed": 0, "eval/a/success": 0.25, "eval/a/levels": [0.0, 0.5], "losses/x": None,
            "losses/nan": float("nan"), "charts/flag": False, "train_steps": 128}
    assert scalars(line) == {"eval/a/success": 0.25}


def test_log_follows_complete_lines_and_a_new_log_rewrites_from_the_files(tmp_path):
    (tmp_path / "metrics.jsonl").write_text(metric(1, 0, 0.5) + metric(1, 1, 0.25) + '{"iteration": 2, "se')
    (tmp_path / "eval.jsonl").write_text(json.dumps({"iteration": 0, "seed": 0, "train_steps": 0,
                                                     "eval/suite/success": 0.75}) + "\n")
    log = TensorBoardLog(tmp_path)
    assert log.update() == 3  # the half-written line waits
    log.close()
    root = tmp_path / "tensorboard"
    assert read_scalars(root / "seed-0") == [("charts/train_steps", 1, 64.0), ("eval/suite/success", 0, 0.75),
                                             ("losses/value", 1, 0.5)]
    assert read_scalars(root / "seed-1") == [("charts/train_steps", 1, 64.0), ("losses/value", 1, 0.25)]

    log = TensorBoardLog(tmp_path)  # a resumed run: the logs were truncated to the checkpoint
    (tmp_path / "metrics.jsonl").write_text(metric(1, 0, 0.125))
    assert log.update() == 2
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write(metric(2, 0, 0.0625))
    assert log.update() == 1 and log.update() == 0
    log.close()
    assert read_scalars(root / "seed-0") == [("charts/train_steps", 1, 64.0), ("charts/train_steps", 2, 128.0),
                                             ("eval/suite/success", 0, 0.75), ("losses/value", 1, 0.125),
                                             ("losses/value", 2, 0.0625)]
    assert not (root / "seed-1").exists()


def test_export_of_a_folder_without_logs_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="not a run folder"):
        export_run(tmp_path)
    (tmp_path / "metrics.jsonl").write_text(metric(1, 0, 0.5))
    folder, count = export_run(tmp_path)
    assert count == 1 and read_scalars(folder / "seed-0")[-1] == ("losses/value", 1, 0.5)
