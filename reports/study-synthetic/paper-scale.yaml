# The paper-scale version of the study (for GPUs; not run here, no GPU was measured): one
# LINEMOD object (BOP layout, here object 1) at 512x512, 20 epochs of search and 20 of
# retraining (the paper's section 4.1), its two budgets, all three gates and the random arm
# (uniform under each budget: trained only), three seeds: 24 runs.
# archtools study reports/study-synthetic/paper-scale.yaml --out runs/study-linemod
# (jobs: 1, the runs take turns on the GPU). The expected GPU time is in the README.
name: study-linemod (512x512, 10 and 5 GFLOPs)
gates: [polarized, softmax, sigmoid, random]
budgets_gflops: [10, 5]
seeds: [0, 1, 2]
common:
  resolution: 512x512
  data: {dir: lm, layout: bop, object: 1, split: test}   # as the README's LINEMOD search
  device: cuda
search:
  epochs: 20
train:
  epochs: 20
eval:   # give a split the runs did not train on, where the data set has one
  data: lm
  layout: bop
  split: test
  n: null
jobs: 1
