# vifuse rig written by `vifuse simulate` (paths relative to this file).
# The first agent observes the second. Landmarks are the static red tags (truth).
vifuse_rig: 1
gravity: 9.81
clock: common
agents:
  alpha:
    source: flight.mcap
    imu: {topic: /alpha/imu/data, kalibr: alpha-imu.yaml}
    camera: {topic: /alpha/camera/image_raw/compressed, camchain: alpha-camchain.yaml, camera_info_topic: /alpha/camera/camera_info}
    tags:
    - [0.0, 0.1, 0.0]
    - [0.0, -0.1, 0.0]
    tag_diameter: 0.04
    mocap:
      topic: /mocap/alpha/pose
      T_B_M:
      - [0.991062410246022, 0.1333915103124268, -0.0014156178563872073, 0.0048]
      - [-0.13339347731155993, 0.9908686658237936, -0.01963332114813236, -0.0198]
      - [-0.00121622698372354, 0.019646680766610077, 0.9998062455930044, 0.0332]
      - [0.0, 0.0, 0.0, 1.0]
  bravo:
    source: flight.mcap
    imu: {topic: /bravo/imu/data, kalibr: bravo-imu.yaml}
    camera: {topic: /bravo/camera/image_raw/compressed, camchain: bravo-camchain.yaml, camera_info_topic: /bravo/camera/camera_info}
    tags:
    - [0.0, 0.1, 0.0]
    - [0.0, -0.1, 0.0]
    tag_diameter: 0.04
    mocap:
      topic: /mocap/bravo/pose
      T_B_M:
      - [0.9975266808272306, -0.06912181828919475, 0.012755205768784802, -0.0026]
      - [0.06805110393977973, 0.9951590342464677, 0.07090517477741139, -0.0135]
      - [-0.017594552861206644, -0.06986179781564102, 0.9974015043680157, 0.055]
      - [0.0, 0.0, 0.0, 1.0]
bearings: null
landmarks:
- [-2.548, -2.409, 0.0]
- [2.671, 2.235, 0.0]
- [-2.672, -3.0, 1.484]
- [2.438, 3.0, 1.453]
- [-0.569, -2.271, 0.0]
- [1.079, 1.871, 0.0]
