# P1: 2 pursuers, tail-beat kinematics, global observations, p1 rewards, dt 1.0 s.
# Only what differs from the defaults (shoal.config.ScenarioConfig, i.e. p2) is listed.
name: p1
n_pursuers: 2
observation: global
dt: 1.0
max_steps: 60
robots:
  model: tailbeat
  evader: {speed_factor: 1.0}
reward:
  kind: p1
  capture_bonus: 100.0
  capture_bonus_shared: true
  alpha: 0.1
curriculum:
  stages:
    - {name: slow-evader, capture_radius: 0.5, evader_speed_factor: 0.6, spawn_min_separation: 1.0}
