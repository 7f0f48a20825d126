# Car-like robot (x, y, θ) with Ackermann steering, driven by speed v and steering angle
# φ (ω = v tan φ / L), and a planar 2-D lidar (Hokuyo-like) measuring the in-plane range
# ρ and the azimuth α of 40 known poles (random, seeded) up to 20 m. dt = 0.1 s.
# The simulator uses the TRUE values under data.simulation.filter; the model starts from
# deliberately WRONG values under model.filter: every σ off by ×3 or ÷3, L +10 %.
#
#   true   Q σ (x, y, θ) per step = 0.02 m, 0.02 m, 0.005 rad   initial 0.06, 0.00667, 0.015
#   true   R σ (ρ, α)             = 0.05 m, 0.01 rad (0.57°)    initial 0.15, 0.00333
#   true   wheelbase L            = 2.7 m                       initial 2.97
#
# Controls: v = 3 m/s ± 1, φ = 0.15 ± 0.2 rad: turns of both signs (φ < 0 15 % of the
# time), turning radius ≥ 5 m, ≈ 7.6 poles in view on average (min_range 0.5 m).
seed_everything: 0
trainer:
  max_epochs: 5              # one epoch = one full-batch L-BFGS step (up to 20 iterations);
                             # converged after 2, a converged epoch costs 1 evaluation
  accelerator: cpu
  devices: 1
  log_every_n_steps: 1       # one full-batch step per epoch: log every step
  enable_checkpointing: true
  default_root_dir: runs/ackermann_lidar
  num_sanity_val_steps: 0
model:
  loss: innovation_nll
  optimizer:
    name: lbfgs
    lr: 1.0
    max_iter: 20
    history_size: 20
  export_path: runs/ackermann_lidar/learned_params.yaml
  filter:
    motion: {class: Ackermann, wheelbase: 2.97, integration: exact, learn_wheelbase: true}
    process_noise: {std: [0.06, 0.006666666666666667, 0.015], learnable: true}
    sensors:
      lidar:
        model: &lidar
          class: RangeAzimuthLidar
          landmarks: {random: {num: 40, low: [-40.0, -40.0, 0.0], high: [40.0, 40.0, 2.0], seed: 2}}
          max_range: 20.0
          min_range: 0.5
        noise: {std: [0.15, 0.0033333333333333335], learnable: true}
data:
  num_val_sequences: 64
  simulation:
    num_sequences: 256
    num_steps: 200
    dt: 0.1
    seed: 0
    controls: {mean: [3.0, 0.15], amplitude: [1.0, 0.2], period: [3.0, 20.0]}
    initial_state: {low: [-5.0, -5.0, -3.14159], high: [5.0, 5.0, 3.14159]}
    initial_std: [0.2, 0.2, 0.05]
    filter:
      motion: {class: Ackermann, wheelbase: 2.7, integration: exact}
      process_noise: {std: [0.02, 0.02, 0.005]}
      sensors:
        lidar:
          model: *lidar
          noise: {std: [0.05, 0.01]}
