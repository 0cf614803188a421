command: train
env: PTL-Baoding-Small-v0
preset: cpu_float32
learning_rate: 0.001
batch_size: 512
precision: float32
model:
  ensemble_size: 3
  net_arch:
  - 250
  - 250
  weight_init: xavier
  normalizer_update: null
fitting:
  n_epochs: 20
  n_initial_epochs: 40
  max_gradient_steps: 1500
  reinitialize_model: false
  refit_every: 0
  refit_epochs: 40
  train_noise: 0.01
  symmetry_augmentation: true
  member_batches: independent
planner:
  kind: mppi
  horizon: 7
  n_samples: 200
  kwargs:
    kappa: 20.0
    sigma: 0.3
    beta: 0.6
  risk_aversion: 0.0
  known_targets: true
  target_lead: null
evaluation_planner:
  risk_aversion: 1.0
  kwargs:
    kappa: 15.0
    include_mean: true
  n_samples: 700
  target_lead: 0.5
collection:
  n_random_rollouts: 30
  random_rollout_length: 30
  rollouts_per_iteration: 6
  random_steps_per_iteration: 0
  action_noise: 0.1
  exploration_kwargs: {}
  pre_drop_restarts: 6
  pre_drop_lookback:
  - 3
  - 8
  pre_drop_restart_steps: 10
  pre_drop_restart_noise: 0.3
device: auto
total_timesteps: 1000000000
seed: 4
eval_episodes: 10
minutes: 120.0
snapshot_minutes: 10.0
n_envs: 1
experimental:
  random_phase_in_steps: true
  action_noise_correlation: 0.0
  shrink_perturb_every: 0
  shrink_perturb_mix: 0.2
  loss_horizon: 1
  pre_drop_weight: 1.0
  drop_margin: 0.0
  evaluation_drop_margin: null
  drop_risk_weight: 0.0
  evaluation_drop_risk_weight: null
  drop_risk_lookahead: 5
  drop_risk_classifier: null
buffer_size: 200000
termination_penalty: null
