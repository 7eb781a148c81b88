# The BC study: does the latent map make an ACT policy better when the target starts out of view?
# Expert demonstrations of TabletopReach-v1 with the arm turned away (no requested object is in the
# wrist camera's first view), offline maps of every scene, then Map-BC, Image-BC, Point Cloud,
# Uplifted and Proprio-BC, each for every seed with the same demonstrations, ACT (preset=cpu) and
# training steps, evaluated on the 100 training scenes (ID) and the 20 novel ones (OOD).
# Results: docs/results/bc/.
#   python recipes/bc_study/bc_study.py                # about 40 minutes on 2 CPU cores
#   python recipes/bc_study/bc_study.py                # again: finished stages are skipped
#   python recipes/bc_study/bc_study.py report_only=true  # the report of what has finished
# Every stage is a recipe run in a subprocess; its outputs and log live under the run dir.

defaults:
  - bc_study_schema            # every key's type (sbp_rl/train/schemas.py)
  - _self_

seed: 0                        # seed of the demonstrations and the maps
seeds: [0, 1, 2]               # BC seeds (model init, minibatches, dropout): every method runs once per seed
methods: [map_bc, image_bc, point_cloud, uplifted, proprio_bc]  # recipes/bc's model.method values
python: null                   # interpreter of the stages; null: the one running this script
jobs: 2                        # stages run at once (each BC run uses one torch thread)
task: TabletopReach-v1         # the task (it has train / ood scene splits and a scripted expert)
scene_id: null                 # null: every scene of each split; N: train scene N and ood scene N only
report_dir: null               # also copy results.json, tables.md and curves.png here
report_only: false             # write the report from the stages that have finished, run nothing

env:                           # the task as demonstrated and evaluated
  control_mode: pd_ee_delta_pos  # the expert's controller (TCP position steps of up to 0.1 m)
  max_episode_steps: 30        # episode length; SR is success at the last step
  camera_size: 64              # wrist camera width = height (pixels)
  kwargs:                      # gym.make kwargs of the task
    arm_start_yaw: 1.5708      # the first arm joint turned a quarter turn: the wrist camera starts over
                               # the table beside the workspace (the requested object comes into view
                               # after 5 to 15 expert steps)

demos:                         # recipes/collect_demos on the training scenes
  num_episodes: 200            # expert episodes (scenes cycled: 2 per training scene)

maps:                          # recipes/build_maps, once per split (the main job's maps: recipes/quickstart)
  encoder: oracle              # the maps' patch encoder: oracle (the simulator's segmentation names, the
                               # committed study's maps: docs/results/bc) or efficientnet_lite0
  pretrain_ids: [0, 1, 2]      # training scenes fitted jointly with the shared decoder
  num_views: 12                # camera poses per scene
  held_out_views: 2            # of those, views kept out of the fit to score the maps
  image_size: 128              # scan image width = height, pixels
  pretrain_steps: 300          # optimiser steps of the joint grid + decoder pre-training
  new_steps: 200               # optimiser steps fitting the other scenes with the decoder frozen
  grid:                        # the map geometry; BC's mapping.grid gets the same values
    bounds_min: [-0.4, -0.4, -0.02]  # lower corner of the mapped box (m): the tabletop workspace
    bounds_max: [0.3, 0.4, 0.18]     # upper corner (m)
    resolutions: [0.2, 0.1]    # voxel size per level, coarse to fine (m)
    features_per_level: 8      # latent features per level
  decoder:                     # far smaller than the paper's (a departure, for 120 maps on a CPU)
    hidden_dim: 32             # decoder width
    num_layers: 2              # decoder linear layers
  overrides: []                # more build_maps overrides

bc:                            # recipes/bc, the same for every method
  preset: cpu                  # recipes/bc/preset/cpu.yaml: the CPU-sized ACT (docs/bc.md); null: the paper's
  state_keys: [agent/qpos, agent/qvel, extra/tcp_pose]  # proprioception (where the objects are is not in it)
  steps: 3000                  # optimisation steps of every run
  batch_size: 64               # samples per minibatch
  lr: 1.0e-4                   # AdamW learning rate
  map_token:                   # Map-BC's token: the RL study's (docs/ppo.md), on the preset's PointNet
    normalize: true            # LayerNorm on the pooled token
    centroids: 2               # semantic heads whose centroids end the token
    centroid_scale: 100.0      # their softmax scale
    queries: [red cube, blue cylinder]  # the task's object names in the map's text space
    learn_queries: false       # the heads stay on those names
    centroid_lattice: {spacing: 0.02, heights: [0.06]}  # read on a 2 cm lattice 6 cm above the table
    centroid_origin: extra/tcp_pose  # seen from the gripper: each the offset to its object
    centroid_first: extra/task_id  # the requested object's offset first
  overrides: []                # more bc overrides for every run

eval:                          # every run's evaluation, on the training scenes (ID) and the OOD ones
  seeds: [1000, 1001, 1002, 1003, 1004, 1005, 1006, 1007, 1008, 1009,
          1010, 1011, 1012, 1013, 1014, 1015, 1016, 1017, 1018, 1019]  # env seeds
  episodes_per_seed: 1         # deterministic-policy episodes per seed and split (20 in all)
  interval_steps: 1500         # also evaluate every this many steps (the curves)
  temporal_ensemble: false     # false: each step's chunk's first action executed (the paper's); true:
                               # ACT's temporal ensemble (the study of docs/results/bc ran with it)
  random_baseline: true        # the first run also evaluates a uniform random policy
  sr_metric: success_at_end    # SR: success on the episode's last step
  video: true                  # seed 0's last evaluation records an episode per split as mp4

hydra:
  job:
    chdir: true                # run inside the run dir: every stage's output lands below it
  run:
    dir: outputs/bc_study      # a fixed folder, so that running the command again resumes it
