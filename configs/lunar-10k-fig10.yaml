# LunarLander-v2's tau sweep (the paper's Fig. 10) at the paper's budget: VBDSQN at
# tau = 1 and 20, 10 seeds each, each run until its 10,000th training episode ends;
# everything else is configs/lunar-10k-episodes.yaml's. tau = 5 with the same seeds is
# that config's VBDSQN (the same protocol), so the two directories pool into one
# tau test:
#   python -m vbdsqn_jax.report.tau docs/results/readings/lunar-10k-episodes RUN_DIR
# Cost: 20 runs x ~3M env steps (10,000 episodes took 2.5-3.5M steps in the
# 10,000-episode arm), about 2 h on 2 CPU cores as two shards of five seeds (that arm's
# shards of 9 and 12 runs took 3,399 s and 5,116 s):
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
