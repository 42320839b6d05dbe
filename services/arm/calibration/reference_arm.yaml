robot: colonypick_reference_arm
joints:
  base_yaw:
    channel: 0
    type: revolute
    offset_deg: 90.0
    sign: 1
    scale: 57.29577951308232
    lower: -1.5708
    upper: 1.5708
    servo_min_deg: 0.0
    servo_max_deg: 180.0
    home: 0.0
  shoulder_pitch:
    channel: 1
    type: revolute
    offset_deg: 90.0
    sign: 1
    scale: 57.29577951308232
    lower: -1.5708
    upper: 1.5708
    servo_min_deg: 0.0
    servo_max_deg: 180.0
    home: 0.0
  elbow_pitch:
    channel: 2
    type: revolute
    offset_deg: 90.0
    sign: 1
    scale: 57.29577951308232
    lower: -1.5708
    upper: 1.309
    servo_min_deg: 0.0
    servo_max_deg: 180.0
    home: 0.0
  wrist_pitch:
    channel: 3
    type: revolute
    offset_deg: 90.0
    sign: 1
    scale: 57.29577951308232
    lower: -1.5708
    upper: 1.5708
    servo_min_deg: 0.0
    servo_max_deg: 180.0
    home: 0.0
  syringe_plunger:
    channel: 4
    type: prismatic
    offset_deg: 0.0
    sign: 1
    scale: 3600.0
    lower: 0.0
    upper: 0.02
    servo_min_deg: 0.0
    servo_max_deg: 180.0
    home: 0.0
tolerance: 0.0001
