/* SocketCAN raw socket (see bus.h). */
#include "bus.h"

#include <errno.h>
#include <fcntl.h>
#include <linux/can.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <stdio.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

static double ts_of(const struct timespec *ts) { return (double)ts->tv_sec + 1e-9 * (double)ts->tv_nsec; }

double kh_monotonic(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts_of(&ts);
}

static double realtime(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    return ts_of(&ts);
}

/* Points each batch entry at its frame (and, received, its control buffer). */
static void batches_init(kh_bus *b)
{
    int i;
    for (i = 0; i < KH_RX_BATCH; i++) {
        b->rx_iov[i].iov_base = &b->rx_frame[i];
        b->rx_iov[i].iov_len = sizeof b->rx_frame[i];
        b->rx_msg[i].msg_hdr.msg_iov = &b->rx_iov[i];
        b->rx_msg[i].msg_hdr.msg_iovlen = 1;
        b->rx_msg[i].msg_hdr.msg_control = b->rx_cmsg[i].buf;
    }
    for (i = 0; i < KH_TX_BATCH; i++) {
        b->tx_iov[i].iov_base = &b->tx_frame[i];
        b->tx_iov[i].iov_len = sizeof b->tx_frame[i];
        b->tx_msg[i].msg_hdr.msg_iov = &b->tx_iov[i];
        b->tx_msg[i].msg_hdr.msg_iovlen = 1;
    }
    b->rx_n = b->rx_next = b->tx_n = 0;
    b->rx_more = 1;
}

int kh_bus_open(kh_bus *b, const char *ifname, const uint32_t *ids, int nids, char *err,
                int errlen)
{
    struct sockaddr_can addr;
    struct ifreq ifr;
    struct can_filter filters[16];
    int one = 1, i;
    memset(b, 0, sizeof *b);
    b->fd = socket(PF_CAN, SOCK_RAW, CAN_RAW);
    if (b->fd < 0) {
        snprintf(err, (size_t)errlen, "cannot open a CAN socket: %s", strerror(errno));
        return -1;
    }
    memset(&ifr, 0, sizeof ifr);
    if (strlen(ifname) >= sizeof ifr.ifr_name) {
        snprintf(err, (size_t)errlen, "CAN interface name '%s' too long", ifname);
        close(b->fd);
        return -1;
    }
    strcpy(ifr.ifr_name, ifname);
    if (ioctl(b->fd, SIOCGIFINDEX, &ifr) < 0) {
        snprintf(err, (size_t)errlen, "no CAN interface '%s': %s", ifname, strerror(errno));
        close(b->fd);
        return -1;
    }
    for (i = 0; i < nids && i < 16; i++) {
        filters[i].can_id = ids[i];
        filters[i].can_mask = CAN_SFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG;
    }
    setsockopt(b->fd, SOL_CAN_RAW, CAN_RAW_FILTER, filters, (socklen_t)(sizeof filters[0] * (size_t)i));
    setsockopt(b->fd, SOL_SOCKET, SO_TIMESTAMPNS, &one, sizeof one);
    memset(&addr, 0, sizeof addr);
    addr.can_family = AF_CAN;
    addr.can_ifindex = ifr.ifr_ifindex;
    if (bind(b->fd, (struct sockaddr *)&addr, sizeof addr) < 0) {
        snprintf(err, (size_t)errlen, "cannot bind to CAN interface '%s': %s", ifname,
                 strerror(errno));
        close(b->fd);
        return -1;
    }
    fcntl(b->fd, F_SETFL, fcntl(b->fd, F_GETFL) | O_NONBLOCK);
    batches_init(b);
    b->offset_read = kh_monotonic();
    b->epoch_offset = realtime() - b->offset_read;
    return 0;
}

void kh_bus_close(kh_bus *b)
{
    if (b->fd >= 0) {
        close(b->fd);
    }
    b->fd = -1;
}

/* One call to the kernel for the frames waiting (up to KH_RX_BATCH); 0 when none. */
static int32_t bus_fill(kh_bus *b)
{
    int32_t i;
    int n;
    for (i = 0; i < KH_RX_BATCH; i++) { /* the kernel writes both back */
        b->rx_msg[i].msg_hdr.msg_controllen = sizeof b->rx_cmsg[i].buf;
        b->rx_msg[i].msg_hdr.msg_flags = 0;
    }
    n = recvmmsg(b->fd, b->rx_msg, KH_RX_BATCH, MSG_DONTWAIT, NULL);
    b->rx_next = 0;
    b->rx_n = n > 0 ? (int32_t)n : 0;
    b->rx_more = b->rx_n == KH_RX_BATCH; /* a full batch: more may be waiting */
    return b->rx_n;
}

/* The frames of one recvmmsg one by one; when they are handed out, 0 ends the drain
 * and the next drain asks the kernel again. */
static int bus_recv(void *ctx, kh_frame *f)
{
    kh_bus *b = ctx;
    for (;;) {
        const struct can_frame *frame;
        struct msghdr *msg;
        struct cmsghdr *cm;
        if (b->rx_next >= b->rx_n) {
            if (!b->rx_more || bus_fill(b) == 0) {
                b->rx_n = b->rx_next = 0;
                b->rx_more = 1;
                return 0;
            }
        }
        frame = &b->rx_frame[b->rx_next];
        msg = &b->rx_msg[b->rx_next].msg_hdr;
        if (b->rx_msg[b->rx_next++].msg_len < sizeof *frame) {
            continue; /* not a classic CAN frame */
        }
        f->id = frame->can_id & CAN_SFF_MASK;
        f->len = frame->can_dlc;
        memcpy(f->data, frame->data, 8);
        f->ts = -1.0;
        for (cm = CMSG_FIRSTHDR(msg); cm != NULL; cm = CMSG_NXTHDR(msg, cm)) {
            if (cm->cmsg_level == SOL_SOCKET && cm->cmsg_type == SCM_TIMESTAMPNS) {
                struct timespec ts;
                memcpy(&ts, CMSG_DATA(cm), sizeof ts);
                f->ts = ts_of(&ts) - b->epoch_offset;
            }
        }
        if (frame->can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG)) {
            f->id = 0xFFFFFFFFu; /* not one of ours: counted as ignored */
        }
        return 1;
    }
}

/* Queues a frame for the cycle's flush; -1 when the batch is full. */
static int bus_send(void *ctx, uint32_t id, const uint8_t data[8])
{
    kh_bus *b = ctx;
    struct can_frame *frame;
    if (b->tx_n >= KH_TX_BATCH) {
        return -1;
    }
    frame = &b->tx_frame[b->tx_n++];
    memset(frame, 0, sizeof *frame);
    frame->can_id = id;
    frame->can_dlc = 8;
    memcpy(frame->data, data, 8);
    return 0;
}

/* The queued frames in one sendmmsg: how many went (the first ones; after a failure
 * the kernel sends no more of the batch). */
static int bus_flush(void *ctx)
{
    kh_bus *b = ctx;
    int n = b->tx_n, went;
    if (n == 0) {
        return 0;
    }
    b->tx_n = 0;
    went = sendmmsg(b->fd, b->tx_msg, (unsigned)n, MSG_DONTWAIT);
    return went > 0 ? went : 0;
}

static double bus_clock(void *ctx)
{
    kh_bus *b = ctx;
    double now = kh_monotonic();
    if (now - b->offset_read > 1.0) { /* follow a step of the wall clock */
        b->offset_read = now;
        b->epoch_offset = realtime() - now;
    }
    return now;
}

kh_io kh_bus_io(kh_bus *b)
{
    kh_io io;
    io.recv = bus_recv;
    io.send = bus_send;
    io.flush = bus_flush;
    io.clock = bus_clock;
    io.ctx = b;
    return io;
}
