# The paper's grid world (GridNavEnv + AStarExpert), the default `env`.
name: grid
train_maps: train        # paper Table I: lengths 2..20 even, 4 orientations, both kinds
envs_per_worker: 16      # B learners per worker process (32 learners in all)
max_steps: 200           # step limit of a training episode
val_maps: train          # greedy validation on a fixed set of maps
val_stride: 2            # every 2nd map of that set (40 maps)
val_max_steps: 200
eval_kind: null          # the final evaluation on one kind only: cul_de_sac | parallel_walls (null: both)
seed: 0
