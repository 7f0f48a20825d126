# Ground robot (x, y, θ) with differential drive + a forward camera measuring pixel
# (u, v) and depth of 60 known landmarks. The simulator uses the TRUE values under
# data.simulation.filter; the model starts from deliberately WRONG values under
# model.filter: every σ off by ×3 or ÷3, f_x +10 %, f_y −10 %, c_x +20 px, c_y −20 px.
#
#   true   Q σ (x, y, θ) = 0.02 m, 0.02 m, 0.01 rad      initial 0.06, 0.00667, 0.03
#   true   R σ (u, v, d) = 1.5 px, 1.5 px, 0.05 m        initial 4.5, 0.5, 0.15
#   true   f_x, f_y, c_x, c_y = 525, 520, 320, 240       initial 577.5, 468, 340, 220
seed_everything: 0
trainer:
  max_epochs: 8              # one epoch = one full-batch L-BFGS step (up to 20 evaluations)
  accelerator: cpu
  devices: 1
  log_every_n_steps: 1       # one full-batch step per epoch: log every step
  enable_checkpointing: true
  default_root_dir: runs/diffdrive_camera
  num_sanity_val_steps: 0
model:
  loss: innovation_nll
  optimizer:
    name: lbfgs
    lr: 1.0
    max_iter: 20
    history_size: 20
  export_path: runs/diffdrive_camera/learned_params.yaml
  # The training evaluations run the filter's compiled step (compiled once, ≈ 30 s cold;
  # then ≈ 4× faster per evaluation); validation and the report run eager.
  compile_training: true
  standard_errors_rows_per_pass: 5  # the report's Hessian, 5 rows per pass: 10 s in 1.1 GB (1 row: 19 s in 0.7 GB)
  filter:
    motion: {class: DifferentialDrive, integration: exact}
    process_noise: {std: [0.06, 0.006666666666666667, 0.03], learnable: true}
    sensors:
      camera:
        model: &camera
          class: PinholeDepthCamera
          intrinsics: {fx: 577.5, fy: 468.0, cx: 340.0, cy: 220.0}
          learn_intrinsics: true
          extrinsic: {urdf: diffdrive_camera.urdf, base_link: base_link, sensor_link: camera_optical_link}
          landmarks: {random: {num: 60, low: [-12.0, -12.0, 0.0], high: [12.0, 12.0, 2.5], seed: 1}}
          image_size: [640, 480]
          depth_range: [0.2, 10.0]
        noise: {std: [4.5, 0.5, 0.15], learnable: true}
data:
  num_val_sequences: 64
  simulation:
    num_sequences: 256
    num_steps: 200
    dt: 0.1
    seed: 0
    controls: {mean: [1.0, 0.15], amplitude: [0.3, 0.3], period: [3.0, 20.0]}
    initial_state: {low: [-3.0, -3.0, -3.14159], high: [3.0, 3.0, 3.14159]}
    initial_std: [0.1, 0.1, 0.05]
    filter:
      motion: {class: DifferentialDrive, integration: exact}
      process_noise: {std: [0.02, 0.02, 0.01]}
      sensors:
        camera:
          model:
            <<: *camera
            intrinsics: {fx: 525.0, fy: 520.0, cx: 320.0, cy: 240.0}
          noise: {std: [1.5, 1.5, 0.05]}
