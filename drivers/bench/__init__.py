"""Physics core of the simulated MagAO-X bench (pure library, no processes).

Modules: ``optics`` (pupil, pyramid WFS, camera photometry and noise),
``dms`` (woofer and tweeter), ``modes`` (tweeter Fourier basis),
``atmosphere`` (Las Campanas turbulence, full and lab mode), ``science``
(875 nm PSF and Strehl) and ``bench`` (:class:`~drivers.bench.bench.Bench`,
one lockstep frame per ``step``).
"""
