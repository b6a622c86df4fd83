# MADDPG (P1's learner) on P2 (3 pursuers, data-driven model with noise), discrete actions
# through Gumbel-softmax: a row of `shoal bench --suite p2-table` and of the scaling study.
name: p2_maddpg
seed: 0
scenario: p2
# boundary_weight 0.1: as p2_mhsa (docs/learning.md says why).
scenario_overrides: {actions: discrete, boundary_weight: 0.1}
evader: flee
algo:
  name: maddpg
  # p1_maddpg's settings, except reward_scale 1.0: p2's capture bonus is 10, not P1's 100
  params: {hidden: 64, lr_actor: 0.001, lr_critic: 0.001, gamma: 0.95, tau: 0.01,
           reward_scale: 1.0, batch_size: 512, warmup_steps: 2000}
train:
  total_episodes: 5000
  num_envs: 32
  eval_every: 250
  eval_episodes: 100
  curriculum: true
eval:
  episodes: 200
  evaders: [flee, sampling, adversarial]
