# Asynchronous DAgger (paper §V, Algorithm 1) — the small default, sized for a 2-core laptop
# (a few minutes, including the final evaluation). `preset=paper` switches to the paper's
# settings (RMSProp lr 1e-4, L2 lambda 0.1, no expert mixing, a long run).
defaults:
  - _self_
  - env: grid              # grid (the paper's, config/env/grid.yaml) | se2 (the SE(2) robot)
  - preset: null

collector:
  mode: async              # async (MultiAsyncCollector) | sync | single (one process)
  backend: local           # where the workers run (docs/scaling.md): local (processes here) |
                           # ray (Ray actors) | distributed (torch.distributed ranks)
  num_workers: 2
  window: 5                # j_max: steps per learner per update (truncated BPTT 5, FF batch 5)
  total_frames: 300000
  ray:                     # backend=ray (pip install memnav_rl[ray])
    address: null          # null: start a local Ray instance | auto, host:6379: join a cluster
    num_cpus: null         # CPUs of a local instance (null: all)
    cpus_per_worker: 1     # CPUs each actor reserves
  distributed:             # backend=distributed
    launcher: mp           # mp (processes here) | submitit (SLURM jobs) | submitit_delayed
    tcp_port: null         # rank 0's port (null: a free one for mp, 10003 for SLURM)
    slurm: {}              # submitit executor parameters: timeout_min, slurm_partition, ...

model:
  arch: dnc_reg            # ff | lstm | dnc | dnc_reg
  hidden: 128

optim:
  name: adam               # rmsprop (paper) | adam
  lr: 2.0e-3               # with cosine decay and 64 envs per worker (docs/training.md); the
                           # reproduction study's fast protocol pins its 1e-3, constant
  max_grad_norm: 1.0       # null: no clipping
  decay: cosine            # null: a constant lr (the paper) | cosine | linear: from lr down to
  decay_end: 0.0           # decay_end x lr at collector.total_frames (docs/training.md)

loss:
  l2_lambda: 10.0          # dnc_reg only (other archs have no L2 group); null: the policy's
                           # own, the paper's 0.1. 10 under the mean: the reproduction study's
                           # lambda sweep (docs/reproduction.md, "The regularization question")
  l2_norm: mean            # sum: lambda sum theta^2 | half_sum: lambda/2 sum theta^2 | mean: lambda
                           # mean theta^2 over the group | decoupled: AdamW weight decay lambda
  l2_group: auto           # auto: the policy's own group (dnc_reg) | lstm: the LSTM layer (lstm arch)
  mask_unreachable: true
  reduction: window        # window: sum over each learner's j_max steps (Alg. 1) | step: mean
  continuous: null         # env=se2 env.action=continuous: null (the head's own NLL: gaussian_nll,
                           # mixture_nll for env.continuous_head=mixture, anchored_nll for
                           # anchored) | gaussian_nll | mse | mixture_nll (anchored)
  beta:                    # expert share of the acting policy, linear in frames
    start: 1.0             # the expert drives first, so episodes reach the U's far end
    end: 0.0               # ... then only the policy acts (the paper's beta = 0)
    frames: 100000
  noise: 0.0               # probability per step that the acting action is a uniform random
                           # one instead (DART-style noise injection; 0: the paper), or
                           # {start, end, frames}: linear in frames, as beta
  noise_on: all            # all: any acting step | expert: only the steps the expert was to
                           # act (DART's form: the noise fades with beta)

logger:
  backend: csv             # csv | tensorboard | wandb | "" (none)
  exp_name: null           # default: dagger_<arch>
  log_dir: runs
  log_every: 20            # updates between logged scalars
  validate_every: 50000    # frames between validations (and checkpoints)
  progress_bar: true

target:                  # a policy that works: end training at the first validation that
  success: null            # reaches this success (e.g. 0.95; null: train to total_frames) ...
  key: success             # ... on this validation key: success (all validation maps) |
                           # success_cul_de_sac | success_parallel_walls (env=grid)

eval:
  set: interp              # evaluate the best checkpoint on this test set at the end
  enabled: true
