# LunarLander-v2's tau sweep (the paper's Fig. 10) at the paper's budget: VBDSQN at
# tau = 1 and 20, 10 seeds each, each run until its 10,000th training episode ends;
# everything else is configs/lunar-10k-episodes.yaml's. tau = 5 with the same seeds is
# that config's VBDSQN (the same protocol), so the two directories pool into one
# tau test:
#   python -m vbdsqn_jax.report.tau docs/results/readings/lunar-10k-episodes RUN_DIR
# Cost, measured: 20 runs to 10,000 episodes took 2.66M-3.88M env steps each, and the
# one 20-run sweep 12,897 s (3.6 h) on a 2-core AVX2 EPYC, over an hour of it beside
# tests (docs/results/readings/lunar-10k-fig10/README.md); most chunks of 50,000 steps
# took 100-130 s while the runs trained. That sweep computed every run until the
# slowest ended; finished runs now leave the program (docs/sweep.md), which, replayed
# on its own runs' finishing steps and the measured cost of a step at each width, cuts
# its stepping 1.20x (benchmarks/README.md).
# Run it as one sweep (`python -m vbdsqn_jax.sweep configs/lunar-10k-fig10.yaml`), or as
# two shards of five seeds joined with merge:
#   python -m vbdsqn_jax.sweep configs/lunar-10k-fig10.yaml --set first_seed=0 seeds=5 --out runs/lunar-10k-fig10-s0
#   python -m vbdsqn_jax.sweep configs/lunar-10k-fig10.yaml --set first_seed=5 seeds=5 --out runs/lunar-10k-fig10-s5
#   python -m vbdsqn_jax.merge runs/lunar-10k-fig10 runs/lunar-10k-fig10-s0 runs/lunar-10k-fig10-s5
name: lunar-10k-fig10
env: LunarLander-v2
algorithms: [vbdsqn]
seeds: 10
total_episodes: 10000
total_steps: 10000000
eps_decay_steps: 1000000
tau: 1.0
tau_sweep: [20.0]
eval_every_episodes: 100
eval_episodes: 50
batch_size: 32
learning_starts: 1000
chunk_steps: 50000
