contract: tabletop-pick-place
version: 1.0.0
robot: {platform: franka-panda, end_effector: parallel-jaw}
control_hz: 10
duration_s: {min: 2.0, max: 30.0}
timestamps: {max_gap_periods: 2.0, max_sync_skew_ms: 15}
cameras:
  wrist:    {model: RealSense D405, intrinsics: null, extrinsics: null}
  external: {model: RealSense D435, intrinsics: null, extrinsics: null}
observations:
  image_wrist:     {shape: [96, 96, 3], dtype: uint8, camera: wrist}
  image_external:  {shape: [96, 96, 3], dtype: uint8, camera: external}
  joint_positions: {shape: [7], dtype: float32, units: rad, range: [-3.2, 3.2]}
  ee_pose:         {shape: [7], dtype: float32, units: m+quat, frame: base,
                    quaternion: {slice: [3, 7], order: xyzw}}
actions:
  delta_ee: {shape: [6], dtype: float32, units: normalized, frame: ee, range: [-1.0, 1.0],
             kind: continuous, action_type: delta}
  gripper:  {shape: [1], dtype: float32, range: [0.0, 1.0], kind: binary}   # 0 closed, 1 open
metadata:
  required: [task_id, task_variant, operator_id, session_id, success]
  allowed:
    task_variant: [pick_mug, pick_block, pick_bottle]
  language: task_variant        # the field (or a fixed string) that becomes the task text
quality:
  position: ["ee_pose[0:3]"]    # end-effector positions in metres; one entry per arm
  max_pause_s: 3.0
  max_jerk: 50.0                # m/s^3, after the documented smoothing
  max_frame_drop: 0.02
  saturation_fraction: 0.05     # share of a continuous key's samples at a range bound = clipping
  min_operator_success: 0.8
  max_duration_variance: 0.2    # coefficient of variation of an operator's durations
coverage:
  axes: [task_variant, object_id, environment_config]
  min_per_cell: 3
split:
  ratios: {train: 0.8, val: 0.1, test: 0.1}
  stratify_by: [task_variant, operator_id]
  group_by: session_id
  holdout: {}                   # e.g. {object_id: [mug_3]}: those episodes all go to test
  seed: 0
normalize:
  default: mean_std             # mean_std | min_max | quantile | none
  keys: {gripper: none}
export:                         # how keys become the single vectors training code reads
  state: [joint_positions, ee_pose]      # concatenated in this order
  action: [delta_ee, gripper]
  images: {image_wrist: wrist, image_external: external}
rules: {}                       # severity overrides by code, e.g. {T108: error, V105: off}
card:                           # what the dataset card says beyond what democli measures
  license: CC-BY-4.0
  teleoperation: VR controller, resolved-rate IK, 0.3 m/s limit
  known_limitations: [all operators right-handed, daylight only]
