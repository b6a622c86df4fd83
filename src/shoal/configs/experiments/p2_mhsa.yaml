# The flagship: MARL-MHSA on P2 (3 pursuers, data-driven model with noise), discrete actions,
# trained with P2's protocol: against adversarially trained evaders (drawn per episode per env
# slot from a pool with scripted ones). The learned pool members are shipped
# (policies/data/adversarial*.pt, docs/robustness.md gives each one's command): five
# generations of best responses, adversarial..adversarial_2 against teams trained on
# {flee, sampling}, adversarial_3..adversarial_5 against teams trained on the first
# generation, adversarial_6..adversarial_9 against teams trained on the first two,
# adversarial_10..adversarial_13 against the three-generation flagship, and
# adversarial_14, adversarial_15: 1.6M-step best responses (four times the earlier attacks'
# budget) to four-generation teams. A team's robustness is a curve over the attacker's
# budget (`shoal exploit`: capture against a fresh best response at 0.4M / 0.8M / 1.6M env
# steps). Four generations: 97-99 % at 0.4M for the 400k-step figures of their release, but
# 20-33 % at 1.6M; five generations (seed 2, never tuned on), worst of two MARL-MHSA
# attackers: 94 % at 0.4M, 74 % at 0.8M, 44.2 % at 1.6M, 42.4 % at 3.2M (one attacker);
# a MAPPO attacker 86.8 % at 1.6M (docs/robustness.md, "Exploitability as a curve").
# The co-trained variant p2_mhsa_cotrain (a live attacker trained inside this pool, about
# twice the training) holds 82.2 / 80.6 % at 1.6M; its seed-6 team ships as `flagship`.
# Learned teams overfit the evaders they met, so every shipped one is in the pool, and unseen
# evaders are measured by `shoal exploit` and against benchmarks/heldout_evaders/.
name: p2_mhsa
seed: 0
scenario: p2
# boundary_weight 0.1: 83 % of scripted captures of `flee` happen beyond P2's 2 m area, where
# the full boundary term (up to 10 per step) teaches pursuers not to chase (docs/learning.md).
# distance_term stays P2's own: the team's nearest distance (distance_term: nearest) over the
# first two generations missed the capture target on seed 2 (adversarial 89.8 %) and was no
# less exploitable there (19.0 %) (docs/robustness.md).
scenario_overrides: {actions: discrete, boundary_weight: 0.1}
evader: [adversarial, adversarial_1, adversarial_2, adversarial_3, adversarial_4, adversarial_5,
         adversarial_6, adversarial_7, adversarial_8, adversarial_9, adversarial_10,
         adversarial_11, adversarial_12, adversarial_13, adversarial_14, adversarial_15,
         sampling, flee]
algo:
  name: mhsa
  # gamma 0.99 (P2 gives no value): a 100-step horizon spans an episode (120 steps of 0.5 s);
  # with 0.95 (10 s) seed 1 caught the previous release's adversarial_2 in 9 % and sampling
  # in 92.5 %, with 0.99 in 42.5 % and 100 % (docs/robustness.md).
  # batch_size 512, one update per batched env step of 32 envs (algo.params.update_every,
  # docs/learning.md "Update schedule"): with batch 256 (the update 0.55x as costly) seed 1
  # caught adversarial in 86 % and adversarial_2 in 78 % (512: 100 % and >= 98 %), and its
  # own 1.6M-step best responses got below 90 % capture sooner (docs/robustness.md)
  params: {hidden: 64, heads: 4, attn_reg: 0.001, gamma: 0.99, tau: 0.01, lr_actor: 0.001,
           lr_critic: 0.001, alpha: 0.03,
           batch_size: 512, warmup_steps: 2000, updates_per_step: 1, update_every: 1}
train:
  # 7000: with four generations, 5000 episodes left seed 0 at 20 % against adversarial_2 and
  # seed 1 at 50 % against adversarial_4; 7000 took 639 s on 2 idle cores (2 threads)
  total_episodes: 7000
  num_envs: 32
  eval_every: 250
  eval_episodes: 100
  curriculum: true
  # the run's policy is its best periodic evaluation on the full task against the pool:
  # the policy oscillates (seed 1's evaluations: 79-97 % over the last 1500 episodes); seed
  # 1's last checkpoint caught evaders it never met in 36-99 %, its best in 60-100 %
  # (docs/robustness.md)
  policy_checkpoint: best
  # prioritized draws from the pool, weight ~ (the member's win rate against the team + 0.1):
  # an evader the team loses to is met up to 11x as often as one it always catches. With
  # uniform draws seed 0 caught adversarial / adversarial_2 in 31 / 21.5 % (200 episodes);
  # with pfsp in 93 / 88 %, seed 1 in 100 / 100 %. A floor of 1.0 (up to 2x) did as well on
  # seed 0 and failed on seed 1 (37 / 19.5 %) (docs/robustness.md)
  opponent_sampling: pfsp
  pfsp_floor: 0.1
eval:
  episodes: 200
  evaders: [flee, sampling, adversarial, adversarial_1, adversarial_2, adversarial_3,
            adversarial_4, adversarial_5, adversarial_6, adversarial_7, adversarial_8,
            adversarial_9, adversarial_10, adversarial_11, adversarial_12, adversarial_13,
            adversarial_14, adversarial_15]
