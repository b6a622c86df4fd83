# The flagship: MARL-MHSA on P2 (3 pursuers, data-driven model with noise), discrete actions,
# trained with P2's protocol: against adversarially trained evaders (drawn per episode per env
# slot from a pool with scripted ones). The learned pool members are shipped
# (policies/data/adversarial*.pt, three best responses made by `shoal selfplay` with seeds
# 0-2, docs/robustness.md). In the previous release, with adversarial_2 held out of the pool,
# seed 0 caught it in only 4.4 % of 500 episodes (and the other two in 100 %): learned teams
# overfit the evaders they met, so every shipped one is in the pool, and unseen evaders are
# measured by `shoal exploit` and against benchmarks/heldout_evaders/ (docs/robustness.md).
name: p2_mhsa
seed: 0
scenario: p2
# boundary_weight 0.1: 83 % of scripted captures of `flee` happen beyond P2's 2 m area, where
# the full boundary term (up to 10 per step) teaches pursuers not to chase (docs/learning.md).
scenario_overrides: {actions: discrete, boundary_weight: 0.1}
evader: {adversarial: 0.2, adversarial_1: 0.2, adversarial_2: 0.2, sampling: 0.2, flee: 0.2}
algo:
  name: mhsa
  # gamma 0.99 (P2 gives no value): a 100-step horizon spans an episode (120 steps of 0.5 s);
  # with 0.95 (10 s) seed 1 caught the previous release's adversarial_2 in 9 % and sampling
  # in 92.5 %, with 0.99 in 42.5 % and 100 % (docs/robustness.md).
  params: {hidden: 64, heads: 4, attn_reg: 0.001, gamma: 0.99, tau: 0.01, lr_actor: 0.001,
           lr_critic: 0.001, alpha: 0.03,
           batch_size: 512, warmup_steps: 2000}
train:
  total_episodes: 5000
  time_limit_s: 600   # at most 10 min of training, then the final evaluation
  num_envs: 32
  eval_every: 250
  eval_episodes: 100
  curriculum: true
  # the run's policy is its best periodic evaluation on the full task against the pool:
  # the policy oscillates (seed 1's evaluations: 79-97 % over the last 1500 episodes); seed
  # 1's last checkpoint caught evaders it never met in 36-99 %, its best in 60-100 %
  # (docs/robustness.md)
  policy_checkpoint: best
eval:
  episodes: 200
  evaders: [flee, sampling, adversarial, adversarial_1, adversarial_2]
