"""The environment rtcd gives the Python processes it starts."""

from rtc.supervisor import child_env


def test_blas_pools_stream_folder_path_and_one_malloc_arena(monkeypatch):
    monkeypatch.delenv("MALLOC_ARENA_MAX", raising=False)
    env = child_env(2, "/dev/shm/somewhere")
    assert env["OPENBLAS_NUM_THREADS"] == env["OMP_NUM_THREADS"] == "2"
    assert env["MILK_SHM_DIR"] == "/dev/shm/somewhere"
    # an arena per thread let a worker's memory grow 100-200 KB a minute (soak.py)
    assert env["MALLOC_ARENA_MAX"] == "1"


def test_a_malloc_arena_count_set_by_the_user_is_kept(monkeypatch):
    monkeypatch.setenv("MALLOC_ARENA_MAX", "4")
    assert child_env(1, None)["MALLOC_ARENA_MAX"] == "4"
