# LunarLander-v2, the paper's Section 3.3 / Fig. 7 / Fig. 10 protocol.
# Paper: 20 runs per algorithm; greedy policy tested for 50 episodes every 100
# training episodes. Our LunarLander-v2 is the JAX port of gymnasium's Box2D
# LunarLander (v3 dynamics; without wind v2 and v3 share them), 1000-step cap.
# Section 3 hyper-parameters are the defaults.
# Budget: 1,000,000 env steps per run, about 3,000–6,000 training episodes (the
# paper's curves reach ~10,000 episodes; raise total_steps to get there).
# Cost: 100 runs x 1M = 100M env steps plus the greedy evaluation. Measured at this
# config's shape (100 runs, 2 CPU cores, benchmarks/lunar_sweep_speed.py, first 60k
# steps of each run): 8.3-8.5k env-steps/s summed with evaluation, i.e. about 3.3-3.4
# hours for the whole config (estimated from that rate; not yet run to the end).
# The full config, run from 2026-12-16 21:02 with other work on the same 2 cores: the
# first 300k steps of every run (30M env steps) took 6,142 s, 4.9k env-steps/s summed,
# its first chunk (compile + 50k steps per run) 1,096 s; at that rate the whole config
# takes ~5.7 h. (Run directory: docs/results/lunar-paper/ once complete.)
# Compile + first chunk of 20k steps: 5-5.5 min. For a first look (12 runs x 200k steps):
#   python -m vbdsqn_jax.sweep configs/lunar.yaml --set seeds=4 total_steps=200000 "tau_sweep=[]"
# and `eval_episodes=10` cuts the evaluation's work 5x (at the cost of noisier points).
name: lunar
env: LunarLander-v2
algorithms: [dqn, dsn, vbdsqn]
seeds: 20
total_steps: 1000000
tau: 5.0
tau_sweep: [1.0, 20.0]   # Fig. 10
eval_every_episodes: 100
eval_episodes: 50
batch_size: 32
learning_starts: 1000
chunk_steps: 50000
