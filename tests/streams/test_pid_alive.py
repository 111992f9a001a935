"""streams.pid_alive: live processes, and zombies counted as dead."""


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
