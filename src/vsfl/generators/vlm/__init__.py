"""VLM level generation (thesis §4.2, Appendix A) and VLM scoring (§5.4).

Modules, each with one job:

- `prompts`  prompt variants read from ``vsfl/data/prompts`` (naive, variation, ..., shift, rotate)
- `schemas`  JSON schemas of the replies; `gbnf` compiles them to llama.cpp grammars
- `client`   one client for any OpenAI-compatible chat endpoint (retries, dialects, cost)
- `embedded` the offline default: Gemma 3 270M behind llama-cpp-python's server
- `session`  opening a remote or embedded model for a run
- `parse`    replies -> `Level` or a rejection reason; evaluator replies -> score
- `pool`     the append-only JSONL pool store (`PoolWriter`, `load_pool`)
- `run`      filling a pool (VLM or non-VLM generators), resumable
- `evaluate` the evaluator loop and its histogram

Only `load_pool` and `PoolWriter` are re-exported here; import the rest from their modules.
"""

from vsfl.generators.vlm.pool import PoolWriter, load_pool

__all__ = ["PoolWriter", "load_pool"]
