# The narrow drop-in MagAO-X uses for its deep-learning reconstructor: rtcd runs
# the reconstructor process alone. It reads CACAO's preprocessed WFS image
# aol1_imWFS2 (already dark-subtracted, flux-normalised and reference-subtracted;
# the four 64 px pupil crops at offsets 0 and 60 along each axis, so the image is
# at least 124 px across) and writes aol1_modevalWFS, which CACAO's modal filter
# (mfilt) integrates. No camera, controller or DM process: CACAO and the MagAO-X
# apps keep those jobs. An existing aol1_modevalWFS is written in place.
#
# The model must have been trained on aol1_imWFS2 images: its preprocessing
# metadata then has crop centres 31.5 and 91.5 along each axis and
# flux_normalise false.
instance: rtcd-cacao
loop: aol1
camera:
  driver: stream          # attach to a stream another program writes
  stream: aol1_imWFS2
  shape: [124, 124]       # the size of your aol1_imWFS2
  dtype: float32
reconstructor:
  model: /opt/MagAOX/calib/rtcd/cnn_imwfs2.onnx
  output: aol1_modevalWFS
  providers: [cpu]
  process: {cpus: [2], rt_priority: 59, threads: 1, mlock: true}
controller:
  enabled: false          # CACAO's mfilt is the controller
  m2c: null
dms:
  woofer: {driver: external, name: dm00}
  tweeter: {driver: external, name: dm01}
