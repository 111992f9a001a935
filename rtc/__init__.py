"""rtcd: the controller daemon, its processes and the command channel; wires streams, drivers and models."""
