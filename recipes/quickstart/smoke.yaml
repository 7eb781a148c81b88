# The main job in miniature, to check that it runs end to end (the test suite runs it as a command:
# tests/recipes/test_commands.py): scene 0 of the train, val and test splits only, small maps (the
# backbone's and the oracle's), a few hundred frames per stage, two evaluation episodes per split.
# Its numbers mean nothing.
#   sbp-rl quickstart --config-name smoke                  # about a minute on 2 CPU cores
defaults:
  - config                     # the main job's settings (config.yaml), then these changes
  - _self_

scene_id: 0                    # scene 0 of each split (one map each)
jobs: 2                        # two stages at once (each is mostly start-up)
maps:
  pretrain_ids: [0]
  num_views: 3
  held_out_views: 1
  image_size: 128
  pretrain_steps: 20
  new_steps: 10
ppo:
  num_workers: 1
  frames_per_batch: 100
  mini_batch_size: 50
  ppo_epochs: 1
  stage1_frames: 100
  stage2_frames: 100
  overrides: ['collector.backend=single']  # no worker process to start
eval:
  seeds: [1000]
  episodes_per_seed: 2
  interval_frames: 0
  video: false

hydra:
  run:
    dir: outputs/quickstart_smoke
