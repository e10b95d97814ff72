#!/usr/bin/env bash
# The paper's experiments in one report: prepare 1D and 2D data -> Table I and Table II sweeps
# (experiment=table1 / table2, through the joblib launcher) -> closed-loop rollouts of QR ->
# one versioned report directory whose README.md indexes every table and figure.
#   SIZE=smoke|full   smoke: a minute of data, 1 epoch, 5 rollouts (CI); full: the defaults
#   DATA_ROOT=DIR     real highD recordings instead of the known-truth default
set -euo pipefail
cd "$(dirname "$0")/.."
export PATH="$PWD/.venv/bin:$PATH"
size=${SIZE:-smoke}
root=${TAILQ_REPRODUCE_ROOT:-reproduce_outputs}
case "$size" in
  smoke) data_size=(data.recordings=2 data.duration=60); epochs=(trainer.epochs=1); scenarios=5
         duration=3 ;;
  full) data_size=(); epochs=(); scenarios=50; duration=10 ;;
  *) echo "error: SIZE=$size: use SIZE=smoke or SIZE=full" >&2; exit 2 ;;
esac
if [[ -n "${DATA_ROOT:-}" ]]; then
  data=(data=highd data.root="$DATA_ROOT")
else
  data=(data=synthetic "${data_size[@]}")
fi
notes=$(mktemp)
trap 'rm -f "$notes"' EXIT
{
  echo "\`SIZE=$size${DATA_ROOT:+ DATA_ROOT=$DATA_ROOT} make reproduce\` ran these steps"
  echo "(\`scripts/reproduce.sh\`; wall times on $(nproc) cores):"
  echo
  echo "| step | wall s | command |"
  echo "| --- | --- | --- |"
} > "$notes"
# Run a tailq subcommand, time it into the notes, and keep its last `output:` path in $out.
step() {
  local log start=$SECONDS
  log=$(tailq "$@")
  printf '%s\n' "$log"
  out=$(sed -n 's/^output: //p' <<< "$log" | tail -n 1)
  printf '| %s | %d | `tailq %s` |\n' "$1" $((SECONDS - start)) "$*" >> "$notes"
}
common=(paths.root="$root" progress=false)
sweep=(-m hydra/launcher=local hydra.launcher.n_jobs=2 ${epochs[@]+"${epochs[@]}"} "${common[@]}")

echo "== 1/4 prepare: 1D and 2D datasets"
step prepare "${data[@]}" features=1d "${common[@]}"
d1=$out
step prepare "${data[@]}" features=2d "${common[@]}"
d2=$out

echo "== 2/4 train: experiment=table1 (1D) and experiment=table2 (2D)"
step train "${sweep[@]}" experiment=table1 dataset="$d1"
table1=$out
step train "${sweep[@]}" experiment=table2 dataset="$d2"
table2=$out

echo "== 3/4 rollout: QR in closed loop behind logged leaders"
qr_run=$(find "$table1" -maxdepth 1 -type d -name '*-QR-1d-*' | head -n 1)
step rollout run="'$qr_run'" rollout.scenarios="$scenarios" rollout.duration="$duration" \
  "${common[@]}"
rollout=$out

echo "== 4/4 report: Table I, Table II, figures and rollouts in one directory"
step report "runs=[$table1,$table2]" "rollouts=['$rollout']" notes="$notes" "${common[@]}"
report=$out
echo
echo "report: $report/README.md"
echo "output: $report"
