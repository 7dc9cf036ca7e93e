# MountainCar-v0's tau sweep (the paper's Fig. 9) under the 600-step cap: VBDSQN at
# tau = 0.5, 1, 2, 10 and 20, 10 seeds each, 1M env steps per run; everything else is
# configs/mountaincar.yaml's. tau = 5 with the same seeds is the VBDSQN of
# docs/results/readings/mountaincar-cap600/ (same config, same seeds: the same runs).
# Cost: 50 runs x 1M = 50M env steps, about 45 min on 2 CPU cores at the 600-step
# cap run's rate (docs/results/readings/mountaincar-cap600/).
name: mountaincar-fig9
env: MountainCar-v0
algorithms: [vbdsqn]
seeds: 10
total_steps: 1000000
episode_cap: 600
tau: 0.5
tau_sweep: [1.0, 2.0, 10.0, 20.0]
eval_every_episodes: 100
eval_episodes: 20
batch_size: 32
learning_starts: 1000
chunk_steps: 50000
eval_slots: 8
