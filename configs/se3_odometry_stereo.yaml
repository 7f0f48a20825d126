# Camera pose T ∈ SE(3) (world ← left camera optical frame: z forward, x right, y down)
# driven by odometry twists ξ = log(ₜT_{t+1}) and a rectified stereo pair measuring
# (u_L, v_L, disparity) of 20 known landmarks (random, seeded) in a 12 m × 8 m corridor
# ahead. The simulator uses the TRUE values under data.simulation.filter; the model starts
# from deliberately WRONG values under model.filter: every σ off by ×3 or ÷3,
# f_x +10 %, f_y −10 %, c_x +20 px, c_y −20 px, baseline +10 %.
#
#   true   Q: full 6 × 6 over the twist (v_x, v_y, v_z, ω_x, ω_y, ω_z) per step,
#          σ = 0.02, 0.015, 0.04 m, 0.002, 0.003, 0.001 rad, with correlations
#          ρ(v_x, ω_y) = 0.5 (sideslip with yaw), ρ(v_z, ω_x) = −0.3, ρ(v_y, ω_z) = 0.2
#          initial: diagonal, σ = 0.06, 0.005, 0.12, 0.000667, 0.009, 0.000333 (ρ = 0)
#   true   R σ (u, v, d)       = 1.0, 1.0, 0.5 px             initial 3.0, 0.333, 1.5
#   true   f_x, f_y, c_x, c_y  = 610, 600, 320, 240           initial 671, 540, 340, 220
#   true   baseline b          = 0.12 m                       initial 0.132
#
# Controls per step (dt = 0.1 s): forward 0.1 m ± 0.03, lateral / vertical ± 2 cm,
# rotation rates ± 3 mrad (smooth sinusoids); the true initial pose is the identity
# (looking down the corridor, +z) retracted by a uniform tangent offset (±1 m, ±0.5 m,
# ±1 m, ±0.02, ±0.02, ±0.05 rad). Depth range 0.5–30 m, 640 × 480 images: 10–15 (mean
# ≈ 12) landmarks in view, disparities ≈ 2–6.5 px (5–95 %).
#
# 384 sequences × 25 steps (short sequences: the filter's cost grows with its time loop
# far more than with the batch). Full-batch L-BFGS with up to 50 iterations per epoch:
# the σ started ÷3 are the slowest; converged after 3 epochs, ≈ 2 min on 2 CPU cores.
seed_everything: 0
trainer:
  max_epochs: 4              # one epoch = one full-batch L-BFGS step (up to 50 iterations)
  accelerator: cpu
  devices: 1
  log_every_n_steps: 1       # one full-batch step per epoch: log every step
  enable_checkpointing: true
  default_root_dir: runs/se3_odometry_stereo
  num_sanity_val_steps: 0
model:
  loss: innovation_nll
  optimizer:
    name: lbfgs
    lr: 1.0
    max_iter: 50
    history_size: 50
  export_path: runs/se3_odometry_stereo/learned_params.yaml
  filter:
    motion: {class: SE3Odometry}
    process_noise:
      type: full
      matrix:
        - [0.0036, 0.0, 0.0, 0.0, 0.0, 0.0]
        - [0.0, 2.5e-05, 0.0, 0.0, 0.0, 0.0]
        - [0.0, 0.0, 0.0144, 0.0, 0.0, 0.0]
        - [0.0, 0.0, 0.0, 4.444444444444444e-07, 0.0, 0.0]
        - [0.0, 0.0, 0.0, 0.0, 8.1e-05, 0.0]
        - [0.0, 0.0, 0.0, 0.0, 0.0, 1.1111111111111111e-07]
      learnable: true
    sensors:
      stereo:
        model: &stereo
          class: StereoCamera
          intrinsics: {fx: 671.0, fy: 540.0, cx: 340.0, cy: 220.0}
          baseline: 0.132
          learn_baseline: true
          learn_intrinsics: true
          landmarks: {random: {num: 20, low: [-6.0, -4.0, -2.0], high: [6.0, 4.0, 50.0], seed: 3}}
          image_size: [640, 480]
          depth_range: [0.5, 30.0]
        noise: {std: [3.0, 0.3333333333333333, 1.5], learnable: true}
data:
  num_val_sequences: 32
  simulation:
    num_sequences: 384
    num_steps: 25
    dt: 0.1
    seed: 0
    controls:
      mean: [0.0, 0.0, 0.1, 0.0, 0.0, 0.0]
      amplitude: [0.02, 0.02, 0.03, 0.003, 0.003, 0.003]
      period: [3.0, 20.0]
    initial_state:
      mean: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]
      spread: [1.0, 0.5, 1.0, 0.02, 0.02, 0.05]
    initial_std: [0.05, 0.05, 0.05, 0.01, 0.01, 0.01]
    filter:
      motion: {class: SE3Odometry}
      process_noise:
        matrix:
          - [0.0004, 0.0, 0.0, 0.0, 3.0e-05, 0.0]
          - [0.0, 0.000225, 0.0, 0.0, 0.0, 3.0e-06]
          - [0.0, 0.0, 0.0016, -2.4e-05, 0.0, 0.0]
          - [0.0, 0.0, -2.4e-05, 4.0e-06, 0.0, 0.0]
          - [3.0e-05, 0.0, 0.0, 0.0, 9.0e-06, 0.0]
          - [0.0, 3.0e-06, 0.0, 0.0, 0.0, 1.0e-06]
      sensors:
        stereo:
          model:
            <<: *stereo
            intrinsics: {fx: 610.0, fy: 600.0, cx: 320.0, cy: 240.0}
            baseline: 0.12
          noise: {std: [1.0, 1.0, 0.5]}
