# tailq synth: write known-truth recordings in the exact highD CSV format.
# Generator parameters (params.*) are listed by `tailq synth --cfg job`; see docs/synthetic.md.
defaults:
  - schema/synth@_here_
  - paths: default
  - _self_
