# ACT behaviour cloning conditioned on offline 3D latent maps (Map-BC) and its baselines, on ManiSkill3.
#   python recipes/bc/bc.py data.path=<demos.h5> mapping.map_dir=<maps>      # Map-BC
#   python recipes/bc/bc.py data.path=<demos.h5> model.method=image_bc       # Image-BC (point_cloud, uplifted)
#   python recipes/bc/bc.py eval.checkpoint=<run dir>/checkpoints            # evaluate a checkpoint only
#   python recipes/bc/bc.py ... preset=cpu                                  # the CPU-sized policy (preset/cpu.yaml)
# Every run writes its resolved config to <run dir>/.hydra/config.yaml.

defaults:
  - bc_schema                  # every key's type (sbp_rl/train/schemas.py)
  - _self_
  - preset: null               # null: the sizes below (the paper's ACT depth, for a GPU); cpu: preset/cpu.yaml

seed: 0                        # base seed: torch/numpy/python, per-step minibatches and dropout, eval envs
num_threads: 1                 # torch intra-op threads (1 is fastest for small nets on a few shared cores); null: default

env:                           # the evaluation env; it must match the demonstrations (task, controller, camera)
  env_id: SequentialPickPlace-v1  # registered ManiSkill task of the demonstrations
  num_envs: 1                  # envs in one batched eval env: 1 on CPU sim, more on GPU sim
  obs_mode: rgb+depth+segmentation  # rgb is enough for map_bc / image_bc; point_cloud / uplifted need depth
  control_mode: pd_joint_pos   # ManiSkill controller; must be the demonstrations' (their actions are its targets)
  reward_mode: normalized_dense  # ManiSkill reward of the ER metric: normalized_dense, dense or sparse
  sim_backend: cpu             # auto (GPU when CUDA and num_envs > 1), cpu or gpu
  max_episode_steps: null      # override the task's episode length; null: the task's own
  camera_size: 64              # width and height of the cameras (pixels); must be the demonstrations'
  split: train                 # training scene split (demos and the ID evaluation); null: task without splits
  kwargs: {}                   # more gym.make kwargs for the task

data:
  path: null                   # demonstration file (.h5 beside its .json, ManiSkill's RecordEpisode format)
  num_episodes: null           # use the first this many episodes of the file; null: all
  batch_size: 64               # samples (steps) per minibatch, per rank under DDP

mapping:                       # offline maps of Map-BC (the names of recipes/build_maps and recipes/ppo)
  map_dir: null                # folder of map files (sbp_rl.mapping.map_file); needed by map_bc
  map_file: "{split}/scene_{scene_id:03d}.pt"  # file of one scene, relative to map_dir (split: train for tasks
                               # without splits; scene 0 serves every episode of a task without scene ids)
  scene_ids: null              # scene ids held in the map bank per split; null: all ids of the split
  grid:                        # the maps' geometry (sbp_rl.modules.latent_map.hash_grid.GridConfig); every file must match it
    bounds_min: [-0.5, -0.5, 0.0]   # lower corner of the mapped box (m)
    bounds_max: [0.5, 0.5, 0.5]     # upper corner (m)
    resolutions: [0.2, 0.1]         # voxel size per level, coarse to fine (m); the finest level's vertices are read
    features_per_level: 8           # c; the latent size is d = levels * c
    hashed: false                   # spatially hashed rows instead of a dense lattice
    table_size: null                # rows per level when hashed
    spatial_hash: linear            # hashed levels: linear or xor (must be the maps')
  encoder:
    type: oracle               # the patch encoder the maps were fitted for (only its name and size are read):
                               # oracle (ground-truth names) | efficientnet_lite0 (the pretrained backbone)
    strides: [8, 16, 32]       # efficientnet_lite0: its feature strides (build_maps' encoder.strides)
    image_size: null           # efficientnet_lite0: its resize (build_maps' encoder.image_size)
  decoder:                     # the frozen decoder D_theta that the maps were fitted with
    path: null                 # decoder file (sbp_rl.mapping.decoder_file); null: seeded random weights
    seed: 0                    # init seed when path is null
    hidden_dim: 240            # width of its hidden layers (path null; a file brings its own)
    num_layers: 3              # number of linear layers (path null; a file brings its own; the
                               # paper's has 5, LatentDecoder.paper)

model:
  method: map_bc               # map_bc (Map-BC), image_bc (Image-BC), point_cloud (Point Cloud), uplifted
                               # (Uplifted), proprio_bc (Proprio-BC: proprio and task id alone)
  camera: null                 # policy camera; null: the demonstrations' first camera
  state_keys: [agent/qpos, agent/qvel]  # observation entries concatenated into the proprio token
  image:
    type: small_cnn            # small_cnn: a CNN trained from scratch; efficientnet_lite0: the paper's E_I,
                               # the maps' frozen pretrained backbone (its pooled stride-32 features,
                               # computed once per demonstration frame) and a trainable two-layer MLP
    out_dim: 128               # image token size (map_bc, image_bc, point_cloud)
    channels: [16, 32, 32, 64] # stride-2 conv widths (the SmallCNN; also the Uplifted patch CNN)
    pool_size: 2               # side of the average-pooled grid of conv features the image token reads
                               # (4 keeps every cell of a 64-pixel image's 4 x 4 map: where things are)
    hidden_dim: 256            # efficientnet_lite0: the MLP's hidden width
    image_size: null           # efficientnet_lite0: resize the camera image to this side first; null: keep
  task_embedding:
    dim: 16                    # learnable per-task embedding size; 0: none
    num_tasks: 2               # number of task ids
    key: extra/task_id         # the task id entry
  map_token:                   # map_bc: bank -> frozen decoder -> aggregator -> attention pool
    dim: 64                    # token size
    aggregator: point_transformer  # point_transformer (the paper's BC aggregator) or pointnet
    pointnet:
      hidden_dims: [64]        # per-point MLP widths
      out_dim: 64              # per-point output size
    point_transformer:
      dims: [32, 64]           # feature width per stage
      num_samples: [128, 32]   # points kept (farthest-point sampling) per stage
      num_neighbors: 8         # kNN neighbourhood
    num_heads: 4               # attention-pool heads
    normalize: false           # LayerNorm on the pooled token
    centroids: 0               # semantic heads whose centroids end the token (3 values each, part of
                               # dim; recipes/ppo/config.yaml and docs/ppo.md explain them); 0: the paper's token
    centroid_scale: 10.0       # initial softmax scale of those heads (over cosine similarities)
    learn_queries: true        # train those heads' queries and scale; false: fixed where they started
    queries: []                # names whose oracle text embeddings start the first heads' queries
    centroid_lattice: null     # where those heads read the map: null, the finest vertices; {spacing: S,
                               # heights: [z, ...]}, a horizontal lattice interpolated from them
    centroid_origin: null      # an entry holding a position or pose (e.g. extra/tcp_pose) from which
                               # the centroids are seen; null: in the map's frame
    centroid_first: null       # an entry holding each sample's head index (e.g. extra/task_id): that
                               # head's centroid first; null: heads in order
  point_cloud:                 # point_cloud: PointNet over the back-projected policy-camera depth
    dim: 64                    # token size
    hidden_dims: [64, 128]     # per-point MLP widths
    point_dim: 128             # per-point feature size before the max
    stride: 2                  # keep every stride-th pixel along both axes
    use_rgb: true              # append each point's colour
    frame: world               # world (robot base frame) or camera
    far: 2.0                   # largest depth kept (m); null: no limit
  uplift:                      # uplifted: patch tokens at their back-projected 3D positions, 3D RoPE attention
    dim: 128                   # patch token size
    far: 2.0                   # largest depth kept (m); null: no limit
    min_valid_fraction: 0.5    # fraction of a patch's pixels that need depth (else the token is masked)
    rope_min_wavelength: 0.02  # shortest RoPE wavelength (m)
    rope_max_wavelength: 4.0   # longest RoPE wavelength (m)
  act:                         # the shared ACT transformer
    chunk_size: 16             # predicted future steps H
    d_model: 192               # width (d_model / num_heads must be a multiple of 6 for uplifted)
    num_heads: 4               # attention heads
    num_encoder_layers: 4      # encoder layers (the paper's 4)
    num_decoder_layers: 6      # decoder layers (the paper's 6)
    dim_feedforward: 768       # feed-forward width
    dropout: 0.1               # dropout

loss:
  decay: 0.3                   # w in the weights exp(-w i) of future step i of the chunk
  beta: 1.0                    # smooth-L1 threshold

optim:
  total_steps: 20000           # optimisation steps of the whole run
  lr: 1.0e-4                   # AdamW learning rate
  weight_decay: 1.0e-4         # AdamW weight decay
  max_grad_norm: 1.0           # gradient-norm clip
  device: null                 # where training runs; null: CUDA when available, else CPU (DDP: each rank's GPU)

eval:
  checkpoint: null             # eval-only mode: a checkpoint file or folder (its newest) to evaluate; trains nothing
  interval_steps: 0            # evaluate every this many steps; 0: only at the end
  at_end: true                 # evaluate after the last step
  seeds: [1000, 1001]          # env seeds; SR and ER are averaged over seeds x episodes
  episodes_per_seed: 2         # episodes per seed (deterministic policy)
  max_steps: 1000              # step cap of one eval episode (episodes end at the task's limit first)
  ood_split: ood               # the novel-scene split evaluated next to the training split; null: none
  temporal_ensemble: false     # false: execute the first action of the chunk predicted at each step (the
                               # paper's execution); true: ACT's temporal ensembling of overlapping chunks
  ensemble_m: 0.01             # ensembling temperature m (weights exp(-m i), oldest prediction first)
  random_baseline: false       # also evaluate a uniform random policy with the same seeds
  video: false                 # record each evaluation's first video_episodes episodes per split as mp4
                               # (videos/<split>_<step>_<k>.mp4; W&B shows them): the policy's camera
                               # beside the task's overview camera
  video_episodes: 1            # episodes recorded per split and evaluation

logger:
  backend: csv                 # CSV is always written; wandb or tensorboard adds that logger;
                               # empty: no logging
  exp_name: sbp_bc             # experiment name (a unique suffix is added)
  project: sbp-rl              # wandb project
  group: bc                    # wandb group
  offline: true                # wandb offline (dry-run under the run dir)
  progress_bar: true           # tqdm bar with the loss and the latest success rate
  log_interval: 10             # log train/ and time/ metrics every this many steps

checkpoint:
  dir: checkpoints             # folder under the run dir
  interval: 1000               # save every this many steps (and after the last)
  keep: 2                      # newest checkpoints kept
  resume: false                # continue from the newest checkpoint in dir (same run dir: hydra.run.dir=...)

hydra:
  output_subdir: null         # .hydra/ is written by the run once it owns the dir (a refused launch
                               # leaves the live run's record alone)
  job:
    chdir: true                # run inside the run dir (logs, checkpoints, eval.json land there)
