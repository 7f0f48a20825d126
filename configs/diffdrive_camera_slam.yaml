# EKF-SLAM: the default scenario's robot and camera, but the filter does NOT know the 60
# landmarks (the simulator does). Each landmark is a state slot, initialised from its first
# (u, v, depth) by the camera's mapping function; data association is by ID (block k of
# the camera is slot k). The simulator uses the TRUE values under data.simulation.filter;
# the model starts from the same deliberately WRONG values as diffdrive_camera.yaml:
# every σ off by ×3 or ÷3, f_x +10 %, f_y −10 %, c_x +20 px, c_y −20 px.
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
  default_root_dir: runs/diffdrive_camera_slam
  num_sanity_val_steps: 0
model:
  loss: innovation_nll
  optimizer:
    name: lbfgs
    lr: 1.0
    max_iter: 20
    history_size: 20
    tolerance_change: 1.0e-9   # the per-step NLL moves by less once converged
  standard_errors_chunk: 16  # the Hessian's double backward through SLAM, 16 sequences at a time
  export_path: runs/diffdrive_camera_slam/learned_params.yaml
  filter:
    motion: {class: DifferentialDrive, integration: exact}
    process_noise: {std: [0.06, 0.006666666666666667, 0.03], learnable: true}
    sensors:
      camera:
        model:
          class: PinholeDepthCamera
          landmarks: null        # no map: 60 landmark slots in the state
          num_landmarks: 60
          intrinsics: {fx: 577.5, fy: 468.0, cx: 340.0, cy: 220.0}
          learn_intrinsics: true
          extrinsic: {urdf: diffdrive_camera.urdf, base_link: base_link, sensor_link: camera_optical_link}
          image_size: [640, 480]
          depth_range: [0.2, 10.0]
        noise: {std: [4.5, 0.5, 0.15], learnable: true}
    checkpoint_every: null   # a 64 × 200 training step holds 4.1 GB; see benchmarks/RESULTS_slam.md
data:
  num_val_sequences: 64
  simulation:
    num_sequences: 64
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
            class: PinholeDepthCamera
            intrinsics: {fx: 525.0, fy: 520.0, cx: 320.0, cy: 240.0}
            extrinsic: {urdf: diffdrive_camera.urdf, base_link: base_link, sensor_link: camera_optical_link}
            landmarks: {random: {num: 60, low: [-12.0, -12.0, 0.0], high: [12.0, 12.0, 2.5], seed: 1}}
            image_size: [640, 480]
            depth_range: [0.2, 10.0]
          noise: {std: [1.5, 1.5, 0.05]}
