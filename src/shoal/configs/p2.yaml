# P2: 3 pursuers, the data-driven CPG model with noise, local observations, p2 rewards.
name: p2
n_pursuers: 3
model: datadriven
actions: continuous
observation: local
reward: p2
dt: 0.5
max_steps: 120
capture_radius: 0.3
sensing_range: 2.5
spawn_min_separation: 2.0
sigma_v: 0.02
sigma_omega: 0.05
evader_speed_factor: 1.2
evader_yaw_factor: 1.33
capture_bonus: 10.0
capture_bonus_shared: false
alpha: 0.15
curriculum:
  threshold: 0.8
  window: 200
  stages:
    - {name: wide-net, capture_radius: 0.6, evader_speed_factor: 0.6, evader_yaw_factor: 1.0, spawn_min_separation: 1.0}
    - {name: closing, capture_radius: 0.45, evader_speed_factor: 0.8, evader_yaw_factor: 1.15, spawn_min_separation: 1.5}
    - {name: near-full, capture_radius: 0.35, evader_speed_factor: 1.0, evader_yaw_factor: 1.33, spawn_min_separation: 2.0}
