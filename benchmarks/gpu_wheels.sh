#!/usr/bin/env bash
# benchmarks/gpu_wheels.sh DIR [PYTHON_VERSION]: where there is a network, download the wheels
# that benchmarks/gpu_check.sh installs offline on a GPU machine that already has jax: vsfl's
# dependencies and pytest for CPython PYTHON_VERSION (default 3.12) on x86-64 Linux, less what
# the machine's jax brings (jax, jaxlib, its CUDA plugin and libraries, numpy, scipy, ml_dtypes,
# opt_einsum). Carry DIR beside the tree and point GPU_CHECK_WHEELS at it.
set -euo pipefail
if [ $# -lt 1 ]; then
    echo "usage: benchmarks/gpu_wheels.sh DIR [PYTHON_VERSION]" >&2
    exit 2
fi
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
DIR="$1"
VERSION="${2:-3.12}"
PY="${PYTHON:-python3}"
mkdir -p "$DIR"
mapfile -t wanted < <("$PY" - "$ROOT/pyproject.toml" <<'PYEOF'
import sys, tomllib
project = tomllib.loads(open(sys.argv[1]).read())["project"]
for requirement in project["dependencies"]:
    if not requirement.startswith(("jax>", "jax=", "jaxlib")):
        print(requirement)
print(next(r for r in project["optional-dependencies"]["test"] if r.startswith("pytest==")))
PYEOF
)
"$PY" -m pip download -q -d "$DIR" --only-binary=:all: --python-version "$VERSION" --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    "${wanted[@]}"
for prefix in jax- jaxlib- jax_cuda jax_plugins nvidia_ numpy- scipy- ml_dtypes- opt_einsum-; do
    rm -f "$DIR"/${prefix}*.whl
done
du -sh "$DIR"
