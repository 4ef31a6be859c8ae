# Kalibr camchain (T_cam_imu = T_C_B; t_imu = t_cam + timeshift_cam_imu); written by vifuse simulate
cam0:
  T_cam_imu:
  - [0.0, -1.0, 0.0, 0.0]
  - [0.0, 0.0, -1.0, 0.01]
  - [1.0, 0.0, 0.0, -0.05]
  - [0.0, 0.0, 0.0, 1.0]
  cam_overlaps: []
  camera_model: pinhole
  distortion_coeffs: [-0.027964, 0.01913, -0.000441, -0.000264]
  distortion_model: radtan
  intrinsics: [450.0, 450.0, 322.338, 240.343]
  resolution: [640, 480]
  rostopic: /alpha/camera/image_raw/compressed
  timeshift_cam_imu: 0.0
