# The flagship: MARL-MHSA on P2 (3 pursuers, data-driven model with noise), discrete actions.
name: p2_mhsa
seed: 0
scenario: p2
scenario_overrides: {actions: discrete}
evader: flee
algo:
  name: mhsa
  params: {hidden: 64, heads: 4, attn_reg: 0.001, gamma: 0.95, tau: 0.01, lr_actor: 0.001,
           lr_critic: 0.001, alpha: 0.02}
train:
  total_episodes: 3000
  num_envs: 32
  batch_size: 512
  warmup_steps: 2000
  eval_every: 250
  eval_episodes: 100
  curriculum: true
eval:
  episodes: 200
  evaders: [flee, sampling]
