# colonypick station file: one section per service, plus the shared `bus`.
#
# Copy it next to where you keep your station's files, edit it, then use it with
#   colonypick up --config station.yaml        (or export COLONYPICK_CONFIG=station.yaml)
# Every command that joins the station takes the same --config (or COLONYPICK_CONFIG).
#
# Units are SI everywhere: metres, radians, seconds; volumes in microlitres [uL].
# Positions are in the arm's `base` frame: x forward from the base, y to the left, z up, the
# origin on the bench under the base's turning axis (docs/architecture.md, "Frames").
# A relative path in this file is relative to this file's folder. Environment variables
# override the file (COLONYPICK_<SECTION>__<FIELD>, e.g. COLONYPICK_ARM__PORT=/dev/ttyUSB0),
# command-line flags override both. Every field and its default: `colonypick schemas`, or the
# config models in services/*/config.py. Fields left out keep their defaults.
#
# `colonypick teach --config station.yaml` jogs the arm to record the plate centre, the agar
# height and a destination's A1 and H12, and writes them into this file.

bus:
  station: local            # the station's name in every key (one arm and its camera)
  # Where the Zenoh router is. `colonypick up` runs one on this machine (tcp/127.0.0.1:7447);
  # a service on another machine (a GPU box running vision) connects to that machine's address.
  connect: [tcp/127.0.0.1:7447]
  # On a shared lab network, run with mTLS and access control: `colonypick secure init --dir lab`
  # and give each service its own identity (docs/deployment.md), e.g.
  # zenoh_config: lab/orchestrator.json5

camera:
  backend: device           # device (a USB camera through OpenCV), replay (a folder), sim
  device: 0                 # /dev/video0; or a path or URL
  width: 1280
  height: 960
  # written by `colonypick camera calibrate` from checkerboard photos; without it the camera is
  # taken as an ideal pinhole of a typical webcam, and picks are off by millimetres
  intrinsics_file: calibration/camera_intrinsics.yaml

vision:
  threads: 2                # CPU threads of the network (a Jetson Nano: 4)
  # weights: models/my_plates.pt   # a checkpoint of `colonypick vision train`; default: shipped

ik:
  # the model folder of `colonypick ik train --urdf my_arm.urdf` for an arm of your own;
  # default: the shipped reference arm (robots/README.md)
  # model: models/my_arm

arm:
  backend: serial           # serial (the Uno on `port`) or sim (the firmware in simavr)
  port: /dev/ttyACM0        # the Uno; /dev/ttyUSB0 for a CH340 clone
  # the joint map of `colonypick arm calibrate`: each servo's zero and gain, from measurement
  calibration: calibration/joint_map.yaml
  speed_scale: 0.5          # a fraction of the rated servo speed: slower is kinder to a new arm
  silence_timeout_ms: 1000  # the firmware stops the arm when the host is silent this long

orchestrator:
  runs_dir: runs            # run records, photos and the journal (journal-<station>.sqlite)
  # The source plate: where its centre is and how high its agar is. Measure them with
  # `colonypick teach`, or with a ruler from the base's axis.
  plate_center_m: [0.18, 0.0]
  agar_z_m: 0.010           # the agar surface [m]: plate floor + agar depth (4-5 mm in 90 mm dishes)
  hover_height_m: 0.16      # camera height above the agar for the photo
  approach_height_m: 0.02   # the needle comes down from this far above a colony
  sample_depth_m: 0.0005    # and goes this far into the agar
  aspirate_ul: 2.0
  dispense_ul: 2.0
  # Where the samples go. A 96-well plate (`plate96`: 8 x 12 wells at 9 mm, filled A1, A2, ...
  # A12, B1, ... H12) is given by its well A1 (origin_m) and the turn of its rows (yaw_rad); a
  # dish of spots (`dish`) by its first spot, rows x cols and the spacing. `teach` measures A1
  # and H12 and writes origin_m and yaw_rad. Used wells are remembered in the journal across
  # runs: `colonypick destinations retire plate-1` when you put a fresh plate down.
  destinations:
    plate-1:
      kind: plate96
      origin_m: [0.0629, 0.2079]
      yaw_rad: 1.0472
      z_m: 0.012            # height the tip dispenses at
    dish-1:
      kind: dish
      origin_m: [0.1035, 0.1784]
      rows: 4
      cols: 6
      pitch_m: 0.009
      z_m: 0.012
  default_destination: plate-1
