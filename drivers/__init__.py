"""Hardware drivers: the WFS camera and the deformable mirrors behind the interfaces of `drivers.base`."""
