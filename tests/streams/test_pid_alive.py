"""streams.pid_alive (zombies count as dead) and Stream.replaced."""


def test_pid_alive_counts_a_zombie_as_dead():
    import os
    import time

    from streams import pid_alive
    assert pid_alive(os.getpid()) and not pid_alive(0) and not pid_alive(-1)
    pid = os.fork()
    if pid == 0:
        os._exit(0)
    try:
        deadline = time.monotonic() + 5
        while pid_alive(pid) and time.monotonic() < deadline:   # exited, not yet reaped
            time.sleep(0.01)
        assert not pid_alive(pid)
    finally:
        os.waitpid(pid, 0)


def test_a_stream_knows_when_its_file_was_replaced(tmp_path):
    import numpy as np

    from streams import Stream
    s = Stream.create("replaced_probe", (4,), np.float32, directory=tmp_path)
    try:
        assert not s.replaced()
        s.path.unlink()
        assert s.replaced()                          # deleted
        other = Stream.create("replaced_probe", (4,), np.float32, directory=tmp_path)
        assert s.replaced() and not other.replaced()   # another in its place
        other.destroy()
    finally:
        s.close()
