# BenchMARL task config for shoal's p1 scenario (shoal.env.benchmarl.ShoalTask.P1).
# evader: the opponent (a scripted or shipped evader name, or `agent` for a learning group);
# any other key is a scenario field override.
evader: flee
