# The paper's grid world (GridNavEnv + AStarExpert), the default `env`.
name: grid
train_maps: train        # paper Table I: lengths 2..20 even, 4 orientations, both kinds
envs_per_worker: 64      # B learners per worker process (128 learners in all; docs/training.md,
                         # "Time to a trained policy": 16 before, the reproduction study's setting)
max_steps: 200           # step limit of a training episode
val_maps: train          # greedy validation on a fixed set of maps
val_stride: 1            # every map of that set (80 maps; the study validates on every 2nd)
val_max_steps: 200
eval_kind: null          # the final evaluation on one kind only: cul_de_sac | parallel_walls (null: both)
seed: 0
