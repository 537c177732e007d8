# ONNX export: `python -m rockrl.export [checkpoint=PATH] [out=FILE.onnx]` (rockrl/export.py). Config of the export
# entry point only: the policy's own config comes from its checkpoint, so no group of conf/config.yaml composes here.
defaults:
  - override hydra/job_logging: disabled    # writes only out
  - override hydra/hydra_logging: disabled
  - _self_

checkpoint: null       # a rockrl.train checkpoint (.pt); null = the shipped policy (rockrl.evaluate.SHIPPED_POLICY)
out: null              # FILE.onnx; null = outputs/export/<checkpoint name>.onnx
samples: 4096          # sample observations of the ONNX-vs-torch check
atol: 1.0e-4           # largest allowed difference of the [-1, 1] command (and of the m/s speed)

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
