"""The generator worker of online re-grounding, a process of its own:

    python -m vsfl.experiments.online_worker RUN_DIR [--parent PID]

It reads the run's settings (run.json "online", `online_files.OnlineSettings`) and, over and over:
takes the newest `online/examples.json` the trainer wrote (the current policy's most learnable
levels with their success rates), prompts the model with them (`prompts.build_online_prompt`),
reads the reply (`parse`), grounds an accepted level and appends its record to the run's
append-only files (`PoolWriter` with checksums: `online/levels.jsonl`, `online/attempts.jsonl`).

A reply's level is accepted when it parses and validates, is none of the examples
(`copy_of_example`), is in neither the initial pool nor levels.jsonl (`duplicate`), is one the
batched simulator plays (`unsupported`), and the uniform random policy's success over
`rollouts` episodes lies inside the band (`out_of_band`: too hard for any policy to get a
signal from, or solved by chance; thesis §4.1). The model server comes from `$VSFL_ONLINE_BASE_URL`
(the embedded model when the settings have no base URL).

Nothing the model or its server does stops the worker: a failed request, a dead server or an
answer that does not parse is one line in `online/worker.log` (stderr) and the worker waits
and goes on. It exits when its parent (the trainer) dies (Linux's parent-death signal, and a
check of the parent's pid between attempts) or on SIGTERM. Killed at any moment, it leaves at
most one torn last line, which the next worker cuts off before it appends (`PoolWriter`): no
accepted level is lost and none is written twice. One worker at a time writes a run's files
(the files are locked; a second one exits with a one-line error).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from vsfl.errors import UserError
from vsfl.experiments import online_files as F
from vsfl.experiments.loop import RUN_FILE, read_run_file
from vsfl.game.level import Level, fast_backend_refusal
from vsfl.generators.vlm.client import RequestFailed
from vsfl.generators.vlm.pool import PoolWriter
from vsfl.generators.vlm.prompts import LearnableExample, build_online_prompt, get_variant
from vsfl.generators.vlm.run import attempt_seed, utc_now, vlm_record
from vsfl.generators.vlm.schemas import generator_reply_schema
from vsfl.generators.vlm.session import ModelSession, ModelSpec, open_model

ONLINE_REJECTIONS = {
    "copy_of_example": "the level is one of the in-context examples",
    "duplicate": "the level is already in the run's pool (initial or added)",
    "unsupported": "the batched simulator does not play the level (several balls, dynamic blocks, ...)",
    "out_of_band": "the random policy's success on the level is outside the acceptance band",
}
"""Rejections the worker adds to those of `vsfl.generators.vlm.parse.REJECTION_REASONS`."""

POLL_S = 0.5
"""Seconds between looks for the first examples file (and for a full pool to free up)."""
BACKOFF_S = (2.0, 60.0)
"""The wait after a failed request or an unreachable server: doubling from the first to the second."""


def log(message: str) -> None:
    """One line on stderr (the worker log), time-stamped."""
    print(f"{utc_now()} {' '.join(str(message).split())}", file=sys.stderr, flush=True)


class RandomPolicyGrounding:
    """The uniform random policy's success rate on one level (`sample_complexity`), `rollouts`
    episodes, actions seeded by `seed`."""

    def __init__(self, rollouts: int, seed: int):
        self.rollouts, self.seed = rollouts, seed

    def __call__(self, level: Level) -> float:
        from vsfl.grounding.sample_complexity import random_policy_success

        result = random_policy_success([level], rollouts=self.rollouts, seed=self.seed, lanes_per_device=64)
        return float(result.successes[0]) / self.rollouts


@dataclasses.dataclass
class OnlineWorker:
    """One run's generator (see the module docstring). `ground(level) -> success rate`;
    `sleep` and `alive` are what the loop waits with and asks whether to go on."""

    run_dir: Path
    settings: F.OnlineSettings
    alpha: float
    initial_hashes: dict[str, int]
    ground: Callable[[Level], float]
    sleep: Callable[[float], None] = time.sleep
    alive: Callable[[], bool] = lambda: True

    @classmethod
    def of_run(cls, run_dir: str | Path, **kwargs: Any) -> OnlineWorker:
        """The worker of the run in `run_dir` (its run.json and pool.json). Raises `UserError`
        when the folder holds no online run."""
        from vsfl.experiments.testsets import read_levels

        run_dir = Path(run_dir)
        record = read_run_file(run_dir / RUN_FILE)
        if not isinstance(record.get("online"), dict):
            raise UserError(f"{run_dir} is not an online run (its {RUN_FILE} has no \"online\" settings)")
        settings = F.OnlineSettings.from_json(record["online"])
        pool = read_levels(run_dir / "pool.json")
        hashes = {level.stable_hash(): i for i, level in enumerate(pool.levels)}
        kwargs.setdefault("ground", RandomPolicyGrounding(settings.rollouts, settings.seed))
        return cls(run_dir=run_dir, settings=settings, alpha=float(record["curriculum"]["alpha"]),
                   initial_hashes=hashes, **kwargs)

    def model_spec(self, base_url: str | None) -> ModelSpec:
        s = self.settings
        if s.base_url is not None and not base_url:
            raise UserError(f"the run's model server ({s.base_url}) needs ${F.BASE_URL_ENV}")
        return ModelSpec(base_url=base_url if s.base_url is not None else None, model=s.model,
                         api_key_env=s.api_key_env or None, structured=s.structured, concurrency=1, max_retries=2)

    def run(self, base_url: str | None, max_attempts: int | None = None) -> int:
        """Make attempts until `alive()` is false (or `max_attempts` this call); returns the
        attempts made. Opens the model (again after a failure to, with backoff) and the files."""
        made, wait = 0, BACKOFF_S[0]
        with PoolWriter(self.run_dir / F.LEVELS_FILE, self.run_dir / F.ATTEMPTS_FILE, durable=True,
                        checksum=True) as writer:
            while self.alive() and (max_attempts is None or made < max_attempts):
                try:
                    with open_model(self.model_spec(base_url), seed=self.settings.seed) as session:
                        log(f"model ready: {session.endpoint.model} at {session.base_url_label}")
                        wait = BACKOFF_S[0]
                        made += self._attempts(session, writer, None if max_attempts is None else max_attempts - made)
                except UserError as exc:
                    log(f"model unavailable: {exc}; trying again in {wait:g} s")
                    self.sleep(wait)
                    wait = min(2 * wait, BACKOFF_S[1])
        return made

    def _attempts(self, session: ModelSession, writer: PoolWriter, limit: int | None) -> int:
        """Attempts on an open model until `limit`, or the model fails to answer (UserError)."""
        made, wait = 0, BACKOFF_S[0]
        while self.alive() and (limit is None or made < limit):
            examples = F.read_examples(self.run_dir / F.EXAMPLES_FILE)
            if examples is None or not examples["examples"] or int(examples.get("capacity_left", 1)) <= 0:
                self.sleep(POLL_S)
                continue
            record = self.attempt(session, writer, examples)
            made += 1
            if record["status"] == "accepted":
                log(f"attempt {record['attempt']}: accepted {record['level_hash']} (random-policy success "
                    f"{record['random_success']:.2f}; examples of iteration {record['examples_iteration']})")
            else:
                log(f"attempt {record['attempt']}: {record['reason']}: {record['detail']}")
            if record["reason"] == "request_failed":
                self.sleep(wait)
                wait = min(2 * wait, BACKOFF_S[1])
            else:
                wait = BACKOFF_S[0]
        return made

    def attempt(self, session: ModelSession, writer: PoolWriter, examples: dict) -> dict:
        """One attempt on the examples record `examples`: prompt, reply, checks, grounding;
        the record as written."""
        s = self.settings
        shown = [LearnableExample(f"learnable_{i + 1}", Level.from_dict(e["level"]), float(e["success"]))
                 for i, e in enumerate(examples["examples"][: s.examples])]
        json_reply = session.endpoint.structured != "none"
        variant = get_variant(s.variant)
        prompt = build_online_prompt(variant, shown, target=self.alpha, json_reply=json_reply)
        schema = generator_reply_schema(variant.think, s.max_text_chars, s.radius_range, s.min_blocks) \
            if json_reply else None
        attempt = writer.next_attempt
        seed = attempt_seed(s.seed, attempt)
        example_hashes = [e.level.stable_hash() for e in shown]
        common = {"generator": "vlm-online", "variant": variant.name, "model": session.endpoint.model,
                  "base_url": session.base_url_label, "structured": session.endpoint.structured,
                  "temperature": s.temperature, "max_tokens": s.max_tokens, "example_name": "learnable",
                  "example_hash": None, "images_sent": 0, "notes": [],
                  "examples_iteration": int(examples["iteration"]), "example_hashes": example_hashes,
                  "example_success": [e.success for e in shown]}
        reply, failure = None, None
        try:
            reply = session.client.complete(prompt.messages, temperature=s.temperature, max_tokens=s.max_tokens,
                                            seed=seed, schema=schema, schema_name="new_game")
        except RequestFailed as exc:
            failure = exc
        record = vlm_record(common=common, attempt=attempt, seed=seed, reply=reply, failure=failure, example_hash="")
        if record["status"] == "accepted":
            record.update(self._checks(Level.from_dict(record["level"]), record["level_hash"], example_hashes, writer))
        return writer.add(record)

    def _checks(self, level: Level, digest: str, example_hashes: list[str], writer: PoolWriter) -> dict:
        """The rejection fields of an accepted parse that fails a check, or its grounding."""
        def rejected(reason: str, detail: str) -> dict:
            return {"status": "rejected", "reason": reason, "detail": detail, "level": None}

        if digest in example_hashes:
            return rejected("copy_of_example", f"the reply repeats example {example_hashes.index(digest) + 1}")
        if digest in self.initial_hashes:
            return rejected("duplicate", f"same scene as level {self.initial_hashes[digest]} of the initial pool")
        if digest in writer.accepted_hashes:
            return {}  # PoolWriter.add names the duplicate
        refusal = fast_backend_refusal(level)
        if refusal is not None:
            return rejected("unsupported", refusal)
        success = self.ground(level)
        low, high = self.settings.band
        fields = {"random_success": success, "random_rollouts": self.settings.rollouts}
        if not low <= success <= high:
            fields.update(rejected("out_of_band", f"random-policy success {success:.2f} over "
                                                  f"{self.settings.rollouts} episodes is outside [{low:g}, {high:g}]"))
        return fields


def _ask_for_parent_death_signal() -> None:
    """Have Linux send SIGTERM to this process when its parent dies (no orphan worker)."""
    with contextlib.suppress(OSError, AttributeError):
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vsfl.experiments.online_worker")
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--parent", type=int, default=None, help="exit when this process is no longer the parent")
    parser.add_argument("--max-attempts", type=int, default=None)
    args = parser.parse_args(argv)
    _ask_for_parent_death_signal()
    def terminated(*_: Any) -> None:
        log(f"worker {os.getpid()} stopped (SIGTERM)")
        sys.exit(0)

    signal.signal(signal.SIGTERM, terminated)
    parent = args.parent

    def alive() -> bool:
        return parent is None or os.getppid() == parent

    def sleep(seconds: float) -> None:
        end = time.monotonic() + seconds
        while alive() and time.monotonic() < end:
            time.sleep(min(0.2, seconds))

    try:
        from vsfl._jax_setup import configure_xla

        configure_xla(simulation_only=True, compilation_cache=True)
        worker = OnlineWorker.of_run(args.run_dir, sleep=sleep, alive=alive)
        log(f"worker {os.getpid()} started for {args.run_dir}")
        worker.run(os.environ.get(F.BASE_URL_ENV) or None, max_attempts=args.max_attempts)
    except UserError as exc:
        log(f"worker stopped: {exc}")
        return 2
    log(f"worker {os.getpid()} stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
