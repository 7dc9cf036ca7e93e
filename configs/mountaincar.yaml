# MountainCar-v0, the paper's Section 3.2 / Fig. 5 / Fig. 9 protocol.
# Paper: 10 runs per algorithm; greedy policy tested for 20 episodes every 100
# training episodes. Section 3 hyper-parameters are the defaults.
# Episode cap 600, not gymnasium's 200: the paper gives no cap, but its Random score of
# exactly -600.0 is what uniform random actions score under a 600-step cap (they never
# reach the flag in 600 steps); a shorter cap scores above it, a longer one below. `--set episode_cap=null`
# runs gymnasium's 200 (docs/results/mountaincar-paper/ ran that way).
# Budget: 1,000,000 env steps per run, about 1,700–6,400 training episodes at this cap
# (5,000–6,800 at 200; the paper's curves show 3,000 episodes "to the end" and beyond).
# Cost: 80 runs x 1M = 80M env steps, about 70 minutes on 2 CPU cores (80 runs under
# the 200-step cap: docs/results/mountaincar-paper/; 30 runs under this cap took 26
# min, the same cost per run: docs/results/readings/mountaincar-cap600/).
name: mountaincar
env: MountainCar-v0
algorithms: [dqn, dsn, vbdsqn]
seeds: 10
total_steps: 1000000
episode_cap: 600
tau: 5.0
tau_sweep: [0.5, 1.0, 2.0, 10.0, 20.0]   # Fig. 9
eval_every_episodes: 100
eval_episodes: 20
batch_size: 32
learning_starts: 1000
chunk_steps: 50000
eval_slots: 8
