# The RL study: does the latent map make a PPO policy better? Every method for three seeds, with the
# same PPO, network, frames and perception (the pretrained backbone reads the wrist image in every
# run, and builds the maps), on TabletopReach-v1 (the SequentialPickPlace scenes; where the requested
# object is, is not in the policy's state). The paper's curriculum: stage 1 is Image-RL, and every
# Map-RL variant is that checkpoint fine-tuned with the gated map token, against Image-RL continued
# for the same frames. Choices are made on the validation scenes; the test scenes, whose goals lie
# >= 5 cm from every training goal, are evaluated once per final policy. Results: docs/results/rl/.
#   python recipes/quickstart/quickstart.py --config-name rl_study seeds=[0]   # a part: one seed
#   python recipes/quickstart/quickstart.py --config-name rl_study report_only=true  # what is done
#   (run again to resume; finished stages are skipped, an interrupted PPO run continues)

defaults:
  - config                     # the main job's settings (maps, PPO, evaluation), then these
  - _self_

seeds: [0, 1, 2]
methods: [privileged, no_map, map_offline, map_online, displaced, paper_token, oracle_map,
          token_follower]
report_dir: docs/results/rl    # results.json, tables.md and curves.png are copied here
image:
  use: true                    # the wrist image through the frozen backbone in every run
ppo:
  stage1_frames: 20000         # Image-RL (stage 1)
  stage2_frames: 20000         # then each: Image-RL continued, the Map-RL variants
  overrides: ['model.image.out_dim=16']  # the image feature's width, chosen on val (part 3 of
                               # docs/results/rl: at 128 nothing learnt; at 16 Map-RL reached
                               # 38 % on val); every run alike
eval:
  interval_frames: 10000       # evaluations while training (on the validation scenes)

hydra:
  run:
    dir: outputs/rl_study
