# MountainCar-v0, the paper's Section 3.2 / Fig. 5 / Fig. 9 protocol.
# Paper: 10 runs per algorithm; greedy policy tested for 20 episodes every 100
# training episodes; 200-step episodes (gymnasium's cap). Section 3 hyper-parameters
# are the defaults.
# Budget: 1,000,000 env steps per run, about 5,000–7,000 training episodes (the
# paper's curves show 3,000 episodes "to the end" and beyond).
# Cost: 80 runs x 1M = 80M env steps. Measured (docs/results/mountaincar-paper/,
# 2026-12-17, 2 CPU cores): 6,141 s of wall time, of which ~34 min the run was paused
# for benchmarks, so about 70 minutes of running time, compile (5 min) included.
name: mountaincar
env: MountainCar-v0
algorithms: [dqn, dsn, vbdsqn]
seeds: 10
total_steps: 1000000
tau: 5.0
tau_sweep: [0.5, 1.0, 2.0, 10.0, 20.0]   # Fig. 9
eval_every_episodes: 100
eval_episodes: 20
batch_size: 32
learning_starts: 1000
chunk_steps: 50000
eval_slots: 8
