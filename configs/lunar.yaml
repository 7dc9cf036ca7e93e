# LunarLander-v2, the paper's Section 3.3 / Fig. 7 / Fig. 10 protocol.
# Paper: 20 runs per algorithm; greedy policy tested for 50 episodes every 100
# training episodes. LunarLander-v2 is gymnasium's Box2D LunarLander (v3 dynamics;
# without wind v2 and v3 share them), 1000-step cap, stepped by the native C++ port on
# CPU (`backend: auto`; `--set backend=jax` for the JAX port). Section 3 hyper-parameters
# are the defaults.
# Budget: 1,000,000 env steps per run: 1,613-2,914 training episodes measured (the
# paper's curves reach ~10,000 episodes; raise total_steps to get there).
# Cost: 100 runs x 1M = 100M env steps plus the greedy evaluation. On a 2-core AMD EPYC
# Zen 4 (AVX-512), timed from a late state (benchmarks/README.md): 11.7-12.4k env-steps/s
# training, of which learning ~80 % and acting ~20 %; the evaluation adds ~11 %; compile
# ~20 s: about 2.6 h in all. On a 2-core AVX2 EPYC (Zen 3), from the late state of a
# LunarLander run at 2.7M env steps (2026-12-22): 9.5k env-steps/s training (learning
# 85 %, acting 15 %), the evaluation adding ~9 %: about 3.2 h at most, since early chunks
# are faster. The committed run's chunks took ~5.5 h on that kind of machine, with the
# code of its time (docs/results/lunar-paper/README.md).
# `python -m vbdsqn_jax.sweep configs/lunar.yaml --dry-run` times the training step on your machine.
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
