# started on AMD EPYC (AVX2): the same config and devices give the same bits on this CPU kind
# code: vbdsqn-jax 0.1.0, git 824d203
name: lunar-10k-fig10
env: LunarLander-v2
algorithms:
- vbdsqn
seeds: 10
first_seed: 0
seed: 0
total_steps: 10000000
total_episodes: 10000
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
tau: 1.0
tau_sweep:
- 20.0
fixed_beta: 0.5
eps_start: 0.5
eps_end: 0.01
eps_decay_steps: 1000000
buffer_size: 10000
batch_size: 32
learning_starts: 1000
target_period: 300
eval_every_episodes: 100
eval_episodes: 50
eval_every_steps: 0
eval_final: true
eval_epsilon: 0.0
chunk_steps: 50000
eval_slots: 4
episode_slots: 4096
matmul_dtype: float32
backend: native
devices: 2
tested: vbdsqn
baselines:
- dqn
- dsn
grid: {}
