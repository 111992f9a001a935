"""The in-file semaphores and header work from C, as milk's library uses them.

A small C program (compiled here with the system compiler, skipped when there
is none) maps the stream file, waits on semaphore index 0 with sem_timedwait
at the documented offset and prints cnt0 and the first pixel.
"""

import shutil
import subprocess

import numpy as np
import pytest

from streams import Stream, compute_layout

C_SOURCE = r"""
#include <fcntl.h>
#include <semaphore.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <time.h>
#include <unistd.h>

int main(int argc, char **argv) {
    int fd = open(argv[1], O_RDWR);
    long semoff = atol(argv[2]);
    struct stat st; fstat(fd, &st);
    char *p = mmap(NULL, st.st_size, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
    if (strcmp(p, "2.00") != 0) { printf("badversion\n"); return 2; }
    sem_t *sem = (sem_t *)(p + semoff);
    int32_t *readpid = (int32_t *)(p + atol(argv[3]));
    readpid[0] = getpid();
    while (sem_trywait(sem) == 0) {}
    printf("ready\n"); fflush(stdout);
    struct timespec ts; clock_gettime(CLOCK_REALTIME, &ts); ts.tv_sec += 5;
    if (sem_timedwait(sem, &ts) != 0) { printf("timeout\n"); return 3; }
    uint64_t cnt0 = *(uint64_t *)(p + 264);
    float first = *(float *)(p + 384);
    printf("%lu %.1f\n", (unsigned long)cnt0, first);
    /* post back to the Python side on semaphore 1 */
    sem_post((sem_t *)(p + semoff + 32));
    return 0;
}
"""


@pytest.fixture(scope="module")
def c_reader(tmp_path_factory):
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler")
    d = tmp_path_factory.mktemp("c")
    src = d / "reader.c"
    src.write_text(C_SOURCE)
    exe = d / "reader"
    subprocess.run([cc, "-O1", "-o", str(exe), str(src), "-pthread"], check=True)
    return str(exe)


def test_c_program_waits_on_our_semaphore_and_posts_back(shm_dir, c_reader):
    s = Stream.create("cint", (8, 8), np.float32)
    lay = compute_layout((8, 8), np.float32)
    try:
        proc = subprocess.Popen([c_reader, str(s.path), str(lay.semaphores),
                                 str(lay.sem_read_pid)], stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "ready"
        assert s.reader_pids() == [proc.pid]
        s.sems.drain(1)
        s.write(np.full((8, 8), 3.5, np.float32))
        out = proc.stdout.readline().split()
        assert proc.wait(5) == 0
        assert out == ["1", "3.5"]
        # semaphore 1 got one post from our write and one from the C side's sem_post
        assert s.sems.drain(1) == 2
    finally:
        s.destroy()
