"""Test doubles of the vendor SDKs, with the vendor call signatures of hardware.md.

- `make_fake_asdk` -> a module like ALPAO's ``asdk``: ``DM(serial)`` with
  ``Get('NBOfActuator')``, ``Send(values)``, ``Reset()``, ``Stop()``.
- `make_fake_bmc` -> a module like BMC's ``bmc``: ``BmcDm()`` with
  ``open_dm(serial) -> int``, ``num_actuators()``, ``send_data(array)``,
  ``get_actuator_data()``, ``close_dm()``, ``error_string(code)``; ``NO_ERR = 0``.
- `FakePdvChannel` -> replaces `drivers.ocam2k.PdvChannel`: same method names
  and arguments, frames and serial replies scripted by the test.
- `scramble` -> builds the raw frame a real OCAM2K would send for an image.

Every call is recorded in ``calls`` (a list shared by one fake's objects) so
tests can check what the driver did and in which order.
"""

from __future__ import annotations

import math
import types

import numpy as np


# --- ALPAO asdk ----------------------------------------------------------

def make_fake_asdk(n_actuators: int = 97, name: str = "asdk") -> types.ModuleType:
    """A fake ``asdk`` module; ``module.calls`` logs every DM call, ``module.instances`` the DMs."""
    module = types.ModuleType(name)
    module.calls = []
    module.instances = []
    module.n_actuators = n_actuators
    module.send_status = 0

    class DM:
        def __init__(self, serial):
            self.serial = serial
            self.sent = []
            module.instances.append(self)
            module.calls.append(("DM", serial))

        def Get(self, name):
            module.calls.append(("Get", name))
            if name != "NBOfActuator":
                raise KeyError(f"fake asdk has no parameter {name!r}")
            return float(module.n_actuators)  # the SDK returns a double

        def Send(self, values):
            values = np.array(values, dtype=np.float64, copy=True)
            if values.shape != (module.n_actuators,):
                raise ValueError(f"fake asdk: Send needs {module.n_actuators} values, got {values.shape}")
            if np.abs(values).max(initial=0.0) > 1.0:
                raise ValueError("fake asdk: Send values must be in [-1, 1]")
            module.calls.append(("Send",))
            self.sent.append(values)
            return module.send_status       # the C API's COMPL_STAT: 0 success, -1 failure

        def Reset(self):
            module.calls.append(("Reset",))

        def Stop(self):
            module.calls.append(("Stop",))

    module.DM = DM
    return module


# --- BMC bmc -------------------------------------------------------------

def make_fake_bmc(num_actuators: int = 2048, open_code: int = 0, send_code: int = 0) -> types.ModuleType:
    """A fake ``bmc`` module; ``open_code``/``send_code`` script the return codes."""
    module = types.ModuleType("bmc")
    module.NO_ERR = 0
    module.calls = []
    module.instances = []
    module.open_code = open_code
    module.send_code = send_code
    messages = {0: "No error", 7: "Device not found (fake)", 9: "USB transfer failed (fake)"}

    class BmcDm:
        def __init__(self):
            self.sent = []
            self.serial = None
            module.instances.append(self)

        def open_dm(self, serial):
            module.calls.append(("open_dm", serial))
            self.serial = serial
            return module.open_code

        def num_actuators(self):
            return num_actuators

        def send_data(self, data):
            if not (isinstance(data, np.ndarray) and data.dtype == np.float64 and data.shape == (num_actuators,)):
                raise TypeError(f"fake bmc: send_data needs a float64 array of {num_actuators}")
            if data.min() < 0.0 or data.max() > 1.0:
                raise ValueError("fake bmc: send_data values must be in [0, 1]")
            module.calls.append(("send_data",))
            self.sent.append(data.copy())
            return module.send_code

        def get_actuator_data(self):
            return self.sent[-1].copy() if self.sent else np.zeros(num_actuators)

        def close_dm(self):
            module.calls.append(("close_dm",))
            return module.NO_ERR

        def error_string(self, code):
            return messages.get(code, f"unknown error {code}")

    module.BmcDm = BmcDm
    return module


# --- EDT PDV / OCAM2K ----------------------------------------------------

RAW_ROW_PIXELS = 528


def make_table(shape, raw_height, seed=1):
    """A random descrambling table: distinct raw indices, avoiding the frame-number pixels 4 and 5."""
    rng = np.random.default_rng(seed)
    n_raw = RAW_ROW_PIXELS * raw_height
    candidates = np.arange(6, n_raw)
    return rng.choice(candidates, size=shape[0] * shape[1], replace=False)


def scramble(image, table, raw_height, frame_number):
    """The raw uint16 frame whose descrambling by ``table`` gives ``image``."""
    raw = np.zeros(RAW_ROW_PIXELS * raw_height, dtype="<u2")
    raw[table] = np.asarray(image, dtype=np.uint16).ravel()
    raw[4:6] = np.array([frame_number], dtype="<i4").view("<u2")
    return raw


class FakePdvChannel:
    """Stands in for `drivers.ocam2k.PdvChannel` (methods = libpdv functions).

    Parameters
    ----------
    image_size : int
        What ``pdv_get_imagesize`` reports, in bytes.
    responder : callable, optional
        ``responder(command) -> str`` gives the camera's serial reply.
    """

    def __init__(self, image_size, responder=None, period_s=None):
        self.image_size = image_size
        self.responder = responder or (lambda command: "")
        # a camera sending a frame every period_s on a simulated clock (no sleeping): a
        # wait shorter than the time to the next queued frame times out. None: the queued
        # frames are there at once
        self.period_s = period_s
        self.clock = 0.0
        self._arrived = 0.0       # when the last frame arrived
        self.timeout_ms = None
        self.calls = []
        self.commands = []
        self.frames = []          # queued (raw uint16 array, (sec, nsec))
        self._last = None
        self._timeouts = 0
        self._serial_pending = ""
        self.chunk = 5            # serial bytes delivered per read, to exercise the read loop
        self.opened = False

    def queue_frame(self, raw, sec, nsec):
        self.frames.append((np.asarray(raw, dtype="<u2"), (sec, nsec)))

    def pdv_open_channel(self, edt_devname, unit, channel):
        self.calls.append(("pdv_open_channel", edt_devname, unit, channel))
        self.opened = True

    def pdv_get_imagesize(self):
        return self.image_size

    def pdv_multibuf(self, numbufs):
        self.calls.append(("pdv_multibuf", numbufs))
        return 0

    def pdv_set_timeout(self, value):
        self.calls.append(("pdv_set_timeout", value))
        self.timeout_ms = value
        return 0

    def pdv_start_images(self, count):
        self.calls.append(("pdv_start_images", count))

    def pdv_start_image(self):
        pass

    def pdv_wait_last_image_timed(self):
        if self.frames and self.period_s is not None:
            arrival = self._arrived + self.period_s
            limit = math.inf if self.timeout_ms is None else self.timeout_ms / 1000
            if arrival - self.clock > limit:      # the next frame comes after the timeout
                self.clock += limit
                self._timeouts += 1
                if self._last is None:
                    self._last = (np.zeros(self.image_size, dtype=np.uint8), (0, 0))
                return self._last
            self.clock = self._arrived = max(self.clock, arrival)
        if self.frames:
            raw, timep = self.frames.pop(0)
            self._last = (raw.view(np.uint8), timep)
        else:
            # As libpdv does on timeout: bump the timeout count, return the old buffer.
            self._timeouts += 1
            if self._last is None:
                self._last = (np.zeros(self.image_size, dtype=np.uint8), (0, 0))
        return self._last

    def pdv_timeouts(self):
        return self._timeouts

    def pdv_timeout_restart(self, restart):
        self.calls.append(("pdv_timeout_restart", restart))
        return 0

    def pdv_serial_command(self, cmd):
        self.commands.append(cmd)
        self._serial_pending += self.responder(cmd)
        return 0

    def pdv_serial_wait(self, msecs, count):
        return len(self._serial_pending)

    def pdv_serial_read(self, size):
        n = min(size, self.chunk, len(self._serial_pending))
        out, self._serial_pending = self._serial_pending[:n], self._serial_pending[n:]
        return out

    def pdv_close(self):
        self.calls.append(("pdv_close",))
        self.opened = False
        return 0
