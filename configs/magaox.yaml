# MagAO-X: OCAM2K (2x2 binning, 120x120, 56 px pupils 60 px apart) through an
# EDT PDV frame grabber, ALPAO DM97 woofer, BMC 2K tweeter.
# `rtcd start --config configs/magaox.yaml --simulate` runs the same
# instrument (same geometry, same stream names) on simulated parts.
instance: rtcd
loop: aol1
stream_mode: 0660   # octal: rw for owner and group
camera:
  driver: ocam2k
  stream: camwfs
  shape: [120, 120]
  dtype: uint16
  rate_hz: 2000
  ocam2k:
    unit: 0
    channel: 0
    binning: 2
    descrambling_file: /opt/MagAOX/calib/ocam2k/ocam2k_descrambling_2x2.txt
    fps: 2000
    em_gain: 1
  process: {cpus: [1], rt_priority: 60, threads: 1, mlock: true}
reconstructor:
  model: ../models/shipped/magaox_linear.npz
  providers: [cpu]
  process: {cpus: [2], rt_priority: 59, threads: 1, mlock: true}
controller:
  m2c: ../models/shipped/magaox_m2c.npy
  gain: 0.4
  leak: 0.01
  mode_limit_nm: 2000
  tweeter_channel: 3
  tip_tilt: {enabled: true, gain: 0.2, leak: 0.01, woofer_channel: 3}
  process: {cpus: [3], rt_priority: 58, threads: 1, mlock: true}
dms:
  channels: 12
  woofer:
    driver: alpao
    name: dm00
    shape: [11, 11]
    alpao: {serial: BAX150,   # your DM serial and its calibration
            max_stroke_um: 30.0, volume_factor: 1.0}
    process: {cpus: [4], rt_priority: 57, mlock: true}
  tweeter:
    driver: bmc
    name: dm01
    shape: [50, 50]
    bmc: {serial: 25CW012#060, act_gain_um: 1.0, volume_factor: 1.0}
    process: {cpus: [5], rt_priority: 57, mlock: true}
supervision: {restart: on-failure, max_restarts: 3}
