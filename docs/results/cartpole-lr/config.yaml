# started on AMD EPYC (AVX2): the same config and devices give the same bits on this CPU kind
# code: vbdsqn-jax 0.1.0, git 7d83e0c
name: cartpole-lr
env: CartPole-v1
algorithms:
- dqn
- dsn
- vbdsqn
seeds: 10
first_seed: 0
seed: 0
total_steps: 500000
total_episodes: null
episode_cap: null
hidden:
- 100
- 100
init: tensorflow
lr: 0.0001
adam_b1: 0.95
adam_b2: 0.999
adam_eps: 1.0e-08
max_grad_norm: 10.0
clip: global_norm
gamma: 0.99
tau: 5.0
tau_sweep: []
fixed_beta: 0.5
eps_start: 0.5
eps_end: 0.01
eps_decay_steps: null
buffer_size: 10000
batch_size: 32
learning_starts: 1000
target_period: 300
eval_every_episodes: 100
eval_episodes: 10
eval_every_steps: 0
eval_final: true
eval_epsilon: 0.0
chunk_steps: 25000
eval_slots: 4
episode_slots: 256
matmul_dtype: float32
backend: jax
devices: 2
tested: vbdsqn
baselines:
- dqn
- dsn
grid:
  lr:
  - 3.0e-05
  - 0.0001
  - 0.0003
  - 0.001
