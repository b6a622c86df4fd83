# P2's baseline MAPPO on P2 (3 pursuers, data-driven model with noise), discrete actions.
name: p2_mappo
seed: 0
scenario: p2
# boundary_weight 0.1: as p2_mhsa (docs/learning.md says why).
scenario_overrides: {actions: discrete, boundary_weight: 0.1}
evader: flee
algo:
  name: mappo
  params: {hidden: 64, rollout_steps: 64, epochs: 10, minibatches: 4, lr_actor: 0.0005,
           lr_critic: 0.0005, gamma: 0.99, gae_lambda: 0.95, clip: 0.2, value_clip: 0.2,
           entropy_coef: 0.01, value_norm: true}
train:
  total_episodes: 5000
  num_envs: 32
  eval_every: 250
  eval_episodes: 100
  curriculum: true
eval:
  episodes: 200
  evaders: [flee, sampling, adversarial]
