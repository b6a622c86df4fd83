# P2: 3 pursuers, the data-driven CPG model with noise, local observations, p2 rewards.
# Every figure of this scenario is a default of shoal.config.ScenarioConfig (the one source);
# this file names it and adds what is not a default: its curriculum stages.
name: p2
curriculum:
  stages:
    - {name: wide-net, capture_radius: 0.6, evader_speed_factor: 0.6, evader_yaw_factor: 1.0, spawn_min_separation: 1.0}
    - {name: closing, capture_radius: 0.45, evader_speed_factor: 0.8, evader_yaw_factor: 1.15, spawn_min_separation: 1.5}
    - {name: near-full, capture_radius: 0.35, evader_speed_factor: 1.0, evader_yaw_factor: 1.33, spawn_min_separation: 2.0}
