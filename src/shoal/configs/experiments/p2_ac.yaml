# P2's ablation: actor-critic without attention on P2 (3 pursuers, data-driven model with noise), discrete actions.
name: p2_ac
seed: 0
scenario: p2
# boundary_weight 0.1: 83 % of scripted captures of `flee` happen beyond P2's 2 m area, where
# the full boundary term (up to 10 per step) teaches pursuers not to chase (docs/learning.md).
scenario_overrides: {actions: discrete, boundary_weight: 0.1}
evader: flee
algo:
  name: ac
  # gamma 0.99 as p2_mhsa (this is its ablation: only the attention differs)
  params: {hidden: 64, heads: 4, attn_reg: 0.001, gamma: 0.99, tau: 0.01, lr_actor: 0.001,
           lr_critic: 0.001, alpha: 0.03,
           batch_size: 512, warmup_steps: 2000}
train:
  total_episodes: 5000
  num_envs: 32
  eval_every: 250
  eval_episodes: 100
  curriculum: true
  policy_checkpoint: best   # as p2_mhsa
eval:
  episodes: 200
  evaders: [flee, sampling]
