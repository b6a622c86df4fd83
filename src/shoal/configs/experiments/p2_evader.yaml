# Self-play, evader side: train the adversarial evader against learned pursuers.
# Recipe (docs/learning.md): train the pursuers (p2_mhsa), then this config with
# train.opponent_run pointing at that run; export with `shoal export-evader RUN`.
name: p2_evader
seed: 0
scenario: p2
scenario_overrides: {actions: discrete}
algo:
  name: mhsa
  params: {hidden: 64, heads: 4, gamma: 0.95, tau: 0.01, lr_actor: 0.001, lr_critic: 0.001,
           alpha: 0.03}
train:
  team: evader
  opponent_run: null   # required: a pursuer run folder, e.g. runs/p2_mhsa
  total_episodes: 2000
  num_envs: 32
  curriculum: false
  eval_every: 250
  eval_episodes: 100
eval:
  episodes: 200
