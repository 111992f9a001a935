# A loop that runs on any machine: replayed synthetic frames, simulated DMs.
# The assets (frame cube, a fitted 50-mode linear model, the mode-to-command
# matrix) are made by `python -m rtc.demo build/demo` (`make demo-assets`).
instance: rtcd
loop: aol1
camera:
  driver: replay
  stream: camwfs
  shape: [120, 120]
  dtype: uint16
  rate_hz: 500
  replay: {file: ../build/demo/cube.npy}
  process: {threads: 1}
reconstructor:
  model: ../build/demo/linear.npz
  process: {threads: 1}
controller:
  m2c: ../build/demo/m2c.npy
  gain: 0.4
  leak: 0.01
  tip_tilt: {enabled: true, gain: 0.2, leak: 0.01}
dms:
  woofer: {driver: sim, name: dm00, shape: [11, 11]}
  tweeter: {driver: sim, name: dm01, shape: [50, 50]}
supervision: {restart: never}
