# Quadrotor (p, R, v, ω) driven by collective thrust ρ and body torque τ, with the
# end-of-step acceleration a as a state and random-walk gyroscope / accelerometer biases
# b_g, b_a (RandomWalkStates): 27 entries, tangent 21. A strapdown IMU (gyro + accel) at
# 50 Hz (every step) and a GPS position fix at 10 Hz (every 5th step: multi-rate through
# the masks). The simulator uses the TRUE values under data.simulation.filter; the model
# starts from deliberately WRONG values under model.filter: every learned σ ×3 or ÷3.
#
# Q σ per step (dt = 0.02 s), tangent order p, φ, v, ω, a, b_g, b_a:
#   learned  v 0.05 m/s (wind gusts), b_g 2e-3 rad/s, b_a 1e-2 m/s²
#   fixed    p, φ, ω 1e-4 and a 1e-3 (process_noise.fixed): ṗ = v and Ṙ = R ω^ are exact,
#            the rigid-body rate dynamics with the commanded torques are trusted, and a is
#            a function of the state and the thrust; a small known jitter, not a parameter.
#            (ω noise and gyro-bias drift both look like a random walk to the gyro; only
#            the attitude, seen through GPS, tells them apart, far too weakly to learn both.)
# R σ: gyro 0.01 rad/s, accel 0.05 m/s², GPS 0.02 m (RTK-grade)
#
# The bias drifts are ≈ 100× a MEMS IMU's (b_g 0.014 rad/s/√s, b_a 0.07 m/s²/√s) so that
# 512 × 2 s of data pin them to a few per cent: learning real drift rates takes hours of
# logs. Controls: ρ = m g ± 1.5 N, τ ± 2e-3 N·m (smooth sinusoids, periods 1–5 s); m = 1 kg,
# J = diag(0.01, 0.01, 0.02) kg·m². True initial state: level at the origin retracted by
# a uniform tangent offset; biases up to ±0.02 rad/s and ±0.2 m/s².
seed_everything: 0
trainer:
  max_epochs: 4              # one epoch = one full-batch L-BFGS step (up to 20 iterations);
                             # converged after 2, a converged epoch costs 1 evaluation
  accelerator: cpu
  devices: 1
  log_every_n_steps: 1       # one full-batch step per epoch: log every step
  enable_checkpointing: true
  default_root_dir: runs/quadrotor_imu_gps
  num_sanity_val_steps: 0
model:
  loss: innovation_nll
  optimizer:
    name: lbfgs
    lr: 1.0
    max_iter: 20
    history_size: 20
  export_path: runs/quadrotor_imu_gps/learned_params.yaml
  filter:
    motion: &motion
      class: RandomWalkStates
      base: {class: QuadrotorDynamics, mass: 1.0, inertia: [0.01, 0.01, 0.02], acceleration_state: true}
      states: {b_g: 3, b_a: 3}
    process_noise:
      std: [1.0e-4, 1.0e-4, 1.0e-4, 1.0e-4, 1.0e-4, 1.0e-4,
            0.15, 0.016666666666666666, 0.15,
            1.0e-4, 1.0e-4, 1.0e-4,
            1.0e-3, 1.0e-3, 1.0e-3,
            6.0e-3, 6.666666666666667e-4, 6.0e-3,
            3.3333333333333335e-3, 0.03, 3.3333333333333335e-3]
      fixed: [0, 1, 2, 3, 4, 5, 9, 10, 11, 12, 13, 14]
      learnable: true
    sensors:
      imu:
        model: {class: IMU}
        noise: {std: [0.03, 0.0033333333333333335, 0.03, 0.016666666666666666, 0.15, 0.016666666666666666], learnable: true}
      gps:
        model: {class: PositionSensor}
        noise: {std: [0.06, 0.006666666666666667, 0.06], learnable: true}
data:
  num_val_sequences: 64
  simulation:
    num_sequences: 512
    num_steps: 100
    dt: 0.02
    seed: 0
    rates: {gps: 5}
    controls:
      mean: [9.81, 0.0, 0.0, 0.0]
      amplitude: [1.5, 0.002, 0.002, 0.002]
      period: [1.0, 5.0]
    initial_state:
      mean: [0.0, 0.0, 0.0,  1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0,
             0.0, 0.0, 0.0,  0.0, 0.0, 0.0,  0.0, 0.0, 0.0,  0.0, 0.0, 0.0,  0.0, 0.0, 0.0]
      spread: [1.0, 1.0, 1.0,  0.1, 0.1, 0.1,  0.5, 0.5, 0.5,  0.05, 0.05, 0.05,
               0.0, 0.0, 0.0,  0.02, 0.02, 0.02,  0.2, 0.2, 0.2]
    initial_std: [0.05, 0.05, 0.05,  0.01, 0.01, 0.01,  0.05, 0.05, 0.05,  0.01, 0.01, 0.01,
                  0.1, 0.1, 0.1,  0.002, 0.002, 0.002,  0.02, 0.02, 0.02]
    filter:
      motion: *motion
      process_noise:
        std: [1.0e-4, 1.0e-4, 1.0e-4, 1.0e-4, 1.0e-4, 1.0e-4,
              0.05, 0.05, 0.05,  1.0e-4, 1.0e-4, 1.0e-4,  1.0e-3, 1.0e-3, 1.0e-3,
              2.0e-3, 2.0e-3, 2.0e-3,  1.0e-2, 1.0e-2, 1.0e-2]
        fixed: [0, 1, 2, 3, 4, 5, 9, 10, 11, 12, 13, 14]
      sensors:
        imu:
          model: {class: IMU}
          noise: {std: [0.01, 0.01, 0.01, 0.05, 0.05, 0.05]}
        gps:
          model: {class: PositionSensor}
          noise: {std: [0.02, 0.02, 0.02]}
