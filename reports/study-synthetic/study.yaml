# The committed CPU-sized study (README "Comparing the gates"): all three gates, one budget,
# three seeds, on the synthetic scenes at 64x64, in the demo's restricted space (four
# candidates of very different cost on every layer, all four fusions) with the demo's
# architecture learning rate and eps end (archtools/search/demo.py), so that a short search
# converges. Sized for about half an hour on a busy 2-core machine (README).
name: study-synthetic (64x64, restricted space, 0.03 GFLOPs)
gates: [polarized, softmax, sigmoid]
budgets_gflops: [0.03]
seeds: [0, 1, 2]
common:
  resolution: 64x64
  batch_size: 2
  train_size: 48
  val_size: 24
  num_threads: 1
search:
  candidates: [k3_e1_g3, k3_e3_g5, k5_e6_g3, skip]
  steps: 80
  lr_arch_start: 0.05
  lr_arch_end: 0.002
  eps_end: 0.01
  checkpoint_every: 20
train:
  steps: 120
  checkpoint_every: 40
eval:
  n: 48
jobs: 3
