# The RL study: does the latent map make a PPO policy better? Every method for three seeds, with the
# same PPO, network and budget, on TabletopReach-v1 (the SequentialPickPlace scenes: 100 training,
# 20 OOD; where the requested object is, is not in the policy's state). Results: docs/results/rl/.
#   python recipes/quickstart/quickstart.py --config-name rl_study    # about 75 minutes on 2 CPU cores
#   (run again to resume; finished stages are skipped)

defaults:
  - config                     # the main job's settings (maps, PPO, evaluation), then these
  - _self_

seeds: [0, 1, 2]
methods: [privileged, no_map, map_offline, map_online, displaced, image_rl]
report_dir: docs/results/rl    # results.json, tables.md and curves.png are copied here
ppo:
  stage2_frames: 60000         # 20,000 more than the main job's
eval:
  interval_frames: 10000       # denser curves than the main job's
image_rl:
  frames: 30000                # about Map-RL's wall-clock time (stage 1 + 2): rendering every step
                               # runs PPO at about 50 frames/s on 2 cores

hydra:
  run:
    dir: outputs/rl_study
