# Differential-drive robot (x, y, θ) driven by its wheel encoders: the control of a step
# is the pair of tick counts (n_L, n_R) of that step (N = 1024 ticks per revolution;
# d = π D n / N per wheel, v = (d_L + d_R)/(2τ), ω = (d_R − d_L)/(ℓτ)), and a range-bearing
# sensor (e.g. UWB anchors with an antenna array) to 15 known beacons (random, seeded)
# up to 12 m. dt = 0.1 s. Q is the error left after the odometry step (wheel slip).
# The simulator uses the TRUE values under data.simulation.filter; the model starts from
# deliberately WRONG values under model.filter: every σ off by ×3 or ÷3, D +8 %, ℓ −8 %.
#
#   true   Q σ (x, y, θ) per step = 0.01 m, 0.01 m, 0.005 rad   initial 0.03, 0.00333, 0.015
#   true   R σ (range, bearing)   = 0.05 m, 0.02 rad (1.15°)    initial 0.15, 0.00667
#   true   wheel diameter D       = 0.2 m                       initial 0.216
#   true   axle length ℓ          = 0.5 m                       initial 0.46
# (the table printed at the end has no D row: read motion.wheel_diameter in export_path)
#
# Identifiability: the beacons fix the pose absolutely, so the distance travelled per
# tick identifies D (the scale of v and ω) and the heading change per tick difference
# identifies D/ℓ, hence ℓ. The ticks of the two wheels vary independently (80 ± 40 ticks
# per step each: v ≈ 0.5 ± 0.25 m/s), so there are speed changes and turns of both signs
# (ω: std 0.5 rad/s, 98 % within ±1.15 rad/s, half of the time > 0), which excite both.
# Tick counts are simulated as real numbers (not rounded to integers).
seed_everything: 0
trainer:
  max_epochs: 5              # one epoch = one full-batch L-BFGS step (up to 20 iterations);
                             # converged after 2, a converged epoch costs 1 evaluation
  accelerator: cpu
  devices: 1
  log_every_n_steps: 1       # one full-batch step per epoch: log every step
  enable_checkpointing: true
  default_root_dir: runs/diffdrive_encoders_range_bearing
  num_sanity_val_steps: 0
model:
  loss: innovation_nll
  optimizer:
    name: lbfgs
    lr: 1.0
    max_iter: 20
    history_size: 20
  export_path: runs/diffdrive_encoders_range_bearing/learned_params.yaml
  filter:
    motion:
      class: EncoderDifferentialDrive
      wheel_diameter: 0.216
      axle_length: 0.46
      ticks_per_revolution: 1024
      integration: exact
      learn_wheel_diameter: true
      learn_axle_length: true
    process_noise: {std: [0.03, 0.0033333333333333335, 0.015], learnable: true}
    sensors:
      beacons:
        model: &beacons
          class: RangeBearingSensor
          landmarks: {random: {num: 15, low: [-12.0, -12.0, 0.0], high: [12.0, 12.0, 1.0], seed: 3}}
          max_range: 12.0
          min_range: 0.3
        noise: {std: [0.15, 0.006666666666666667], learnable: true}
data:
  num_val_sequences: 64
  simulation:
    num_sequences: 256
    num_steps: 200
    dt: 0.1
    seed: 0
    controls: {mean: [80.0, 80.0], amplitude: [40.0, 40.0], period: [3.0, 20.0]}
    initial_state: {low: [-3.0, -3.0, -3.14159], high: [3.0, 3.0, 3.14159]}
    initial_std: [0.1, 0.1, 0.05]
    filter:
      motion:
        class: EncoderDifferentialDrive
        wheel_diameter: 0.2
        axle_length: 0.5
        ticks_per_revolution: 1024
        integration: exact
      process_noise: {std: [0.01, 0.01, 0.005]}
      sensors:
        beacons:
          model: *beacons
          noise: {std: [0.05, 0.02]}
