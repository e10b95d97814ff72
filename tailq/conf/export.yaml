# tailq export: a run's quantile function, normalisation inside, as ONNX (format=onnx) or
# TorchScript (format=torchscript), with a JSON sidecar; checked against the PyTorch model on the
# run's test split. See docs/export.md.
defaults:
  - schema/export@_here_
  - paths: default
  - _self_
