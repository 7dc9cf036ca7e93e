# LunarLander-v2, the paper's Section 3.3 / Fig. 7 / Fig. 10 protocol.
# Paper: 20 runs per algorithm; greedy policy tested for 50 episodes every 100
# training episodes. Our LunarLander-v2 is the JAX port of gymnasium's Box2D
# LunarLander (v3 dynamics; without wind v2 and v3 share them), 1000-step cap.
# Section 3 hyper-parameters are the defaults.
# Budget: 1,000,000 env steps per run, about 3,000–6,000 training episodes (the
# paper's curves reach ~10,000 episodes; raise total_steps to get there).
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
