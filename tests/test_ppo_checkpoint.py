"""Checkpoint integrity (`vsfl.ppo.checkpoint`): the SHA-256 manifest written after orbax's
save, the checks on load (manifest, finite weights) and their one-line errors naming the damaged
file, legacy checkpoints (no manifest), and `resume_from`'s fallback to the newest intact
checkpoint. On a stand-in state (no env, no networks to compile)."""

import json
import shutil

import jax.numpy as jnp
import numpy as np
import pytest

from vsfl.errors import UserError
from vsfl.ppo import checkpoint
from vsfl.ppo.checkpoint import MANIFEST, DamagedCheckpoint
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.runner import Runner
from vsfl.ppo.train import TrainState

CONFIG = PPOConfig(num_envs=2, num_steps=2, num_minibatches=1, update_epochs=1, total_timesteps=4 * 5,
                   iterations_per_chunk=3)
INFO = {"method": "dr", "seeds": [0, 1], "num_seeds": 2, "lanes": [{"seed": 0}, {"seed": 1}]}


def toy_state(value: float = 1.0) -> TrainState:
    zero = jnp.zeros(2, jnp.int32)
    params = {"actor": {"w": jnp.full((2, 64, 64), value, jnp.float32)}, "critic": {"b": jnp.arange(2.0) + value}}
    runner = Runner(params=params, opt_state=({"mu": jnp.zeros((2, 8))},), train_iterations=zero, train_steps=zero,
                    score_steps=zero, gradient_steps=zero)
    return TrainState(runner=runner, curriculum_state=None, key=jnp.zeros((2, 2), jnp.uint32))


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A run folder with checkpoints 3 and 6 (with manifests)."""
    run_dir = tmp_path_factory.mktemp("run")
    checkpoint.save_checkpoint(run_dir, 3, toy_state(1.0), CONFIG, INFO)
    checkpoint.save_checkpoint(run_dir, 6, toy_state(2.0), CONFIG, INFO)
    return run_dir


@pytest.fixture
def run_copy(saved, tmp_path):
    target = tmp_path / "run"
    shutil.copytree(saved, target)
    return target


def largest(folder, item):
    return max((p for p in (folder / item).rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def garble(path, count=2000, offset=0):
    data = bytearray(path.read_bytes())
    start = min(offset, max(len(data) - count, 0))
    for i in range(start, min(start + count, len(data))):
        data[i] ^= 0xA5
    path.write_bytes(bytes(data))


def test_the_manifest_lists_every_file_with_its_size_and_sha256(saved):
    folder = saved / "checkpoints" / "6"
    manifest = json.loads((folder / MANIFEST).read_text())
    files = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file() and p.name != MANIFEST}
    assert set(manifest["files"]) == files and manifest["algorithm"] == "sha256" and manifest["step"] == 6
    assert {"config/metadata", "_CHECKPOINT_METADATA"} <= files and any(f.startswith("policy/") for f in files)
    assert checkpoint.verify(folder) == "verified"
    assert not list(folder.glob(f".{MANIFEST}*"))  # the temporary file was renamed over
    config, _, params, info = checkpoint.load_policy(saved)
    assert config == CONFIG and info == INFO
    np.testing.assert_array_equal(np.asarray(params["actor"]["w"]), 2.0)


def _damage(run_dir, case):
    """Damage checkpoint 6 of `run_dir`; returns (file named, words of the reason)."""
    folder = run_dir / "checkpoints" / "6"
    if case == "garbled policy":
        path = largest(folder, "policy")
        garble(path, offset=1000)
        return path.relative_to(folder).as_posix(), "checksum mismatch"
    if case == "truncated state":
        path = largest(folder, "state")
        size = path.stat().st_size
        with open(path, "r+b") as f:
            f.truncate(size // 2)
        return path.relative_to(folder).as_posix(), f"truncated: {size // 2} of {size} bytes"
    if case == "no policy folder":
        shutil.rmtree(folder / "policy")
        return "policy/", "folder missing"
    if case == "garbled config":
        garble(folder / "config" / "metadata", count=20, offset=5)
        return "config/metadata", "checksum mismatch"
    if case == "garbled orbax metadata":
        garble(folder / "_CHECKPOINT_METADATA", count=30)
        return "_CHECKPOINT_METADATA", "checksum mismatch"
    if case == "no manifest":
        (folder / MANIFEST).unlink()
        return MANIFEST, "missing: the save did not finish"
    if case == "garbled manifest":
        (folder / MANIFEST).write_text('{"format": "vsfl-checkpoint-manifest/1", "files": {"a"')
        return MANIFEST, "unreadable"
    raise AssertionError(case)


CASES = ["garbled policy", "truncated state", "no policy folder", "garbled config", "garbled orbax metadata",
         "no manifest", "garbled manifest"]


@pytest.mark.parametrize("case", CASES)
def test_a_damaged_checkpoint_is_one_line_naming_the_file(run_copy, case):
    file, reason = _damage(run_copy, case)
    folder = run_copy / "checkpoints" / "6"
    for load in (lambda: checkpoint.load_policy(run_copy), lambda: checkpoint.load_config(folder),
                 lambda: checkpoint.restore_state(folder, checkpoint.abstract_of(toy_state()))):
        with pytest.raises(DamagedCheckpoint) as caught:
            load()
        message = str(caught.value)
        assert "\n" not in message and isinstance(caught.value, UserError)
        assert caught.value.file == file and reason in caught.value.reason, message
        assert f"({file}: " in message and str(folder) in message
        assert "the older checkpoint" in message and message.endswith(f"{run_copy / 'checkpoints' / '3'} is intact")
    # the older checkpoint still loads
    _, _, params, _ = checkpoint.load_policy(run_copy / "checkpoints" / "3")
    np.testing.assert_array_equal(np.asarray(params["actor"]["w"]), 1.0)


def _save_legacy(run_dir, step, state):
    """A checkpoint as vsfl wrote them before manifests: orbax items, config without "integrity"."""
    ocp = checkpoint._orbax()
    manager = checkpoint._manager(checkpoint.checkpoint_root(run_dir))
    meta = {"ppo": CONFIG.to_dict(), "run": INFO}
    manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                policy=ocp.args.StandardSave(state.runner.params),
                                                config=ocp.args.JsonSave(meta)), force=True)
    manager.wait_until_finished()
    manager.close()
    return checkpoint.checkpoint_root(run_dir) / str(step)


def test_legacy_checkpoints_load_with_the_finite_check_only(tmp_path):
    folder = _save_legacy(tmp_path, 3, toy_state(1.5))
    assert not (folder / MANIFEST).exists() and checkpoint.verify(folder) == "legacy"
    _, _, params, info = checkpoint.load_policy(tmp_path)
    np.testing.assert_array_equal(np.asarray(params["actor"]["w"]), 1.5)
    state, step = checkpoint.restore_state(tmp_path, checkpoint.abstract_of(toy_state()))
    assert step == 3 and info == INFO
    np.testing.assert_array_equal(np.asarray(state.runner.params["actor"]["w"]), 1.5)
    # weights holding NaN (what garbled bytes gave before manifests) are refused
    bad = toy_state(1.0)
    bad = bad.replace(runner=bad.runner.replace(params={**bad.runner.params,
                                                        "critic": {"b": jnp.array([np.nan, 3e38])}}))
    _save_legacy(tmp_path / "nan", 3, bad)
    with pytest.raises(DamagedCheckpoint, match=r"\(policy: 1 non-finite value\(s\) in critic/b\)"):
        checkpoint.load_policy(tmp_path / "nan")
    with pytest.raises(DamagedCheckpoint, match=r"\(state: 1 non-finite value\(s\) in params/critic/b\)"):
        checkpoint.restore_state(tmp_path / "nan", checkpoint.abstract_of(bad))


def test_saving_refuses_non_finite_weights(tmp_path):
    bad = toy_state(np.inf)
    with pytest.raises(UserError, match="not saving checkpoint 3 .*non-finite values in params/actor/w"):
        checkpoint.save_checkpoint(tmp_path, 3, bad, CONFIG, INFO)
    assert checkpoint.latest_iteration(tmp_path) is None


def test_locate_is_public_and_names_what_is_missing(saved, tmp_path):
    assert checkpoint.locate(saved) == (saved / "checkpoints", 6)
    assert checkpoint.locate(saved / "checkpoints") == (saved / "checkpoints", 6)
    assert checkpoint.locate(saved / "checkpoints" / "3") == (saved / "checkpoints", 3)
    assert checkpoint.iterations(saved) == [3, 6]
    with pytest.raises(UserError, match="the path does not exist"):
        checkpoint.locate(tmp_path / "nowhere")
    (tmp_path / "file").write_text("x")
    with pytest.raises(UserError, match="it is a file"):
        checkpoint.locate(tmp_path / "file")


@pytest.mark.parametrize("case", ["garbled policy", "truncated state", "no policy folder", "no manifest"])
def test_resume_from_falls_back_to_the_newest_intact_checkpoint(run_copy, case):
    file, reason = _damage(run_copy, case)
    notes = []
    state, step, config, info = checkpoint.resume_from(run_copy, checkpoint.abstract_of(toy_state()),
                                                       note=notes.append)
    assert step == 3 and config == CONFIG and info == INFO
    np.testing.assert_array_equal(np.asarray(state.runner.params["actor"]["w"]), 1.0)
    assert len(notes) == 1 and notes[0].startswith(f"checkpoint step 6 is damaged ({file}: ")
    assert reason in notes[0] and "; resuming from step 3" in notes[0]
    # the damaged checkpoint is kept aside, not deleted, and no longer in the way of step 6
    assert checkpoint.iterations(run_copy) == [3]
    assert (run_copy / checkpoint.DAMAGED_DIR / "6" / "config").is_dir()


def test_resume_from_refuses_when_no_checkpoint_is_intact_and_moves_nothing(run_copy):
    _damage(run_copy, "garbled policy")
    garble(largest(run_copy / "checkpoints" / "3", "state"))
    with pytest.raises(UserError, match=r"cannot resume .*: no intact checkpoint \(step 6: policy/.*; step 3: state/"):
        checkpoint.resume_from(run_copy, checkpoint.abstract_of(toy_state()), note=print)
    assert checkpoint.iterations(run_copy) == [3, 6] and not (run_copy / checkpoint.DAMAGED_DIR).exists()


def test_resume_from_stops_at_a_mismatch_it_is_told_of(run_copy):
    def refuse(config, info):
        raise UserError("cannot resume: another config")

    with pytest.raises(UserError, match="another config"):
        checkpoint.resume_from(run_copy, checkpoint.abstract_of(toy_state()), check=refuse)
    assert checkpoint.iterations(run_copy) == [3, 6]
