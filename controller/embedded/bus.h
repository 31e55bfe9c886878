/*
 * SocketCAN: a raw socket bound to one interface, kernel filters for the received
 * frames, non-blocking receive with the kernel's receive timestamp, non-blocking
 * send.  The kh_io the control cycle uses on a real bus.
 *
 * Syscalls are what a cycle costs where they are dear (a virtual machine, no vDSO):
 * the frames waiting are received in one recvmmsg (another only when the batch came
 * back full), the cycle's frames go in one sendmmsg, in the order they were queued.
 * The batches are fixed arrays in kh_bus: no heap.
 */
#ifndef KH_BUS_H
#define KH_BUS_H

#include <linux/can.h>
#include <stdint.h>
#include <sys/socket.h>
#include <time.h>

#include "ctrl.h"

/* Frames received in one call. */
#define KH_RX_BATCH 16

/* Room for one SCM_TIMESTAMPNS, aligned as a cmsghdr. */
typedef union {
    char buf[CMSG_SPACE(sizeof(struct timespec))];
    struct cmsghdr align;
} kh_cmsg_buf;

typedef struct {
    int fd;
    int32_t rx_n, rx_next; /* frames in the receive batch, the next to hand out */
    int32_t rx_more;       /* 1: the next receive asks the kernel */
    int32_t tx_n;          /* frames queued */
    int32_t pad;
    double epoch_offset; /* CLOCK_REALTIME - CLOCK_MONOTONIC, s */
    double offset_read;  /* monotonic s when it was read */
    struct can_frame rx_frame[KH_RX_BATCH];
    struct iovec rx_iov[KH_RX_BATCH];
    kh_cmsg_buf rx_cmsg[KH_RX_BATCH];
    struct mmsghdr rx_msg[KH_RX_BATCH];
    struct can_frame tx_frame[KH_TX_BATCH];
    struct iovec tx_iov[KH_TX_BATCH];
    struct mmsghdr tx_msg[KH_TX_BATCH];
} kh_bus;

double kh_monotonic(void);
/* 0 on success; otherwise -1 with a message naming the interface in err.  The batches
 * point into *b: it must not move while it is open. */
int kh_bus_open(kh_bus *b, const char *ifname, const uint32_t *ids, int nids, char *err,
                int errlen);
void kh_bus_close(kh_bus *b);
kh_io kh_bus_io(kh_bus *b);

#endif
