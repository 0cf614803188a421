command: transfer
env: PTL-Baoding-Small-v0
source: /work/exp/agents/seed6.zip
method: ptl
selection: priority
source_buffer: /work/main/ptl_agents/pretrained/baoding-big/replay_buffer.npz
preset: cpu_float32
planner: mppi
horizon: 7
n_samples: 200
planner_kwargs:
  kappa: 20.0
  sigma: 0.3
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
precision: float32
known_targets: true
deterministic_planning:
  risk_aversion: 1.0
  planner_kwargs:
    kappa: 15.0
    include_mean: true
  n_samples: 700
  target_lead: 0.5
n_initial_epochs: 40
max_gradient_steps: 1500
member_batches: independent
action_noise: 0.1
pre_drop_restarts: 6
pre_drop_restart_steps: 10
pre_drop_restart_noise: 0.3
device: auto
total_timesteps: 1000000000
seed: 1
eval_episodes: 10
minutes: 95.0
snapshot_minutes: 10.0
