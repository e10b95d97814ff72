#!/usr/bin/env bash
# The main job on the embedded default: known-truth recordings -> prepared dataset -> ...
set -euo pipefail
cd "$(dirname "$0")/.."
export PATH="$PWD/.venv/bin:$PATH"
root=${TAILQ_DEMO_ROOT:-demo_outputs}
last_output() { tail -n 1 | sed -n 's/^output: //p'; }

echo "== prepare: known-truth recordings (data=synthetic) -> versioned dataset"
prepared=$(tailq prepare paths.root="$root" | tee /dev/stderr | last_output)
echo "prepared dataset: $prepared"
