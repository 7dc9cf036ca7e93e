# CartPole-v1 at the paper's protocol, swept over the learning rate: does VBDSQN's
# standing against DQN and DSN depend on it? The paper gives one learning rate (1e-4)
# and no tuning. Everything else is configs/cartpole.yaml's (Section 3.1's protocol),
# at the main τ = 5 only.
# Runs: 3 algorithms × 4 learning rates × 10 seeds = 120, one compiled program (a new
# learning rate is a new traced number, not a new program).
# The test, stated before the run (docs/sensitivity.md): per algorithm, a one-way ANOVA
# and Kruskal–Wallis of the after-convergence score over the four learning rates; per
# baseline, the two-way ANOVA algorithm × lr, whose interaction term says whether
# VBDSQN's advantage depends on the learning rate (p < 0.05); the same for the learning
# speed. `python -m vbdsqn_jax.report.sensitivity RUN_DIR --key lr`.
# Cost: 120 runs × 500k = 60M env steps: 2.7 h of wall time on a 2-core AVX2 EPYC (about 0.5 h of it paused for benchmarks), with the paper's
# evaluation (`--dry-run` times the training on your machine). Result: docs/results/cartpole-lr/.
# That run predates chunks that end together on both devices: replaying its own chunk
# ends, it spent 1.39x the time its steps needed, and the sweep's loop from its 60k-step
# state now runs 1.13-1.26x faster (benchmarks/README.md, "Chunk ends on two devices").
name: cartpole-lr
env: CartPole-v1
algorithms: [dqn, dsn, vbdsqn]
seeds: 10
total_steps: 500000
tau: 5.0
tau_sweep: []
eval_every_episodes: 100
eval_episodes: 10
batch_size: 32
learning_starts: 1000
chunk_steps: 25000
grid:
  lr: [3.0e-5, 1.0e-4, 3.0e-4, 1.0e-3]
