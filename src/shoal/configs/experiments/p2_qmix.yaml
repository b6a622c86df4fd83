# P2's baseline QMIX on P2 (3 pursuers, data-driven model with noise), discrete actions.
name: p2_qmix
seed: 0
scenario: p2
# boundary_weight 0.1: as p2_mhsa (docs/learning.md says why).
scenario_overrides: {actions: discrete, boundary_weight: 0.1}
evader: flee
algo:
  name: qmix
  params: {hidden: 64, mixer_embed: 32, hyper_hidden: 64, lr: 0.0005, gamma: 0.99,
           target_update_interval: 20, eps_start: 1.0, eps_final: 0.05, eps_anneal_steps: 50000,
           batch_size: 256, buffer_size: 100000, warmup_steps: 2000}
train:
  total_episodes: 5000
  num_envs: 32
  eval_every: 250
  eval_episodes: 100
  curriculum: true
eval:
  episodes: 200
  evaders: [flee, sampling, adversarial]
