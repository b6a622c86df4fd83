# MARL-MHSA as P2 writes it (algo mhsa-p2) on exactly the flagship's protocol: `base: p2_mhsa`
# takes the flagship's scenario, opponent pool and prioritized draws, curriculum, episode
# budget, best checkpoint and evaluation, so `shoal train p2_mhsa_p2` beside
# `shoal train p2_mhsa` (and the bench's p2-table row "MARL-MHSA (P2)") shows what the
# flagship's departures from P2's formulas do (docs/learning.md, "MARL-MHSA: ours and P2's").
base: p2_mhsa
name: p2_mhsa_p2
algo:
  # P2's formulas read literally (algos/mhsa_p2.py): no entropy term, no baseline; the same
  # network sizes, learning rates, gamma and data settings as the flagship
  name: mhsa-p2
  params: {hidden: 64, heads: 4, attn_reg: 0.001, gamma: 0.99, tau: 0.01, lr_actor: 0.001,
           lr_critic: 0.001, batch_size: 512, warmup_steps: 2000, updates_per_step: 1,
           update_every: 1}
