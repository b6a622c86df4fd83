# A best-response evader with another learner: MAPPO on the evader's side, everything else as
# p2_evader (the env-step budget, the scenario, the evaluation). `shoal exploit TEAM
# --attacker p2_evader_mappo` uses it, so a team's exploitability is not a property of one
# attacking learner (docs/robustness.md).
base: p2_evader
name: p2_evader_mappo
algo:
  name: mappo
  params: {hidden: 64, rollout_steps: 64, epochs: 10, minibatches: 4, lr_actor: 0.0005,
           lr_critic: 0.0005, gamma: 0.95, gae_lambda: 0.95, clip: 0.2, value_clip: 0.2,
           entropy_coef: 0.01, value_norm: true}
