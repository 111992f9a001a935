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
  # photons_per_count: ...  # photo-electrons per count above the dark at this em_gain (e- per
  #                         # ADU / EM gain; measure it): rtcctl dataset's flux in photons
  sim:                     # the simulated twin (rtcd start --simulate): see drivers/bench
    turbulence_mode: lab   # the paper's turbulence, through the tweeter channel dm01disp10
    seeing_arcsec: 0.7
    wind_mps: 18
    magnitude: 0.0
    nd: 2
    lockstep: true
    loop_delay: 1
    pupil_pixels: 120      # optics sampled 120 across the pupil (60 folds large wavefronts back; README)
    q: 2                   # pyramid focal sampling of the shipped calibration and models; 2 folds
                           # the light leaving the frame back in (20% of the flat image), 8 is
                           # converged but needs a new calibration and retrained models (README)
  process: {cpus: [1], rt_priority: 60, threads: 1, mlock: true}
reconstructor:
  model: /opt/MagAOX/calib/rtcd/linear.npz     # from rtcd calibrate on the instrument
  providers: [cpu]
  process: {cpus: [2], rt_priority: 59, threads: 1, mlock: true}
controller:
  m2c: /opt/MagAOX/calib/rtcd/m2c.npy
  tip_tilt: {enabled: true, gain: 0.2, leak: 0.01, woofer_channel: 3,
             matrix_file: /opt/MagAOX/calib/rtcd/tt_matrix.json}
  gain: 0.4
  leak: 0.01
  mode_limit_nm: 2000
  tweeter_channel: 3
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
    flat: /opt/MagAOX/calib/rtcd/bmc_flat.npy   # your flat (um, 50x50): written to dm01disp00
    process: {cpus: [5], rt_priority: 57, mlock: true}
supervision: {restart: on-failure, max_restarts: 3}
# with --simulate: the simulated twin's own calibration (made by `make calibrate-sim`, i.e.
# rtcd calibrate --config configs/magaox.yaml --simulate --out build/sim) and no real-time
# settings, so it runs on any machine
simulation:
  reconstructor:
    model: ../models/shipped/cnn.onnx   # the twin's CNN (its calibrated linear model: ../build/sim/linear.npz)
    process: {cpus: null, rt_priority: 0, mlock: false}
  controller:
    m2c: ../build/sim/m2c.npy
    tip_tilt: {matrix_file: ../build/sim/tt_matrix.json}
    process: {cpus: null, rt_priority: 0, mlock: false}
  camera:
    process: {cpus: null, rt_priority: 0, mlock: false}
  dms:
    woofer: {process: {cpus: null, rt_priority: 0, mlock: false}}
    tweeter: {flat: null, process: {cpus: null, rt_priority: 0, mlock: false}}
