#!/usr/bin/env bash
# The main job on the embedded default: known-truth recordings -> prepared dataset -> the paper's
# six 1D methods (and tailq's non-crossing QR) -> Table I with oracle ratios and figures ->
# closed-loop rollouts of QR.
set -euo pipefail
cd "$(dirname "$0")/.."
export PATH="$PWD/.venv/bin:$PATH"
root=${TAILQ_DEMO_ROOT:-demo_outputs}
epochs=${TAILQ_DEMO_EPOCHS:-20}
# Run a tailq subcommand, show its stdout, and keep the path of its last `output:` line in $out.
step() { local log; log=$(tailq "$@"); printf '%s\n' "$log"; out=$(sed -n 's/^output: //p' <<< "$log" | tail -n 1); }

echo "== 1/4 prepare: known-truth recordings (data=synthetic) -> versioned dataset"
step prepare paths.root="$root"
dataset=$out

echo "== 2/4 train: QR, DGP, ANF-affine, ANF-nlsq, AQF-affine, AQF-nlsq, QR-noncrossing"\
  "($epochs epochs, 2 at a time)"
printf '%s\n' "model=qr" "model=dgp" "model=anf coupling=affine" "model=anf coupling=nlsq" \
  "model=aqf coupling=affine" "model=aqf coupling=nlsq" "model=qr model.hparams.noncrossing=true" |
  xargs -P 2 -I{} bash -o pipefail -c "tailq train dataset=$dataset paths.root=$root \
    trainer.epochs=$epochs progress=false {} | sed -n 's/^output: //p'" > "$root/demo_runs.txt"
[ "$(wc -l < "$root/demo_runs.txt")" -eq 7 ] || { echo "error: a training run failed" >&2; exit 1; }
runs=$(paste -sd, "$root/demo_runs.txt")

echo "== 3/4 report: Table I with oracle ratios, calibration and figures"
step report "runs=[$runs]" paths.root="$root" progress=false
report=$out

echo "== 4/4 rollout: QR in closed loop at alpha = 0.5, 0.75, 0.95, 0.99 (+ sampled, IDM)"
qr_run=$(grep -- '-QR-1d-' "$root/demo_runs.txt" | head -n 1)
step rollout run="'$qr_run'" paths.root="$root" rollout.scenarios=20 progress=false
rollout=$out

echo
echo "dataset: $dataset"
echo "runs:    $(tr '\n' ' ' < "$root/demo_runs.txt")"
echo "report:  $report"
echo "rollout: $rollout"
echo "output: $report"
