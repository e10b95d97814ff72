#!/usr/bin/env bash
# The main job on the embedded default: known-truth recordings -> prepared dataset -> the paper's
# six 1D methods (and tailq's non-crossing QR) -> Table I with oracle ratios and figures ->
# closed-loop rollouts of QR.
set -euo pipefail
cd "$(dirname "$0")/.."
export PATH="$PWD/.venv/bin:$PATH"
root=${TAILQ_DEMO_ROOT:-demo_outputs}
epochs=${TAILQ_DEMO_EPOCHS:-}  # empty: the trainer default
# Run a tailq subcommand, show its stdout, and keep the path of its last `output:` line in $out.
step() { local log; log=$(tailq "$@"); printf '%s\n' "$log"; out=$(sed -n 's/^output: //p' <<< "$log" | tail -n 1); }

echo "== 1/4 prepare: known-truth recordings (data=synthetic) -> versioned dataset"
step prepare paths.root="$root"
dataset=$out

echo "== 2/4 train: experiment=table1: QR, DGP, ANF-affine, ANF-nlsq, AQF-affine, AQF-nlsq and"\
  "QR-noncrossing (${epochs:-the default} epochs; one Hydra sweep through the joblib launcher, 2"\
  "jobs at a time)"
# A failed job fails its sweep (exit 2), and set -e stops the demo there.
step train -m experiment=table1 hydra/launcher=local hydra.launcher.n_jobs=2 dataset="$dataset" \
  paths.root="$root" ${epochs:+trainer.epochs="$epochs"} progress=false
sweep=$out

echo "== 3/4 report: Table I with oracle ratios, calibration and figures"
step report "runs=[$sweep]" paths.root="$root" progress=false
report=$out

echo "== 4/4 rollout: QR in closed loop at alpha = 0.5, 0.75, 0.95, 0.99 (+ sampled, IDM)"
qr_run=$(find "$sweep" -maxdepth 1 -type d -name '*-QR-1d-*' | head -n 1)
step rollout run="'$qr_run'" paths.root="$root" rollout.scenarios=20 progress=false
rollout=$out

echo
echo "dataset: $dataset"
echo "sweep:   $sweep"
echo "report:  $report"
echo "rollout: $rollout"
echo "output: $report"
