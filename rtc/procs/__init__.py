"""The rtcd processes: camera, reconstructor, controller, DM combiner/driver."""
