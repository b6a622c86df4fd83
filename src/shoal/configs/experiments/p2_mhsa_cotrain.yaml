# The robust flagship: p2_mhsa's recipe (its pool, prioritized draws, reward, curriculum and
# learner) with a live attacker trained inside the pool (co-training, shoal.train.live): a
# MARL-MHSA evader (p2_evader's learner) plays half of the episodes and keeps learning
# against the current team. 64 envs and two updates per batched step keep the team's updates
# per transition as p2_mhsa's; 14000 episodes (about half of them against the pool).
# Seed 6 (never tuned on): every shipped evader and flee/sampling 100 % (200 episodes each),
# fresh 1.6M-step MARL-MHSA best responses 82.2 / 80.6 % (p2_mhsa's five generations, seed 2:
# 44.2 / 53.0 %), the first evaluation below 90 % at 0.69-0.86M attacker steps (p2_mhsa:
# 0.48-0.53M) (docs/robustness.md, "Co-training"). Seeds 7 and 8, run afterwards with nothing
# changed: the worse of two such attackers 88.4 % and 94.2 % (97-100 % at 0.8M; a 3.2M one
# on seed 7: 71.0 %), every shipped and held-out evader >= 98.5 %. About twice p2_mhsa's training (2085 s
# with other work on the cores), so `make demo` keeps p2_mhsa; this recipe's seed-6 team
# ships as the pretrained team `p2_mhsa_cotrain` (also named `flagship`).
base: p2_mhsa
name: p2_mhsa_cotrain
seed: 6
algo:
  name: mhsa
  params: {hidden: 64, heads: 4, attn_reg: 0.001, gamma: 0.99, tau: 0.01, lr_actor: 0.001,
           lr_critic: 0.001, alpha: 0.03,
           batch_size: 512, warmup_steps: 2000, updates_per_step: 2, update_every: 1}
train:
  total_episodes: 14000
  num_envs: 64
  # the live attacker: p2_evader's learner, drawn for half of the episodes whatever the
  # prioritized draws give the pool (with a pool weight it was drawn for 1.8 % of the slots
  # and never learned; with share 0.25 at 32 envs it got 9 % of the env steps and stayed
  # harmless: 43 % capture at 1.6M, docs/robustness.md)
  live_opponent: p2_evader
  live_share: 0.5
