/*
 * SocketCAN: a raw socket bound to one interface, kernel filters for the received
 * frames, non-blocking receive with the kernel's receive timestamp, non-blocking
 * send.  The kh_io the control cycle uses on a real bus.
 */
#ifndef KH_BUS_H
#define KH_BUS_H

#include <stdint.h>

#include "ctrl.h"

typedef struct {
    int fd;
    int32_t pad;
    double epoch_offset; /* CLOCK_REALTIME - CLOCK_MONOTONIC, s */
    double offset_read;  /* monotonic s when it was read */
} kh_bus;

double kh_monotonic(void);
/* 0 on success; otherwise -1 with a message naming the interface in err. */
int kh_bus_open(kh_bus *b, const char *ifname, const uint32_t *ids, int nids, char *err,
                int errlen);
void kh_bus_close(kh_bus *b);
kh_io kh_bus_io(kh_bus *b);

#endif
