"""Wavefront reconstruction models for rtcd.

This package knows nothing of processes, streams or hardware. It holds:

- :mod:`models.preprocess`: the one preprocessing function (dark, zero pad,
  four pupil crops, flux normalisation) used by training, calibration and the
  running loop, plus the tip-tilt pupil fluxes.
- :mod:`models.linear`: the regularised least-squares reconstructor
  (numpy only).
- :mod:`models.onnx_backend`: the ONNX Runtime backend for exported CNNs and
  :func:`models.onnx_backend.load_reconstructor`, the one entry point the
  running loop uses to load either kind of reconstructor (numpy and
  onnxruntime only).
- :mod:`models.metadata`: mode-basis descriptions and provenance helpers.
- :mod:`models.dataset`: chunked training data, the 60/15/25 split, photon
  noise (numpy only).
- :mod:`models.fit_linear` (``python -m models.fit_linear``): linear
  calibration from a dataset; :mod:`models.latency`
  (``python -m models.latency``): batch-1 timing of any reconstructor file.
- :mod:`models.cnn`, :mod:`models.export`, :mod:`models.train`
  (``python -m models.train``): the U-net, its ONNX export and its
  training, single process or under ``torchrun`` (need the optional
  ``torch`` extra).

Modal coefficients are always in nm of wavefront; fluxes in photons.
"""
