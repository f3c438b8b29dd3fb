# python examples/meta_lfo.py [key=value ...], e.g. lfo.lr=1e-3 model=hdt-medium suite=metaworld-ml45
defaults:
  - common
  - training: small       # training preset: paper, small (2-core CPU), tiny (smoke test)
  - model: hdt-small      # model preset (hdt, hdt-small, hdt-ia3, pdt, dt, ...); model/backbone=torchrl_gpt2 swaps its backbone
  - _self_

run_dir: runs/meta_lfo    # data, checkpoints, CSV logs, results and the plot
budget: 0                 # online episodes per task and seed, a multiple of lfo.episodes_per_iteration (0: the preset's)
