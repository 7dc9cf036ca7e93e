# A real training job that finishes in a few minutes on a laptop CPU: DQN, DSN and
# VBDSQN on CartPole-v1, 4 seeds each, 60,000 env steps. The paper's protocol is in
# cartpole.yaml; this one uses lr 1e-3 and a faster ε decay so CartPole is learned
# within the budget (the paper's lr 1e-4 needs ~10× more steps).
name: quickstart
env: CartPole-v1
algorithms: [dqn, dsn, vbdsqn]
seeds: 4
total_steps: 60000
lr: 1.0e-3
eps_decay_steps: 30000
tau: 5.0
tau_sweep: [1.0, 20.0]
eval_every_episodes: 20
eval_episodes: 10
chunk_steps: 10000
eval_slots: 8
episode_slots: 512
