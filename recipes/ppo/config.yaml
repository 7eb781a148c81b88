# PPO with a persistent 3D latent map (SBP), two-stage curriculum, on ManiSkill3 through TorchRL.
#   python recipes/ppo/ppo.py                                   # stage 1: zero map token
#   python recipes/ppo/ppo.py curriculum.stage=2 mapping.mode=online \
#       curriculum.init_from=/path/to/stage1/run/checkpoints    # stage 2: map token through the gate
#   python recipes/ppo/ppo.py eval.checkpoint=/path/to/run/checkpoints  # evaluate a checkpoint only
#   (with eval.*, logger.*, seed, env.kwargs.* and mapping.mode / update settings as overrides)
# Every run writes its resolved config to <run dir>/.hydra/config.yaml.

defaults:
  - ppo_schema                 # every key's type (sbp_rl/train/schemas.py)
  - _self_

seed: 0                        # base seed: torch/numpy/python, envs, per-batch reseeding
num_threads: 1                 # torch intra-op threads of the main process (1 is fastest for small nets on a
                               # few shared cores: 2 threads made a map-token step 14x slower here); null: default

env:
  env_id: PickCube-v1          # registered ManiSkill task (sbp-rl's SequentialPickPlace-v1, OutOfViewPick-v1 too)
  num_envs: 1                  # envs in one batched env: 1 per process on CPU sim, hundreds on GPU sim
  obs_mode: state              # state (one flat "observation" vector), state_dict (agent/qpos, extra/...),
                               # rgb or rgb+depth+segmentation (camera frames every step, ~40 ms each on CPU)
  control_mode: pd_joint_delta_pos  # ManiSkill controller; null: the task's default
  reward_mode: normalized_dense  # ManiSkill reward: normalized_dense, dense or sparse
  sim_backend: cpu             # auto (GPU when CUDA and num_envs > 1), cpu or gpu
  max_episode_steps: null      # override the task's episode length; null: the task's own
  camera_size: 64              # width and height of every sensor camera (pixels)
  split: null                  # task scene split used for training (train); null: the task has no splits
  kwargs: {}                   # more gym.make kwargs for the task (e.g. {robot_init_qpos_noise: 0.02})

mapping:
  mode: none                   # none (no map), offline (the scene's prior map as it is) or online (refined
                               # every update_every steps from rendered RGB-D, the paper's Algorithm 1)
  map_dir: null                # folder of prior map files (sbp_rl.mapping.map_file); null: fresh empty maps
  map_file: "{split}/scene_{scene_id:03d}.pt"  # file of one scene, relative to map_dir (split: train for tasks
                               # without splits; scene 0 serves every episode of a task without scene ids)
  scene_ids: null              # scene ids needing a map per split; null: all ids of the split (from the task)
  update_every: 5              # T: steps between online updates (renders on demand in obs_mode state)
  steps_per_update: 20         # K: map optimiser steps per update
  update_delay: 0              # fit each update this many steps (0 to T) after its frame; T lets the
                               # render run while the env steps (~1.7x frames/s on CPU), the map lagging T
  lr: 0.01                     # learning rate of the map optimiser
  pause_while_grasped: true    # no online updates while the robot holds an object
  clear_free_space: false      # online updates also push the space between the camera and each
                               # observed surface towards "nothing" (a moved object leaves its old place)
  grid:                        # the map geometry (sbp_rl.modules.latent_map.hash_grid.GridConfig); keep M small on CPU
    bounds_min: [-0.5, -0.5, 0.0]   # lower corner of the mapped box (m)
    bounds_max: [0.5, 0.5, 0.5]     # upper corner (m)
    resolutions: [0.2, 0.1]         # voxel size per level, coarse to fine (m); M = finest-level vertices
    features_per_level: 8           # c; the latent size is d = levels * c
    hashed: false                   # spatially hashed rows (large scenes) instead of a dense lattice
    table_size: null                # rows per level when hashed
    spatial_hash: linear            # hashed levels: linear or xor (must be the maps')
  encoder:                     # patch encoder of the maps and of online updates (targets y of D_tau)
    type: oracle               # oracle: segmentation ids -> object-name text embeddings (ground truth);
                               # efficientnet_lite0: the pretrained backbone's features from RGB alone
    patch_size: 8              # oracle: pixels per patch side
    pooling: mean              # oracle: mean or majority over a patch's pixels
    strides: [8, 16, 32]       # efficientnet_lite0: its feature strides (build_maps' encoder.strides)
    image_size: null           # efficientnet_lite0: its resize (build_maps' encoder.image_size)
  decoder:                     # the frozen decoder D_theta, shared by the map and the policy's map token
    path: null                 # pre-trained decoder file (sbp_rl.mapping.decoder_file); null: random weights
    seed: 0                    # init seed when path is null (the same weights in every process)
    hidden_dim: 240            # width of its hidden layers (path null; a file brings its own)
    num_layers: 3              # number of linear layers (path null; a file brings its own; the
                               # paper's has 5, LatentDecoder.paper)

model:
  use_image: false             # image features E_I(o) from the policy camera (needs an rgb obs_mode)
  camera: null                 # policy camera; null: the task's first camera
  image:
    type: small_cnn            # small_cnn: a CNN trained from scratch; efficientnet_lite0: the paper's E_I,
                               # the maps' frozen pretrained backbone (its pooled stride-32 features,
                               # computed in the env once a frame) and a trainable two-layer MLP
    out_dim: 128               # image feature size F
    channels: [16, 32, 32, 64] # small_cnn: stride-2 conv widths
    pool_size: 2               # efficientnet_lite0: side of the pooled grid of backbone features
    hidden_dim: 256            # efficientnet_lite0: the MLP's hidden width
    image_size: null           # efficientnet_lite0: resize the camera image to this side first; null: keep
  state_keys: null             # observation entries concatenated into "proprio" ("/" for nesting, e.g.
                               # agent/qpos); null: "observation" in obs_mode state, else agent/qpos, agent/qvel
  task_embedding:
    dim: 0                     # learnable per-task embedding size; 0: none
    num_tasks: 2               # number of task ids
    key: extra/task_id         # the task id entry
  map_token:
    dim: 64                    # token size D (also in stage 1, so that the stage-1 weights load in stage 2)
    aggregator: pointnet       # pointnet or point_transformer
    pointnet:
      hidden_dims: [64]        # per-point MLP widths
      out_dim: 64              # per-point output size
    point_transformer:
      dims: [32, 64]           # feature width per stage
      num_samples: [128, 32]   # points kept (farthest-point sampling) per stage
      num_neighbors: 8         # kNN neighbourhood
    num_heads: 4               # attention-pool heads
    gate_bias: -4.0            # initial gate logit (sigmoid(-4) = 0.018: nearly closed)
    normalize: false           # LayerNorm on the token (its scale then matches the other inputs)
    centroids: 0               # semantic heads whose vertex centroids end the token (3 values each, part
                               # of dim): where the map's embeddings match a learnt query, in units of
                               # the grid's half extent from its centre; 0: the paper's token
    centroid_scale: 10.0       # initial softmax scale of those heads (over cosine similarities)
    learn_queries: true        # train those heads' queries and scale; false: fixed where they started
    queries: []                # names whose oracle text embeddings start the first heads' queries (the
                               # map queried with the task's words); the other heads start at clusters
                               # of the training maps' embeddings
    centroid_lattice: null     # where those heads read the map: null, its finest vertices; {spacing: S,
                               # heights: [z, ...]}, a horizontal lattice of S metres at those heights,
                               # interpolated from the vertices (objects smaller than the vertex spacing
                               # are found between vertices: docs/ppo.md). Offline maps: the centroids
                               # are standardised with the training maps' statistics
    centroid_origin: null      # an entry ("/" for nesting) holding a position or pose, e.g.
                               # extra/tcp_pose: the centroids are then seen from it (each head's
                               # offset from the gripper to where the map shows its query: docs/ppo.md);
                               # null: in the map's frame
    centroid_first: null       # an entry holding each sample's head index, e.g. extra/task_id (the
                               # queries in task-id order): that head's centroid comes first, so the
                               # requested object's is always in the same place; null: heads in order
  hidden_dim: 256              # actor and critic MLP width
  num_layers: 3                # actor and critic hidden layers
  distribution: tanh_normal    # tanh_normal (bounded actions) or normal
  normalize_state: true        # standardise "proprio" with statistics of random-policy steps, fitted at the
                               # start of stage 1 and kept in the checkpoint (stage 2 reads them)
  state_norm_steps: 400        # random-policy steps of that fit
  init_scale: 1.0              # the action distribution's scale at a zero actor output (before the
                               # tanh): smaller starts with less exploration noise

curriculum:
  stage: 1                     # 1: image-only policy with a zero map token; 2: Map-RL, the map token gated
  init_from: null              # stage 2: a stage-1 checkpoint file, or a folder of them (the latest is used)

collector:
  backend: single              # single (one process; one batched env on GPU), multi (MultiSyncCollector,
                               # one CPU env per worker: fastest on 2 cores) or ray (TorchRL's RayCollector,
                               # one env per Ray actor, on a local or remote Ray cluster)
  num_workers: 2               # workers of the multi and ray backends
  ray:
    address: null              # null: start a local Ray cluster of num_workers * num_cpus CPUs (shut down at
                               # the end); auto: join the cluster of `ray start` on this machine;
                               # ray://host:10001: a remote cluster (only disconnects at the end)
    num_cpus: 1                # CPUs reserved per worker actor
    num_gpus: 0                # GPUs reserved per worker actor (GPU-sim envs on the workers)
    sync: true                 # true: each batch takes frames_per_batch / num_workers frames from every
                               # worker, reseeded per batch (exact resume); false: first ready, first
                               # served (a worker's own frames_per_batch, its weights updated as it hands
                               # the batch in; no per-batch reseed, so a resume is not bitwise identical)
    object_store_memory: null  # bytes of the local cluster's object store; null: Ray's default
  frames_per_batch: 2000       # frames per PPO iteration (over all workers)
  total_frames: 200000         # frames of the whole run
  reseed_each_batch: true      # reseed and reset every env at each batch: a batch then depends only on the
                               # weights and its index, which makes a resumed run continue identically
                               # (the unfinished episodes at a batch end are bootstrapped by the critic)
  device: null                 # where the policy runs during collection; null: env device

loss:
  gamma: 0.8                   # discount
  gae_lambda: 0.9              # GAE lambda
  clip_epsilon: 0.2            # PPO clip range
  anneal_clip_epsilon: false   # decay the clip range linearly to 0 over the run
  ppo_epochs: 4                # passes over each batch
  mini_batch_size: 400         # frames per gradient step (divides frames_per_batch)
  critic_coeff: 0.5            # weight of the value loss
  entropy_coeff: 0.0           # weight of the entropy bonus
  loss_critic_type: l2         # l2, l1 or smooth_l1
  normalize_advantage: true    # standardise advantages per minibatch

optim:
  lr: 3.0e-4                   # Adam learning rate
  eps: 1.0e-5                  # Adam epsilon
  weight_decay: 0.0            # Adam weight decay
  anneal_lr: false             # decay the learning rate linearly to 0 over the run
  max_grad_norm: 0.5           # gradient-norm clip
  device: null                 # where training runs; null: CUDA when available, else CPU

eval:
  interval_frames: 0           # evaluate every this many collected frames; 0: only at the end
  at_end: true                 # evaluate after the last batch
  seeds: [1000, 1001]          # env seeds; SR and ER are averaged over seeds x episodes
  episodes_per_seed: 2         # episodes per seed (deterministic policy)
  max_steps: 1000              # step cap of one eval episode (episodes end at the task's limit first)
  ood_split: ood               # the novel-scene split evaluated next to the training split; null: none
  random_baseline: false       # also evaluate a uniform random policy with the same seeds
  video: false                 # record each evaluation's first video_episodes episodes per split as mp4
                               # (videos/<split>_<frames>_<k>.mp4; W&B shows them): the policy's camera
                               # beside the task's overview camera, about 0.15 s per step on a CPU
  video_episodes: 1            # episodes recorded per split and evaluation
  policy: trained              # trained: the policy; token_follower: instead, a scripted controller that
                               # moves the gripper eval.follower_gain of the way to the map token's
                               # first centroid each step (stage 2 with semantic heads seen from the
                               # gripper; sbp_rl.modules.policy.token_follower): what the token allows
  follower_gain: 0.3           # token_follower: the fraction of the offset moved per step
  checkpoint: null             # evaluate only: a checkpoint file, or a folder (its newest); env and model
                               # come from the config saved in it, and only eval.*, logger.*, seed and
                               # hydra.* overrides apply; writes eval.json, and that config to .hydra/config.yaml

logger:
  backend: csv                 # CSV is always written; wandb or tensorboard adds that logger;
                               # empty: no logging
  exp_name: sbp_ppo            # experiment name (a unique suffix is added)
  project: sbp-rl              # wandb project
  group: ppo                   # wandb group
  offline: true                # wandb offline (dry-run under the run dir)
  progress_bar: true           # tqdm bar with frames/s and the latest success rate

compile:
  compile: false               # torch.compile the loss module's forward
  mode: null                   # torch.compile mode (null: default)

checkpoint:
  dir: checkpoints             # folder under the run dir
  interval: 1                  # save every this many iterations (and after the last)
  keep: 2                      # newest checkpoints kept
  resume: false                # continue from the newest checkpoint in dir (same run dir: hydra.run.dir=...)

hydra:
  output_subdir: null         # .hydra/ is written by the run once it owns the dir (a refused launch
                               # leaves the live run's record alone)
  job:
    chdir: true                # run inside the run dir (logs, checkpoints, eval.json land there)
