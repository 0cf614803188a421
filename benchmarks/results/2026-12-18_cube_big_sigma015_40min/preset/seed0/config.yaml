command: learning_speed
env: PTL-Cube-Big-v0
preset: cpu
planner: mppi
horizon: 7
n_samples: 700
planner_kwargs:
  kappa: 20.0
  sigma: 0.15
  beta: 0.6
ensemble_size: 3
net_arch:
- 250
- 250
learning_rate: 0.001
batch_size: 512
n_epochs: 20
n_random_rollouts: 30
random_rollout_length: 30
rollouts_per_iteration: 6
reinitialize_model: false
precision: auto
known_targets: true
deterministic_planning:
  risk_aversion: 1.0
  planner_kwargs:
    kappa: 10.0
    include_mean: true
n_initial_epochs: 40
max_gradient_steps: 1500
device: auto
total_timesteps: 90900
seed: 0
eval_episodes: 10
minutes: null
