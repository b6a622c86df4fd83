# The flagship: MARL-MHSA on P2 (3 pursuers, data-driven model with noise), discrete actions,
# trained with P2's protocol: against adversarially trained evaders (drawn per episode per env
# slot from a pool with scripted ones). The learned pool members are shipped
# (policies/data/adversarial*.pt, made by `shoal selfplay`, docs/robustness.md);
# adversarial_2 is left out of training so that the evaluation meets an evader it never saw.
name: p2_mhsa
seed: 0
scenario: p2
# boundary_weight 0.1: 83 % of scripted captures of `flee` happen beyond P2's 2 m area, where
# the full boundary term (up to 10 per step) teaches pursuers not to chase (docs/learning.md).
scenario_overrides: {actions: discrete, boundary_weight: 0.1}
evader: {adversarial: 0.25, adversarial_1: 0.25, sampling: 0.25, flee: 0.25}
algo:
  name: mhsa
  params: {hidden: 64, heads: 4, attn_reg: 0.001, gamma: 0.95, tau: 0.01, lr_actor: 0.001,
           lr_critic: 0.001, alpha: 0.03,
           batch_size: 512, warmup_steps: 2000}
train:
  total_episodes: 5000
  time_limit_s: 480   # about 8 min of training, then the final evaluation
  num_envs: 32
  eval_every: 250
  eval_episodes: 100
  curriculum: true
eval:
  episodes: 200
  evaders: [flee, sampling, adversarial, adversarial_1, adversarial_2]
