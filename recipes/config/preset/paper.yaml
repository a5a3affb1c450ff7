# @package _global_
# The paper's settings (§V, §VII-C): RMSProp lr 1e-4, truncated BPTT 5 (FF batch 5),
# actions sampled from the current policy (beta = 0), no gradient clipping, no replay, a
# constant learning rate.
# Not sized for a laptop: expect hours on a few cores.
collector:
  window: 5
  total_frames: 20000000
optim:
  name: rmsprop
  lr: 1.0e-4
  decay: null              # a constant learning rate
  max_grad_norm: null
loss:
  l2_lambda: 0.1
  beta:
    start: 0.0
    end: 0.0
    frames: 1
logger:
  validate_every: 500000
