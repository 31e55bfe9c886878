"""The C controller's batched receive and send (``bus.c``) and its per-frame send
accounting (``ctrl.c``), on a unix datagram socketpair: the host kernel has no CAN, and
``recvmmsg``, ``sendmmsg`` and ``SO_TIMESTAMPNS`` behave the same on both.

A small C driver includes ``bus.c`` and ``ctrl.c`` (their static functions are what is
tested), hands the socket's one end to a ``kh_bus`` and plays the bus from the other:

- receive: nothing, 3 frames, then 37 (more than two batches of 16) come out in order,
  each with its kernel timestamp, and a drain ends when they are handed out; a short
  datagram is skipped, an extended frame handed out as not ours;
- send: a cycle's frames go in one flush, in order, each counted; a batch that would
  overflow is flushed first; a partial send counts the frames that did not go as send
  errors, one by one, and the peer has exactly the ones counted as sent.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from hil.rig.embedded import CFLAGS, compiler, source_dir
from tests.support import embedded as emb

BUS_WRAP = r"""
#include "bus.c"
void drv_bus_init(kh_bus *b, int fd);
void drv_bus_init(kh_bus *b, int fd)
{
    memset(b, 0, sizeof *b);
    b->fd = fd;
    batches_init(b);
    b->offset_read = kh_monotonic();
    b->epoch_offset = realtime() - b->offset_read;
}
"""

CTRL_WRAP = r"""
#include "ctrl.c"
void drv_send(kh_ctrl *c, const kh_io *io, uint32_t id, const uint8_t data[8]);
void drv_flush(kh_ctrl *c, const kh_io *io);
void drv_send(kh_ctrl *c, const kh_io *io, uint32_t id, const uint8_t data[8])
{
    send(c, io, id, data);
}
void drv_flush(kh_ctrl *c, const kh_io *io) { tx_flush(c, io); }
"""

DRIVER = r"""
#include <fcntl.h>
#include <math.h>
#include <stdio.h>
#include <string.h>
#include <unistd.h>

#include "bus.h"

void drv_bus_init(kh_bus *b, int fd);
void drv_send(kh_ctrl *c, const kh_io *io, uint32_t id, const uint8_t data[8]);
void drv_flush(kh_ctrl *c, const kh_io *io);

static kh_bus b;
static kh_ctrl c;
static kh_io io;
static int peer;
static const uint8_t DATA[8] = {1, 2, 3, 4, 5, 6, 7, 8};

static int put(uint32_t id, uint8_t tag)
{
    struct can_frame cf;
    memset(&cf, 0, sizeof cf);
    cf.can_id = id;
    cf.can_dlc = 8;
    cf.data[0] = tag;
    return write(peer, &cf, sizeof cf) == (ssize_t)sizeof cf;
}

static void recv_checks(void)
{
    kh_frame f;
    int round, got;
    printf("empty %d\n", io.recv(io.ctx, &f));
    for (round = 0; round < 2; round++) {
        int want = round == 0 ? 3 : 37, k, order = 1, stamped = 1;
        for (k = 0; k < want; k++) {
            put(0x100u + (unsigned)k, (uint8_t)k);
        }
        got = 0;
        while (io.recv(io.ctx, &f) == 1) {
            order &= f.id == 0x100u + (unsigned)got && f.data[0] == (uint8_t)got && f.len == 8;
            stamped &= f.ts > 0.0 && fabs(f.ts - kh_monotonic()) < 1.0;
            got++;
        }
        printf("drain %d got %d order %d stamped %d then %d\n", want, got, order, stamped,
               io.recv(io.ctx, &f));
    }
    (void)!write(peer, "xx", 2);
    put(0x7FF, 0);
    got = io.recv(io.ctx, &f);
    printf("short skipped %d id %X then %d\n", got, (unsigned)f.id, io.recv(io.ctx, &f));
    put(0x123u | CAN_EFF_FLAG, 0);
    got = io.recv(io.ctx, &f);
    printf("extended %d id %X\n", got, (unsigned)f.id);
}

static void send_checks(void)
{
    struct can_frame cf;
    int i, order = 1, n;
    int64_t f0, e0;
    for (i = 0; i < 4; i++) {
        drv_send(&c, &io, 0x200u + (unsigned)i, DATA);
    }
    printf("queued %d counted %lld\n", (int)c.n_queued, (long long)c.tx_frames);
    drv_flush(&c, &io);
    for (i = 0; i < 4; i++) {
        order &= read(peer, &cf, sizeof cf) == (ssize_t)sizeof cf &&
                 cf.can_id == 0x200u + (unsigned)i && cf.can_dlc == 8 && cf.data[7] == 8;
    }
    printf("flush sent %lld errors %lld order %d more %d\n", (long long)c.tx_frames,
           (long long)c.tx_errors, order, read(peer, &cf, sizeof cf) > 0);
    for (i = 0; i < KH_TX_BATCH + 1; i++) {
        drv_send(&c, &io, 0x300u + (unsigned)i, DATA);
    }
    printf("overflow sent %lld queued %d\n", (long long)(c.tx_frames - 4), (int)c.n_queued);
    drv_flush(&c, &io);
    for (i = 0, order = 1; i < KH_TX_BATCH + 1; i++) {
        order &= read(peer, &cf, sizeof cf) == (ssize_t)sizeof cf &&
                 cf.can_id == 0x300u + (unsigned)i;
    }
    printf("overflow order %d\n", order);
    /* fill the socket's send room, free two frames' worth, send four */
    memset(&cf, 0, sizeof cf);
    while (write(b.fd, &cf, sizeof cf) == (ssize_t)sizeof cf) {
    }
    for (i = 0; i < 2; i++) {
        (void)!read(peer, &cf, sizeof cf);
    }
    f0 = c.tx_frames;
    e0 = c.tx_errors;
    for (i = 0; i < 4; i++) {
        drv_send(&c, &io, 0x400u + (unsigned)i, DATA);
    }
    drv_flush(&c, &io);
    n = 0;
    order = 1;
    while (read(peer, &cf, sizeof cf) == (ssize_t)sizeof cf) {
        if (cf.can_id >= 0x400u) {
            order &= cf.can_id == 0x400u + (unsigned)n;
            n++;
        }
    }
    printf("partial sent %lld errors %lld peer %d order %d\n", (long long)(c.tx_frames - f0),
           (long long)(c.tx_errors - e0), n, order);
}

int main(int argc, char **argv)
{
    int sv[2], one = 1;
    if (argc != 2 || socketpair(AF_UNIX, SOCK_DGRAM, 0, sv) != 0) {
        return 2;
    }
    fcntl(sv[0], F_SETFL, fcntl(sv[0], F_GETFL) | O_NONBLOCK);
    fcntl(sv[1], F_SETFL, fcntl(sv[1], F_GETFL) | O_NONBLOCK);
    setsockopt(sv[0], SOL_SOCKET, SO_TIMESTAMPNS, &one, sizeof one);
    drv_bus_init(&b, sv[0]);
    io = kh_bus_io(&b);
    peer = sv[1];
    if (strcmp(argv[1], "recv") == 0) {
        recv_checks();
    } else {
        send_checks();
    }
    return 0;
}
"""

#: The program's units the driver links besides bus.c and ctrl.c (and the generated code).
UNITS = ("frames.c", "modes.c", "params.c", "law.c", "e2e.c", "e2e_sm.c")


@pytest.fixture(scope="module")
def driver(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("bus")
    gen, src = emb.built().folder, source_dir()
    for name, text in (("drv.c", DRIVER), ("busw.c", BUS_WRAP), ("ctrlw.c", CTRL_WRAP)):
        (tmp / name).write_text(text)
    exe = tmp / "drv"
    cmd = [compiler(), *CFLAGS, "-I", str(gen), "-I", str(src), "-o", str(exe)]
    cmd += [str(tmp / n) for n in ("drv.c", "busw.c", "ctrlw.c")]
    cmd += [*(str(src / u) for u in UNITS), str(gen / "kiln_hil.c"), "-lm"]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
    return exe


def run(driver: Path, what: str) -> tuple[list[str], str]:
    res = subprocess.run([str(driver), what], capture_output=True, text=True, timeout=30)
    assert res.returncode == 0, res.stderr
    return res.stdout.splitlines(), res.stderr


def test_the_frames_waiting_come_in_order_with_their_timestamps(driver: Path) -> None:
    out, _ = run(driver, "recv")
    assert out == [
        "empty 0",
        "drain 3 got 3 order 1 stamped 1 then 0",
        "drain 37 got 37 order 1 stamped 1 then 0",
        "short skipped 1 id 7FF then 0",
        "extended 1 id FFFFFFFF",
    ]


def test_a_cycles_frames_go_in_one_flush_in_order_and_a_partial_send_counts_the_rest(
    driver: Path,
) -> None:
    out, err = run(driver, "send")
    assert out[:4] == [
        "queued 4 counted 0",
        "flush sent 4 errors 0 order 1 more 0",
        "overflow sent 8 queued 1",
        "overflow order 1",
    ]
    words = out[4].split()
    assert words[0] == "partial" and words[-2:] == ["order", "1"], out[4]
    sent, errors, peer = int(words[2]), int(words[4]), int(words[6])
    # the kernel took the first ones; each of the others is one send error
    assert 1 <= sent < 4 and sent + errors == 4 and peer == sent, out[4]
    # the first error is reported, naming the first frame that did not go
    assert f"send of 0x{0x400 + sent:03X} failed (1 so far)" in err, err
