# The velocity-actuated robot in SE(2) (docs/se2.md): SE2NavEnv + SE2Expert on the same maps.
# `env=se2` trains on it; the final evaluation uses evaluate_se2 on eval.set's maps with the
# SE(2) step limits (interp 400, extrap 1500).
name: se2
action: primitives       # primitives: Categorical(7) motion primitives, cross-entropy DAgger
                         # continuous: (v, omega) in a Bounded box, loss.continuous objective
continuous_head: gaussian  # env.action=continuous: gaussian (one N(loc, scale^2), the mean can
                         # fall between the expert's modes) | mixture (components Gaussians,
                         # greedy = the most probable one's mean; loss mixture_nll) |
                         # anchored (one component per primitive, its mean the primitive's
                         # (v, omega) plus a residual that starts at 0; loss mixture_nll)
components: 5            # the mixture's K (continuous_head=mixture only)
expert: pursuit          # the teacher of training: pursuit (SE2Expert, pure pursuit along the
                         # A* path) | lattice (SE2LatticeExpert, plans in the primitives)
train_maps: train        # the same MapSpecs as the grid env
train_kind: null         # null: both kinds | cul_de_sac | parallel_walls (training and validation)
eval_kind: null          # the final evaluation on one kind only (null: both)
envs_per_worker: 16
max_steps: 400           # the expert's longest train episode takes 131 steps
val_maps: train
val_stride: 2
val_max_steps: 400
seed: 0
dt: 0.5                  # seconds per step
v_max: 1.0               # m/s, v in [0, v_max]
w_max: 1.5707963267948966  # rad/s (pi / 2), omega in [-w_max, w_max]
robot_radius: 0.25       # m, the disc robot
goal_radius: 0.5         # m
start_heading: goal      # goal | random
start_offsets: null      # training maps only: null (the maps' own start, 3 cells before the
                         # obstacle) | a list, e.g. [2, 3, 4]: each map once per offset
