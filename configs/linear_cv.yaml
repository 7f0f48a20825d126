# Linear constant-velocity target in 2-D, position measurements: here the EKF is the
# exact Kalman filter, so this is the sanity check of the learning machinery.
#   true    Q σ (p_x, p_y, v_x, v_y) = 0.05, 0.05, 0.1, 0.1    R σ = 0.2, 0.2
#   initial Q σ                      = 0.15, 0.0167, 0.3, 0.0333  R σ = 0.6, 0.0667
seed_everything: 0
trainer:
  max_epochs: 6
  accelerator: cpu
  devices: 1
  log_every_n_steps: 1       # one full-batch step per epoch: log every step
  default_root_dir: runs/linear_cv
  num_sanity_val_steps: 0
model:
  loss: innovation_nll
  optimizer: {name: lbfgs, lr: 1.0, max_iter: 20, history_size: 20}
  export_path: runs/linear_cv/learned_params.yaml
  filter:
    motion: {class: ConstantVelocity, num_axes: 2}
    process_noise: {std: [0.15, 0.016666666666666666, 0.3, 0.03333333333333333]}
    sensors:
      position:
        model: {class: LinearObservation, matrix: [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]]}
        noise: {std: [0.6, 0.06666666666666667]}
data:
  num_val_sequences: 64
  simulation:
    num_sequences: 256
    num_steps: 200
    dt: 0.1
    seed: 0
    controls: {mean: [0.0], amplitude: [0.0]}
    initial_state: {low: [-1.0, -1.0, -1.0, -1.0], high: [1.0, 1.0, 1.0, 1.0]}
    initial_std: [0.5, 0.5, 0.5, 0.5]
    filter:
      motion: {class: ConstantVelocity, num_axes: 2}
      process_noise: {std: [0.05, 0.05, 0.1, 0.1]}
      sensors:
        position:
          model: {class: LinearObservation, matrix: [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]]}
          noise: {std: [0.2, 0.2]}
