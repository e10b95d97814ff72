# tailq report: side-by-side tables (Table I 1d, Table II 2d) and figures of several runs.
# The evaluation settings (levels, intervals, bootstrap ...) are evaluate's: runs given
# without an evaluation are evaluated with them.
defaults:
  - schema/report@_here_
  - paths: default
  - quantiles: paper
  - _self_

levels: ${quantiles.levels}
