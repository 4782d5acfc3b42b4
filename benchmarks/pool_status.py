"""Print the "Status" section of src/vsfl/data/pools/README.md from a generation log.

    python benchmarks/pool_status.py src/vsfl/data/pools/default.log.jsonl

Reads every attempt record (`docs/vlm.md`): accepted and rejected counts, the generation
sessions (attempts more than 30 minutes apart start a new one) and their wall time, latency,
tokens, and the blocks and eliminable blocks per accepted level.
"""

import json
import statistics
import sys
from collections import Counter
from datetime import datetime, timedelta

if len(sys.argv) != 2:
    sys.exit("usage: python benchmarks/pool_status.py LOG.jsonl")
try:
    with open(sys.argv[1]) as log:
        lines = log.read().splitlines()
except OSError as exc:
    sys.exit(f"pool_status: cannot read {sys.argv[1]}: {exc.strerror}")
recs = []
for number, line in enumerate(lines, start=1):
    if not line.strip():
        continue
    try:
        recs.append(json.loads(line))
    except json.JSONDecodeError as exc:
        sys.exit(f"pool_status: {sys.argv[1]}, line {number}: not a JSON record ({exc.msg})")
if not recs:
    sys.exit(f"pool_status: {sys.argv[1]} holds no attempt records")
missing = next(((n, k) for n, r in enumerate(recs, 1) for k in ("status", "reason", "created_at")
                if not isinstance(r, dict) or k not in r), None)
if missing:
    sys.exit(f"pool_status: {sys.argv[1]}, record {missing[0]}: no {missing[1]!r} field (not a generation log?)")
acc = [r for r in recs if r["status"] == "accepted"]
rej = Counter(r["reason"] for r in recs if r["status"] != "accepted")
times = sorted(datetime.fromisoformat(r["created_at"]) for r in recs)
sessions, start, prev = [], times[0], times[0]
for t in times[1:]:
    if t - prev > timedelta(minutes=30):
        sessions.append((start, prev)); start = t
    prev = t
sessions.append((start, prev))
hours = sum((b - a).total_seconds() for a, b in sessions) / 3600
fmt = lambda t: t.strftime("%Y-%m-%dT%H:%M:%SZ")
lat = [r["latency_s"] for r in recs if r.get("latency_s") is not None]
blocks = Counter(len(r["level"]["block"]) for r in acc)
eli = Counter(sum(r["level"]["eli"][:len(r["level"]["block"])]) for r in acc)
print(f"- As of {fmt(times[-1])}: **{len(acc)} accepted levels** from {len(recs)} attempts ({len(recs) - len(acc)} rejected: "
      + ", ".join(f"{k} {v}" for k, v in rej.most_common()) + ").")
print(f"- Generation time so far {hours:.2f} h in {len(sessions)} sessions (" + "; ".join(f"{fmt(a)} to {fmt(b)}" for a, b in sessions)
      + f"), {len(acc) / hours:.0f} accepted levels per hour; per attempt mean {statistics.mean(lat):.1f} s, median {statistics.median(lat):.1f} s"
      + " (two servers at nice 10 on the 2-core CPU, often beside other jobs).")
print(f"- Tokens: {sum(r.get('prompt_tokens') or 0 for r in recs)} in (the prompt, about 744 tokens per attempt, is served from llama.cpp's prefix cache), "
      f"{sum(r.get('completion_tokens') or 0 for r in recs)} out.")
print("- Blocks per level: " + ", ".join(f"{k}: {blocks[k]}" for k in sorted(blocks)) + ".")
print("- Eliminable blocks per level: " + ", ".join(f"{k}: {eli[k]}" for k in sorted(eli)) + ".")
