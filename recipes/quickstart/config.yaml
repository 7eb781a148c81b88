# The main job, end to end on CPU: offline maps of a few SequentialPickPlace-v1 scenes (oracle
# encoder), a short two-stage Map-RL PPO run on one training scene, evaluation on that scene (ID)
# and on a novel scene (OOD) next to a random policy, and the paper-style table.
#   python recipes/quickstart/quickstart.py                 # about 15 minutes on 2 CPU cores
#   python recipes/quickstart/quickstart.py                 # again: finished stages are skipped
#   python recipes/quickstart/quickstart.py ppo.stage1.frames=60000 hydra.run.dir=outputs/qs_long
# Every stage is a recipe run in a subprocess; its outputs and log live under the run dir.

seed: 0                        # seed of every stage (maps, both PPO stages)
python: null                   # interpreter of the stages; null: the one running this script
task: SequentialPickPlace-v1   # the task (it has train / ood scene splits)
scene_id: 0                    # the scene of each split the policy meets: train scene N (training, ID)
                               # and ood scene N (OOD); the task then never draws other scenes.
                               # null: every scene (100 train, 20 OOD), all mapped: slower, but the
                               # policy must find the objects from the map

maps:                          # recipes/build_maps, once per split (the OOD map reuses the decoder)
  pretrain_ids: [0, 1, 2]      # training scenes fitted jointly with the shared decoder (holds scene_id;
                               # with scene_id null, the other training scenes are fitted afterwards)
  num_views: 12                # camera poses per scene (about 35 ms of rendering each)
  held_out_views: 2            # of those, views kept out of the fit to score the maps
  image_size: 128              # scan image width = height, pixels
  pretrain_steps: 300          # optimiser steps of the joint grid + decoder pre-training
  new_steps: 200               # optimiser steps fitting the other scenes with the decoder frozen
  grid:                        # the map geometry; PPO's mapping.grid gets the same values
    bounds_min: [-0.4, -0.4, -0.02]  # lower corner of the mapped box (m): the tabletop workspace
    bounds_max: [0.2, 0.4, 0.18]     # upper corner (m)
    resolutions: [0.2, 0.1]    # voxel size per level, coarse to fine (m): 189 finest vertices
    features_per_level: 8      # latent features per level (d = 16)
  decoder:
    hidden_dim: 32             # decoder width: the policy decodes every vertex each step, keep it small
    num_layers: 2              # decoder linear layers
  overrides: []                # more build_maps overrides, e.g. ['fit.batch_size=2048']

ppo:                           # recipes/ppo: stage 1 (zero map token), then stage 2 (Map-RL, offline maps)
  max_episode_steps: 50        # episode length (the task's own is 400): short episodes, many resets
  state_keys: [agent/qpos, agent/qvel, extra/tcp_pose]  # proprioception only: where the objects are
                               # is not in the state (the map holds it)
  task_embedding_dim: 16       # per-task-id embedding (which object to move now)
  hidden_dim: 256              # actor and critic width
  num_layers: 3                # actor and critic hidden layers
  lr: 3.0e-4                   # Adam learning rate
  gamma: 0.8                   # discount
  frames_per_batch: 2000       # frames per PPO iteration (40 episodes)
  mini_batch_size: 400         # frames per gradient step
  num_workers: 2               # collector processes (collector.backend=multi)
  map_token:
    pointnet_hidden: [16]      # per-vertex MLP widths of the map token's PointNet
    pointnet_out: 16           # per-vertex output size
  stage1:
    frames: 30000              # frames of stage 1 (no map: cheap, most of the learning)
    ppo_epochs: 4              # passes over each batch
    overrides: []              # more ppo overrides for stage 1 only
  stage2:
    frames: 4000               # frames of stage 2 (every frame decodes the map: costly on CPU)
    ppo_epochs: 4              # passes over each batch
    overrides: []              # more ppo overrides for stage 2 only, e.g. ['mapping.mode=online']
  overrides: []                # more ppo overrides for both stages, e.g. ['loss.entropy_coeff=0.01']
                               # (they come after the quickstart's own, so they win)

eval:                          # the evaluation that ends each PPO stage
  seeds: [1000, 1001, 1002, 1003, 1004]  # env seeds
  episodes_per_seed: 2         # deterministic-policy episodes per seed and split
  random_baseline: true        # the same episodes with a uniform random policy

hydra:
  job:
    chdir: true                # run inside the run dir: every stage's output lands below it
  run:
    dir: outputs/quickstart    # a fixed folder, so that running the command again resumes it
