# python examples/meta_il.py [key=value ...], e.g. il.lr=1e-3 il.iterations=100
defaults:
  - common
  - training: small       # training preset: paper, small (2-core CPU), tiny (smoke test)
  - model: hdt-small      # model preset; model/backbone=torchrl_gpt2 swaps its backbone
  - _self_

run_dir: runs/meta_lfo    # shares the data and the offline checkpoints of examples/meta_lfo.py
