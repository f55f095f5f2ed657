# The committed CPU-sized study (README "Comparing the gates"): the three gates and the random
# arm (architectures drawn uniformly under the same budget), one budget, three seeds, on the
# synthetic scenes at 64x64, in the demo's restricted space (four candidates of very different
# cost on every layer, all four fusions) with the demo's architecture learning rate and eps end
# (archtools/search/demo.py), so that a short search converges. Each fitted architecture is
# retrained with the default training recipe unchanged (streamed scenes, one-cycle to 4e-3,
# 2400 steps of 16: 38,400 scenes, the fusion's projections balanced on the first batch),
# under two hours for the 12 runs on this 2-core machine (README), and scored on 200 scenes
# of the test range.
name: study-synthetic (64x64, restricted space, 0.03 GFLOPs)
gates: [polarized, softmax, sigmoid, random]
budgets_gflops: [0.03]
seeds: [0, 1, 2]
common:
  resolution: 64x64
  num_threads: 1
search:
  candidates: [k3_e1_g3, k3_e3_g5, k5_e6_g3, skip]
  steps: 80
  batch_size: 2
  train_size: 48
  val_size: 24
  lr_arch_start: 0.05
  lr_arch_end: 0.002
  eps_end: 0.01
  checkpoint_every: 20
train:
  steps: 2400
  batch_size: 16
  val_size: 100
  checkpoint_every: 400
eval:
  n: 200
jobs: 2
