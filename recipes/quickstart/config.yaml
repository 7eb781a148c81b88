# The main job: offline maps of every TabletopReach-v1 scene from the pretrained backbone
# (EfficientNet-Lite0, RGB only), then PPO without the map (No map) and with it (Map-RL, offline
# maps) from the same stage-1 run, and the same Map-RL over the simulator's segmentation (Oracle
# map: the upper bound). Every run is evaluated on the validation scenes while it trains, and once,
# at the end, on the test scenes, whose goals no training scene holds (the table). A small version
# of the RL study (rl_study.yaml, which adds seeds and methods; docs/results/rl).
#   python recipes/quickstart/quickstart.py                 # about 15 minutes on 2 CPU cores
#   python recipes/quickstart/quickstart.py                 # again: finished stages are skipped
#   python recipes/quickstart/quickstart.py ppo.stage2_frames=40000 hydra.run.dir=outputs/qs_long
# Every stage is a recipe run in a subprocess; its outputs and log live under the run dir.

defaults:
  - quickstart_schema          # every key's type (sbp_rl/train/schemas.py)
  - _self_

seed: 0                        # seed of the maps
seeds: [0]                     # PPO seeds (env and model): every method runs once per seed
methods: [no_map, map_offline, oracle_map]  # of: privileged (the task's full state, first seed
                               # only), no_map, map_offline, map_online (that policy with online
                               # mapping), displaced (both, with the objects moved away from their
                               # mapped place), paper_token (Map-RL with the paper's token: no
                               # semantic heads), oracle_map (Map-RL over the oracle's maps),
                               # token_follower (a scripted controller on Map-RL's token)
python: null                   # interpreter of the stages; null: the one running this script
jobs: 2                        # stages run at once, each as soon as what it reads is there (two PPO
                               # runs fill each other's pauses: one collects while the other trains)
task: TabletopReach-v1         # the task (it has train, val and test scene splits)
scene_id: null                 # null: every scene of each split (the policy must find the objects
                               # from the map); N: scene N of each split only
splits:                        # the tabletop scenes (sbp_rl/envs/tasks/scene_splits.py): policies train
                               # on the train split; val and test goals lie >= 5 cm from every
                               # training goal of their object
  val: val                     # evaluated while training (the curves): every choice is made on it
  test: test                   # evaluated once per final policy, at the end: the report's table
report_dir: null               # also copy results.json, tables.md and curves.png here
report_only: false             # write the report from the stages that have finished, run nothing

maps:                          # recipes/build_maps, once per split (the held-out splits' maps reuse the decoder)
  encoder: efficientnet_lite0  # the maps' patch encoder: efficientnet_lite0 (the pretrained backbone,
                               # RGB only; the token's semantic heads start at the objects' exemplars,
                               # the mean backbone feature of their pixels in the training scans: the
                               # only use of labels, at training time) or oracle (the segmentation's
                               # names: what oracle_map uses)
  pretrain_ids: [0, 1, 2]      # training scenes fitted jointly with the shared decoder (the other
                               # training scenes are fitted afterwards, decoder frozen)
  num_views: 12                # camera poses per scene (about 35 ms of rendering each)
  held_out_views: 2            # of those, views kept out of the fit to score the maps
  image_size: 128              # scan image width = height, pixels
  pretrain_steps: 300          # optimiser steps of the joint grid + decoder pre-training
  new_steps: 200               # optimiser steps fitting the other scenes with the decoder frozen
  grid:                        # the map geometry; PPO's mapping.grid gets the same values
    bounds_min: [-0.4, -0.4, -0.02]  # lower corner of the mapped box (m): the tabletop workspace
    bounds_max: [0.3, 0.4, 0.18]     # upper corner (m)
    resolutions: [0.2, 0.1]    # voxel size per level, coarse to fine (m): 216 finest vertices
    features_per_level: 8      # latent features per level (d = 16)
  decoder:                     # far smaller than the paper's (240 wide, five linear layers,
                               # LatentDecoder.paper): a departure, for 120 maps on a CPU
    hidden_dim: 32             # decoder width
    num_layers: 2              # decoder linear layers
  overrides: []                # more build_maps overrides, e.g. ['fit.batch_size=2048']

ppo:                           # recipes/ppo, the same for every method
  control_mode: pd_ee_target_delta_pos  # the TCP moves towards a target shifted by each action
  max_episode_steps: 20        # the task's episode length; SR is success at the last step
  state_keys: [agent/qpos, agent/qvel, extra/tcp_pose]  # proprioception: where the objects are is
                               # not in the state (the map, or an image, holds it)
  privileged_keys:             # added for Privileged state: what ManiSkill's state observation of
    [extra/red_cube_pose, extra/blue_cylinder_pose, extra/tcp_to_goal_pos]  # the task holds (with
                               # the poses alone the reference memorised the 200 training goals:
                               # SR 1.00 / 0.68, docs/results/rl)
  normalize_state: true        # state standardised with random-policy statistics (fitted in stage 1)
  task_embedding_dim: 16       # per-task-id embedding (which object to reach)
  hidden_dim: 256              # actor and critic width
  num_layers: 3                # actor and critic hidden layers
  init_scale: 0.5              # the action distribution's initial scale (before the tanh)
  lr: 1.0e-3                   # Adam learning rate (3e-4 left the privileged reference at SR 0.45 / 0.35
                               # after 40,000 frames, 1e-3 reached 0.85 / 0.75)
  gamma: 0.9                   # discount
  frames_per_batch: 2000       # frames per PPO iteration (100 episodes)
  mini_batch_size: 250         # frames per gradient step
  ppo_epochs: 10               # passes over each batch
  num_workers: 2               # collector processes
  stage1_frames: 10000         # stage 1 (no map): shared by No map and Map-RL (a short warm-up: after
                               # 30,000 frames, 40,000 of stage 2 took Map-RL to SR 0.42 / 0.24: docs/ppo.md)
  stage2_frames: 20000         # then each: No map continued, Map-RL through the gated token. Chosen
                               # on the validation scenes: Map-RL SR 0.22 there after 20,000 frames,
                               # 0.24 after 40,000; the Oracle map 1.00 after 20,000 (docs/quickstart.md)
  map_token:
    dim: 64                    # token size D
    num_heads: 4               # attention-pool heads
    pointnet_hidden: [64]      # per-vertex MLP widths of the token's PointNet
    pointnet_out: 64           # per-vertex output size
    gate_bias: 0.0             # initial gate logit: sigmoid(0) = 0.5 (the paper's nearly closed
                               # -4 never opens within this budget: docs/ppo.md)
    normalize: true            # LayerNorm on the pooled token
    centroids: 2               # semantic heads whose vertex centroids end the token (docs/ppo.md)
    centroid_scale: 100.0      # their initial softmax scale
    queries: [red cube, blue cylinder]  # their start: the task's objects (their exemplars, or their
                               # names' text embeddings in the oracle's maps)
    learn_queries: false       # keep them there (trained by PPO they drifted off the objects: docs/ppo.md)
    centroid_lattice: {spacing: 0.02, heights: [0.06]}  # they read the map on a 2 cm lattice 6 cm
                               # above the table (objects lie between the 10 cm vertices: docs/ppo.md)
    centroid_origin: extra/tcp_pose  # they are seen from the gripper: each the offset to its object
    centroid_first: extra/task_id  # the requested object's offset first (queries in task-id order)
  overrides: []                # more ppo overrides for every run, e.g. ['loss.entropy_coeff=0.01']

image:                         # the wrist camera's image for every PPO run, through the frozen backbone
                               # and a two-layer MLP (E_I): stage 1 is then Image-RL, the paper's
                               # curriculum, and No map is Image-RL continued (about 35 ms a frame)
  use: false                   # false: proprioception and task id only (the main job: fast)
  camera_size: 64              # camera width = height (pixels)

online:
  clear_free_space: true       # online updates clear the space in front of observed surfaces (a moved
                               # object leaves its mapped place)
displacement: [0.05, 0.15]     # objects moved at reset by this many metres (method displaced)

eval:                          # every evaluation: on the training scenes (ID) and a held-out split
  seeds: [1000, 1001, 1002, 1003, 1004, 1005, 1006, 1007, 1008, 1009]  # env seeds
  episodes_per_seed: 5         # deterministic-policy episodes per seed and split (50 in all)
  interval_frames: 20000       # also evaluate every this many frames (the curves; about 12 s each)
  random_baseline: true        # the test episodes with a uniform random policy too (in No map's)
  sr_metric: success_at_end    # SR: success on the episode's last step
  video: true                  # Map-RL's evaluations record an episode per split as mp4 (its camera
                               # beside the overview: seed_<n>/map_offline/videos/, about 3 s each)

hydra:
  job:
    chdir: true                # run inside the run dir: every stage's output lands below it
  run:
    dir: outputs/quickstart    # a fixed folder, so that running the command again resumes it
