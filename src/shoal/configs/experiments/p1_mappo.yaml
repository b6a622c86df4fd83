# P1 with MAPPO: 2 pursuers, tail-beat kinematics, global observations, continuous actions
# (MAPPO's tanh-squashed Gaussian actor; QMIX and COMA learn discrete actions only).
name: p1_mappo
seed: 0
scenario: p1
evader: flee
algo:
  name: mappo
  params: {hidden: 64, rollout_steps: 64, epochs: 10, minibatches: 4, lr_actor: 0.0005,
           lr_critic: 0.0005, gamma: 0.99, gae_lambda: 0.95, clip: 0.2, value_clip: 0.2,
           entropy_coef: 0.01, value_norm: true}
train:
  total_episodes: 10000
  num_envs: 32
  eval_every: 500
  eval_episodes: 100
  curriculum: true
eval:
  episodes: 200
  evaders: [flee, sampling]
