# EKF-SLAM on a planar map: a differential-drive robot (x, y, θ) with a range-bearing
# sensor (e.g. UWB anchors with an antenna array, or a lidar that identifies reflectors)
# seeing 40 planar landmarks up to 8 m. The filter does NOT know the landmarks (the
# simulator does): each is a 2-D state slot, initialised from its first (range, bearing)
# by the sensor's mapping function; data association is by ID (block k is slot k). The
# simulator uses the TRUE values under data.simulation.filter; the model starts from
# deliberately WRONG values under model.filter: every σ off by ×3 or ÷3.
#
#   true   Q σ (x, y, θ) per step = 0.02 m, 0.02 m, 0.01 rad    initial 0.06, 0.00667, 0.03
#   true   R σ (range, bearing)   = 0.05 m, 0.02 rad (1.15°)    initial 0.15, 0.00667
seed_everything: 0
trainer:
  max_epochs: 6              # one epoch = one full-batch L-BFGS step (up to 20 evaluations)
  accelerator: cpu
  devices: 1
  logger: false
  enable_checkpointing: true
  default_root_dir: runs/diffdrive_range_bearing_slam
  num_sanity_val_steps: 0
model:
  loss: innovation_nll
  optimizer:
    name: lbfgs
    lr: 1.0
    max_iter: 20
    history_size: 20
    tolerance_change: 1.0e-9   # the per-step NLL moves by less once converged
  standard_errors_chunk: 32  # the Hessian's double backward through SLAM, 32 sequences at a time (≈ 3 GB)
  export_path: runs/diffdrive_range_bearing_slam/learned_params.yaml
  filter:
    motion: {class: DifferentialDrive, integration: exact}
    process_noise: {std: [0.06, 0.006666666666666667, 0.03], learnable: true}
    sensors:
      beacons:
        model:
          class: RangeBearingSensor
          landmarks: null        # no map: 40 planar landmark slots in the state
          num_landmarks: 40
          max_range: 8.0
          min_range: 0.3
        noise: {std: [0.15, 0.006666666666666667], learnable: true}
    checkpoint_every: null   # plain unroll: faster, and 128 × 200 fits (see the README)
data:
  num_val_sequences: 64
  simulation:
    num_sequences: 128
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
        beacons:
          model:
            class: RangeBearingSensor
            landmarks: {random: {num: 40, low: [-15.0, -15.0], high: [15.0, 15.0], seed: 4}}
            max_range: 8.0
            min_range: 0.3
          noise: {std: [0.05, 0.02]}
