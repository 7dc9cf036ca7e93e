# LunarLander-v2 to the paper's Fig. 7 budget: each run trains until its 10,000th
# training episode ends (`total_episodes`), under the default reading.
# 10 seeds x DQN, DSN and VBDSQN (tau = 5); everything else is configs/lunar.yaml's.
# eps decays over 1,000,000 env steps, as in configs/lunar.yaml: seed s of this
# config starts from the same network and env seed as seed s of that config's
# 1M-step run and explores on the same schedule, so the two compare at equal
# episode counts (`python -m vbdsqn_jax.report.compare RUN_DIR_1M RUN_DIR_10K
# --episodes N`; a different batch of runs rounds the last float bits differently,
# so they are the same runs in distribution, not bit for bit).
# total_steps is a cap only (10,000 episodes take ~3-6M steps at the 1M-step run's
# episode lengths). Cost: about 30 runs x 5M = 150M env steps, ~8 h on 2 cores;
# `--dry-run` prints the cap's estimate. Runs that have their episodes stop while the
# others go on, and leave the program once enough have (docs/sweep.md; replayed on the
# committed run's finishing steps, 1.17x less stepping: benchmarks/README.md). Too long for one sitting, it can be trained as seed shards that each
# finish on their own and are then joined (python -m vbdsqn_jax.merge):
#   python -m vbdsqn_jax.sweep configs/lunar-10k-episodes.yaml --set first_seed=0 seeds=1 --out runs/lunar-10k-s0
#   ... first_seed=1 ... first_seed=9 ...
#   python -m vbdsqn_jax.merge runs/lunar-10k-episodes runs/lunar-10k-s*
name: lunar-10k-episodes
env: LunarLander-v2
algorithms: [dqn, dsn, vbdsqn]
seeds: 10
total_episodes: 10000
total_steps: 10000000
eps_decay_steps: 1000000
tau: 5.0
tau_sweep: []
eval_every_episodes: 100
eval_episodes: 50
batch_size: 32
learning_starts: 1000
chunk_steps: 50000
