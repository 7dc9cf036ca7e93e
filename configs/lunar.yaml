# LunarLander-v2, the paper's Section 3.3 / Fig. 7 / Fig. 10 protocol.
# Paper: 20 runs per algorithm; greedy policy tested for 50 episodes every 100
# training episodes. Our LunarLander-v2 is the JAX port of gymnasium's Box2D
# LunarLander (v3 dynamics; without wind v2 and v3 share them), 1000-step cap.
# Section 3 hyper-parameters are the defaults.
# Budget: 1,000,000 env steps per run: 1,647-2,914 training episodes measured (the
# paper's curves reach ~10,000 episodes; raise total_steps to get there).
# Cost: 100 runs x 1M = 100M env steps plus the greedy evaluation. Measured, the whole
# config as shipped (docs/results/lunar-paper/, 2026-12-16/17, 2 CPU cores, resumed
# across three sessions): 4.8-5.1k env-steps/s summed with evaluation when alone on the
# machine, so about 5.5-5.8 h of wall time (the last 30M env steps took 6,106 s,
# 4.9k/s, with only a low-priority job beside); each resume recompiled in ~2 min.
# That was before the env's small-batch contact solve and the evaluation in waves
# (2026-12-17): late-training chunks now run ~1.2x faster (benchmarks/README.md), so
# about 4.5-5 h for the whole config by that ratio; not yet measured as a full run.
# The first chunks run faster (8.3-8.5k env-steps/s over the first 60k steps,
# benchmarks/lunar_sweep_speed.py); benchmarks/lunar_late_profile.py splits a late
# chunk's cost. --resume continues after an interruption.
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
