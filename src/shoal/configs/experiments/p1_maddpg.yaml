# P1: MADDPG, 2 pursuers, tail-beat kinematics, global observations, continuous actions.
# Measured (seeds 0-2, 1 thread on a shared 2-core CPU): >= 96 % capture vs flee on the full
# task after ~1500 episodes (15-20 s), 100 % from ~4000 episodes; the 10000 episodes below take
# 60-95 s. Final 200-episode evaluation: flee 100 % (~9 steps), sampling 100 % (~11-13 steps).
name: p1_maddpg
seed: 0
scenario: p1
evader: flee
algo:
  name: maddpg
  params: {hidden: 64, lr_actor: 0.001, lr_critic: 0.001, gamma: 0.95, tau: 0.01,
           noise_std: 0.3, noise_final: 0.05, noise_decay_updates: 20000, reward_scale: 0.1,
           batch_size: 512, warmup_steps: 2000}
train:
  total_episodes: 10000
  num_envs: 32
  eval_every: 500
  eval_episodes: 100
  curriculum: true
eval:
  episodes: 200
  evaders: [flee, sampling]
