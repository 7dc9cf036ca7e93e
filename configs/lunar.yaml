# LunarLander-v2, the paper's Section 3.3 / Fig. 7 / Fig. 10 protocol.
# Paper: 20 runs per algorithm; greedy policy tested for 50 episodes every 100
# training episodes. LunarLander-v2 is gymnasium's Box2D LunarLander (v3 dynamics;
# without wind v2 and v3 share them), 1000-step cap, stepped by the native C++ port on
# CPU (`backend: auto`; `--set backend=jax` for the JAX port). Section 3 hyper-parameters
# are the defaults.
# Budget: 1,000,000 env steps per run: 1,613-2,914 training episodes measured (the
# paper's curves reach ~10,000 episodes; raise total_steps to get there).
# Cost (2 cores, AMD EPYC, AVX2, native step; docs/results/lunar-paper/README.md):
# 100 runs x 1M = 100M env steps plus the greedy evaluation, 907-1,057 s per chunk of
# 5M env steps when nothing else ran: ~5.5 h for the 20 chunks, compile included
# (measured 15 s alone). The update sets that time (90 % of a training step; the
# native env step is 10 %): ~4.5 h update, ~0.5 h acting, ~0.35 h evaluation
# (benchmarks/README.md). Where the same-shaped CartPole update runs 3x faster
# (17-21k env-steps/s against 6.3k here) the split gives about 2 h.
# `python -m vbdsqn_jax.sweep configs/lunar.yaml --dry-run` prints an estimate.
# --resume continues after an interruption. For a first look (12 runs x 200k):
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
