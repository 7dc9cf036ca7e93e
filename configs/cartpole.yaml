# CartPole-v1, the paper's Section 3.1 / Fig. 3 / Fig. 8 protocol.
# Paper: 10 runs per algorithm; greedy policy tested for 10 episodes every 100
# training episodes; episode cap Δ = 1000 (the registry sets it). Hyper-parameters of
# Section 3 (network 2 × 100 ReLU, Adam lr 1e-4 with β1 = 0.95, clip 10, γ 0.99,
# buffer 10,000, C = 300, ε 0.5 → 0.01 over all steps, τ = 5) are the defaults.
# Budget: 500,000 env steps per run, about 1,000–1,500 training episodes once the
# pole is balanced for most of the 1000-step cap (the paper's curves run to ~1,000).
# Cost: 80 runs x 500k = 40M env steps: 37.5 minutes measured on 2 CPU cores
# (17.8k env-steps/s with evaluation), before chunks ended together on both devices:
# replaying that run's chunk ends, they cost it 1.10x the time its steps needed
# (benchmarks/README.md, "Chunk ends on two devices"). The progress bar shows the ETA.
name: cartpole
env: CartPole-v1
algorithms: [dqn, dsn, vbdsqn]
seeds: 10
total_steps: 500000
tau: 5.0
tau_sweep: [0.5, 1.0, 2.0, 10.0, 20.0]   # Fig. 8: VBDSQN at each τ
eval_every_episodes: 100
eval_episodes: 10
batch_size: 32
learning_starts: 1000
chunk_steps: 25000
