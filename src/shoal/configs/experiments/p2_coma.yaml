# P2's baseline COMA on P2 (3 pursuers, data-driven model with noise), discrete actions.
name: p2_coma
seed: 0
scenario: p2
# boundary_weight 0.1: as p2_mhsa (docs/learning.md says why).
scenario_overrides: {actions: discrete, boundary_weight: 0.1}
evader: flee
algo:
  name: coma
  params: {hidden: 64, rollout_steps: 4, lr_actor: 0.0005, lr_critic: 0.0005, gamma: 0.99,
           td_lambda: 0.8, critic_epochs: 4, minibatches: 4, target_update_interval: 100,
           entropy_coef: 0.01}
train:
  total_episodes: 5000
  num_envs: 32
  eval_every: 250
  eval_episodes: 100
  curriculum: true
eval:
  episodes: 200
  evaders: [flee, sampling, adversarial]
