# tailq report: side-by-side tables (Table I 1d, Table II 2d) and figures of several runs.
# The evaluation settings (levels, intervals, bootstrap ...) are evaluate.yaml's: runs given
# without an evaluation are evaluated with them.
defaults:
  - evaluate
  - _self_

runs: ???  # eval dirs (with metrics.json), training run dirs or sweep dirs, as a list [a,b]
run: null  # unused here: see runs
tag: report  # report dir: <paths.root>/report/<stamp>-<tag>-<k>
