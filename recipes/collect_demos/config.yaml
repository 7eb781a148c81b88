# Expert demonstrations in ManiSkill's trajectory format (<output>.h5 + <output>.json, written by
# ManiSkill's RecordEpisode), with each episode's scene_id / split / map_file in the JSON.
#   python recipes/collect_demos/collect_demos.py                                  # 20 SequentialPickPlace demos
#   python recipes/collect_demos/collect_demos.py env.env_id=OutOfViewPick-v1 episodes.num_episodes=5 \
#       output.path=demos/oovp_train.h5
# Read the result with sbp_rl.data.read_trajectories(output.path).

defaults:
  - collect_demos_schema       # every key's type (sbp_rl/train/schemas.py)
  - _self_

seed: 0                        # episode i resets with seed + i (the expert draws nothing else)
threads: 1                     # torch CPU threads; null: torch's default

env:
  env_id: SequentialPickPlace-v1  # task with an expert: SequentialPickPlace-v1, OutOfViewPick-v1, TabletopReach-v1 or ManiSkill's
                               # PickCube-v1, StackCube-v1, PushCube-v1 (its motion-planning solutions)
  split: train                 # scene split (SequentialPickPlace: train | ood; OutOfViewPick: train | ood |
                               # pretrain); null for a task without scenes
  obs_mode: rgb+depth+segmentation  # recorded observation: RGB-D + segmentation of every camera, plus agent/extra
                               # state (what BC needs); state or state_dict record no images (~50x cheaper)
  control_mode: null           # controller recorded with the actions; null: the expert's own (pd_joint_pos)
  camera_size: 64              # width = height of every sensor camera, pixels
  max_episode_steps: null      # override the task's episode limit; null: the task's own
  kwargs: {}                   # more gym.make kwargs for the task (e.g. {robot_init_qpos_noise: 0.0})

expert:
  name: auto                   # auto: the task's scripted / motion-planning expert

episodes:
  num_episodes: 20             # episodes the expert attempts (seeds seed .. seed + num_episodes - 1)
  scene_ids: null              # scenes of the split, cycled over the episodes; null: every scene of the split
  only_successful: true        # keep only the episodes the expert solved

mapping:
  map_dir: null                # folder of the offline maps (recipes/build_maps); when set, every used scene's
                               # file must exist there; null: not checked (map_file is still written)
  map_file: "{split}/scene_{scene_id:03d}.pt"  # an episode's map file relative to map_dir (the ppo / bc pattern)

output:
  path: demos/${env.env_id}_${env.split}.h5  # the .h5 file (its .json beside it); relative to the launch folder
  overwrite: false             # replace an existing output; false: fail before any work
  record_env_state: true       # also record env states (lets ManiSkill's replay_trajectory re-render them)
  summary_file: summary.json   # counts, success rate and timings, in the run dir

logger:
  progress_bar: true           # tqdm progress bar over the episodes

hydra:
  job:
    chdir: true                # run inside the run dir (summary.json, .hydra/config.yaml)
  run:
    dir: outputs/collect_demos/${now:%Y-%m-%d_%H-%M-%S}  # run dir
