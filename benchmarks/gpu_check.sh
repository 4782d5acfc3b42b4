#!/usr/bin/env bash
# The prepared GPU check (docs/experiments.md, "On one GPU"):
#
#     benchmarks/gpu_check.sh OUT_DIR
#
# in at most GPU_CHECK_BUDGET_S seconds (default 480: 8 minutes on one H100), one section after
# the other, each under its own time limit:
#   1. the GPU-marked tests (pytest -m gpu tests/test_gpu.py; they skip on the CPU);
#   2. Table C.1 training agent-steps/s for 1, 8 and 24 lanes (`vsfl bench lanes`), with the
#      thesis' grid (720 M agent-steps) projected from the 24-lane rate and the goal (300 k/s);
#   3. V-SFL against DR, 3 seeds each, as one grid (`vsfl train --method dr,v-sfl`), for as many
#      training steps per seed as the rest of the budget allows at the measured rate (time-boxed:
#      the run is interrupted at the limit, keeping what it wrote), then `vsfl plot`;
# and writes OUT_DIR/gpu_check.json (every figure, the device, the versions, each section's exit
# status and seconds) with the plots (OUT_DIR/lanes.png, OUT_DIR/compare-plots/*.png).
#
# From a bare machine with jax (and its CUDA plugin) installed and no network: vsfl runs from
# this source tree (PYTHONPATH=src, nothing installed over the machine's jax); the other packages
# vsfl needs that are missing are installed from GPU_CHECK_WHEELS, a folder of wheels carried
# beside the tree (`benchmarks/gpu_wheels.sh DIR` fills one where there is a network), with the
# machine's jax and jaxlib held at their versions.
#
# Environment:
#   GPU_CHECK_BUDGET_S   the whole check's seconds (default 480)
#   GPU_CHECK_PRESET     paper (default: Table C.1 sizes) or tiny (a dry run; with ALLOW_CPU)
#   GPU_CHECK_ALLOW_CPU  1: run even when JAX's backend is the CPU (else refused: no GPU figure)
#   GPU_CHECK_LANES      lane counts of section 2, measured in this order (default 24,8,1: the goal's
#                        figure first, so that a section cut at its limit loses the small ones)
#   GPU_CHECK_WHEELS     wheel folder for missing packages (default benchmarks/wheels if present)
#   PYTHON               the interpreter (default python3)
set -uo pipefail

if [ $# -ne 1 ]; then
    echo "usage: benchmarks/gpu_check.sh OUT_DIR" >&2
    exit 2
fi
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
OUT="$1"
mkdir -p "$OUT" || { echo "gpu_check: cannot create $OUT" >&2; exit 2; }
OUT="$(cd "$OUT" && pwd)"
PY="${PYTHON:-python3}"
BUDGET="${GPU_CHECK_BUDGET_S:-480}"
PRESET="${GPU_CHECK_PRESET:-paper}"
LANES="${GPU_CHECK_LANES:-24,8,1}"
WHEELS="${GPU_CHECK_WHEELS:-$ROOT/benchmarks/wheels}"
START=$(date +%s)
export PYTHONPATH="$ROOT/src${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONWARNINGS="${PYTHONWARNINGS:-ignore}" TF_CPP_MIN_LOG_LEVEL="${TF_CPP_MIN_LOG_LEVEL:-2}"
cd "$ROOT" || exit 2
LOG="$OUT/gpu_check.log"
: > "$LOG"

say() { echo "gpu_check [$(( $(date +%s) - START ))s] $*" | tee -a "$LOG" >&2; }
left() { echo $(( BUDGET - ($(date +%s) - START) )); }
vsfl() { "$PY" -m vsfl.cli "$@"; }
# status NAME RC SECONDS: one section's outcome, for the JSON
status() { printf '{"rc": %s, "seconds": %s}\n' "$2" "$3" > "$OUT/$1.status.json"; }

case "$PRESET" in paper|tiny|cpu) ;; *) echo "gpu_check: GPU_CHECK_PRESET must be paper, cpu or tiny" >&2; exit 2;; esac

# ---------------------------------------------------------------- 0. packages, device, versions
missing=$("$PY" - "$ROOT/pyproject.toml" <<'EOF'
import re, sys, tomllib
from importlib import metadata
project = tomllib.loads(open(sys.argv[1]).read())["project"]
wanted = list(project["dependencies"]) + ["pytest==" + next(r.split("==")[1] for r in project["optional-dependencies"]["test"] if r.startswith("pytest=="))]
for requirement in wanted:
    name = re.split(r"[\[<>=!~ ]", requirement, maxsplit=1)[0]
    if name in ("jax", "jaxlib"):
        continue  # the machine's own, never replaced
    try:
        metadata.version(name)
    except metadata.PackageNotFoundError:
        print(requirement)
EOF
) || { echo "gpu_check: $PY cannot read pyproject.toml (Python >= 3.11 needed)" >&2; exit 2; }
if [ -n "$missing" ]; then
    say "installing the missing packages: $(echo $missing | tr '\n' ' ')"
    "$PY" -c "import jax, jaxlib; print(f'jax=={jax.__version__}'); print(f'jaxlib=={jaxlib.__version__}')" \
        > "$OUT/constraints.txt" || { echo "gpu_check: jax is not importable with $PY" >&2; exit 2; }
    if [ -d "$WHEELS" ]; then source=(--no-index --find-links "$WHEELS"); else source=(); fi
    # shellcheck disable=SC2086
    "$PY" -m pip install -q "${source[@]}" -c "$OUT/constraints.txt" $missing >> "$LOG" 2>&1 \
        || { echo "gpu_check: installing $missing failed (see $LOG; GPU_CHECK_WHEELS=$WHEELS)" >&2; exit 2; }
fi
"$PY" - "$OUT/environment.json" <<'EOF' || { echo "gpu_check: vsfl does not import (see above)" >&2; exit 2; }
import json, platform, subprocess, sys
import jax, jaxlib
import vsfl
from vsfl.bench.lanes import device_description
from importlib import metadata
plugins = {}
for name in ("jax-cuda12-plugin", "jax-cuda12-pjrt", "jax-cuda13-plugin", "jax-cuda13-pjrt"):
    try:
        plugins[name] = metadata.version(name)
    except metadata.PackageNotFoundError:
        pass
try:
    smi = subprocess.run(["nvidia-smi", "--query-gpu=name,memory.total,driver_version", "--format=csv,noheader"],
                         capture_output=True, text=True, timeout=20).stdout.strip()
except (OSError, subprocess.SubprocessError):
    smi = None
import tomllib
deps = tomllib.loads(open("pyproject.toml").read())["project"]["dependencies"]
tested = next(d for d in deps if d.startswith("jax>") or d.startswith("jax=")).split("jax", 1)[1]
try:
    from packaging.specifiers import SpecifierSet
    in_range = jax.__version__ in SpecifierSet(tested)
except ImportError:
    in_range = None  # packaging is not installed: not checked
env = {"python": platform.python_version(), "jax": jax.__version__, "jaxlib": jaxlib.__version__, "plugins": plugins,
       "vsfl": vsfl.__version__, "backend": jax.default_backend(), "device": device_description(),
       "nvidia_smi": smi, "jax_tested_range": tested,
       "jax_in_tested_range": in_range}
json.dump(env, open(sys.argv[1], "w"), indent=1)
print(json.dumps(env))
EOF
backend=$("$PY" -c "import json; print(json.load(open('$OUT/environment.json'))['backend'])")
say "environment: $(cat "$OUT/environment.json" | tr -d '\n')"
if [ "$backend" = "cpu" ] && [ "${GPU_CHECK_ALLOW_CPU:-0}" != "1" ]; then
    echo "gpu_check: JAX computes on the CPU here (no GPU backend: is the CUDA plugin installed?); set GPU_CHECK_ALLOW_CPU=1 for a dry run" >&2
    exit 2
fi

# ---------------------------------------------------------------- 1. the GPU-marked tests
limit=$(( BUDGET / 4 ))
say "1. GPU-marked tests (at most ${limit}s)"
t=$(date +%s)
timeout -s INT "$limit" "$PY" -m pytest -m gpu tests/test_gpu.py -p no:cacheprovider -q -rs \
    --junitxml="$OUT/tests.xml" >> "$LOG" 2>&1
rc=$?
status tests "$rc" $(( $(date +%s) - t ))
say "   tests: exit $rc"

# ---------------------------------------------------------------- 2. agent-steps/s for 1, 8, 24 lanes
limit=$(( $(left) * 2 / 5 ))
say "2. agent-steps/s for lanes $LANES at the $PRESET preset (at most ${limit}s)"
t=$(date +%s)
timeout -s INT "$limit" "$PY" -m vsfl.cli bench lanes --lanes "$LANES" --method dr --preset "$PRESET" \
    --json "$OUT/lanes.json" --plot "$OUT/lanes.png" >> "$LOG" 2>&1
rc=$?
status lanes "$rc" $(( $(date +%s) - t ))
say "   lanes: exit $rc"

# ---------------------------------------------------------------- 3. V-SFL against DR, 3 seeds each
# Steps per seed from the measured per-lane rate (the smallest lane count >= 3, whose per-lane
# rate is the lowest), halved for V-SFL's scoring and the evaluations, after the compile time
# of two methods (the grid) and one evaluator; whole iterations, at least one, at most the preset's budget.
remaining=$(( $(left) - 20 ))
read -r steps eval_every < <("$PY" - "$OUT/lanes.json" "$PRESET" "$remaining" <<'EOF'
import json, sys
from vsfl.experiments.presets import get_preset
preset = get_preset(sys.argv[2])
config = preset.ppo_config()
remaining = float(sys.argv[3])
try:
    results = json.load(open(sys.argv[1]))["results"]
    pick = next((r for r in results if r["lanes"] >= 3), results[-1])
    per_lane, compile_s = pick["agent_steps_per_s_per_lane"], pick["first_chunk_s"]
except (OSError, ValueError, KeyError, IndexError, StopIteration):
    per_lane, compile_s = 0.0, 0.0
train_s = max(0.0, remaining - 3 * compile_s)
iterations = max(1, min(int(per_lane * train_s * 0.5) // config.batch_size, preset.steps // config.batch_size))
print(iterations * config.batch_size, max(1, iterations // 4))
EOF
)
say "3. V-SFL vs DR, 3 seeds each: $steps training steps per seed, evaluation every $eval_every iterations (at most ${remaining}s)"
t=$(date +%s)
timeout -s INT "$remaining" "$PY" -m vsfl.cli train --method dr,v-sfl --seeds 3 --preset "$PRESET" --steps "$steps" \
    --eval-every "$eval_every" --out "$OUT/compare" --quiet >> "$LOG" 2>&1
rc=$?
status compare "$rc" $(( $(date +%s) - t ))
say "   compare: exit $rc"
"$PY" -m vsfl.cli plot "$OUT/compare" --out "$OUT/compare-plots" >> "$LOG" 2>&1
rc=$?
status plot "$rc" 0
say "   plots: exit $rc"

# ---------------------------------------------------------------- the record
"$PY" - "$OUT" "$PRESET" "$BUDGET" "$steps" "$(( $(date +%s) - START ))" <<'EOF'
import json, sys
import xml.etree.ElementTree as ET
from pathlib import Path
out, preset, budget, steps, total = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])

def load(name):
    try:
        return json.loads((out / name).read_text())
    except (OSError, ValueError):
        return None

tests = load("tests.status.json") or {}
try:
    suite = ET.parse(out / "tests.xml").getroot()
    suite = suite if suite.tag == "testsuite" else suite.find("testsuite")
    tests.update({k: int(suite.get(k, 0)) for k in ("tests", "failures", "errors", "skipped")})
    tests["cases"] = [{"name": c.get("name"), "outcome": "failed" if c.find("failure") is not None or c.find("error") is not None
                       else "skipped" if c.find("skipped") is not None else "passed",
                       "detail": next((e.get("message") for e in c if e.tag in ("failure", "error", "skipped")), None)}
                      for c in suite.iter("testcase")]
except (OSError, ET.ParseError, AttributeError):
    pass
compare = load("compare.status.json") or {}
compare.update({"methods": ["dr", "v-sfl"], "seeds": 3, "steps_per_seed": steps,
                "summary": load("compare-plots/summary.json"),
                "plots": sorted(str(p.relative_to(out)) for p in (out / "compare-plots").glob("*.png"))})
record = {"preset": preset, "budget_s": budget, "total_s": total, "environment": load("environment.json"),
          "tests": tests, "lanes": {**(load("lanes.status.json") or {}), **(load("lanes.json") or {})},
          "compare": compare, "plot": load("plot.status.json"),
          "plots": sorted(str(p.relative_to(out)) for p in out.rglob("*.png"))}
(out / "gpu_check.json").write_text(json.dumps(record, indent=1) + "\n")
lanes = record["lanes"].get("results") or []
print("gpu_check: " + ", ".join(f"{r['lanes']} lanes {r['agent_steps_per_s']:,.0f} agent-steps/s" for r in lanes)
      + f"; tests {tests.get('tests', 0) - tests.get('failures', 0) - tests.get('errors', 0) - tests.get('skipped', 0)} passed,"
      f" {tests.get('failures', 0) + tests.get('errors', 0)} failed, {tests.get('skipped', 0)} skipped; {total} s; {out / 'gpu_check.json'}")
EOF
