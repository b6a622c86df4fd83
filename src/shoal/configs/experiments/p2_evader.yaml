# Self-play, evader side: a best-response evader against frozen pursuers (a run folder, a
# scripted team such as voronoi, or a pool of them), with P2's learner on the evader's side.
# Used by `shoal selfplay` and `shoal exploit`; by hand:
#   shoal train p2_evader train.opponent_run=runs/p2_mhsa --out runs/p2_evader
# boundary_weight 0.1 as for the pursuers: with P2's full boundary term (up to 10 per step)
# the evader is paid to stay inside the 2 m area, where it is caught, and learns nothing
# (measured: 100 % capture after 2000 episodes). The budget is in env steps, because a losing
# evader's episodes are short: an episode budget gave it few updates against a strong team
# (6000 episodes = 125k env steps, 58 s, no learning), while against a p2_mhsa team trained on
# flee its capture rate fell to ~5 % after ~170k env steps.
name: p2_evader
seed: 0
scenario: p2
scenario_overrides: {actions: discrete, boundary_weight: 0.1}
algo:
  name: mhsa
  params: {hidden: 64, heads: 4, gamma: 0.95, tau: 0.01, lr_actor: 0.001, lr_critic: 0.001,
           alpha: 0.03}
train:
  team: evader
  opponent_run: null   # required: pursuers (a run folder, a scripted team or a pool)
  total_episodes: 1000000    # the env-step budget below ends training
  total_env_steps: 400000    # 12.5k batched steps of 32 envs (one update each)
  num_envs: 32
  curriculum: false
  eval_every: 500
  eval_episodes: 100
eval:
  episodes: 200
