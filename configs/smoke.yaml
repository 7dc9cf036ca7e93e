# A tiny end-to-end run for CI: every code path of the sweep in well under a minute.
name: smoke
env: CartPole-v1
algorithms: [dqn, dsn, vbdsqn]
seeds: 2
total_steps: 600
tau: 5.0
tau_sweep: [1.0]
hidden: [32, 32]
buffer_size: 500
batch_size: 16
learning_starts: 100
target_period: 50
eval_every_episodes: 10
eval_episodes: 2
chunk_steps: 200
eval_slots: 4
episode_slots: 64
devices: 2           # a fixed layout, so results are the same bits on any machine
