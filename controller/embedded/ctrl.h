/*
 * One control cycle, read -> decide -> write, as controller/daemon.py's step: drain
 * the received frames, build the modes' inputs, decide, send HeatCmd every cycle and
 * the status frames at their period.  The frames come and go through a kh_io, so
 * the same cycle runs on SocketCAN (bus.c) and on a replayed recording (main.c); on
 * the bus a cycle's frames are batched and flushed once, in their order, at its end.
 */
#ifndef KH_CTRL_H
#define KH_CTRL_H

#include <stdint.h>

#include "frames.h"
#include "modes.h"
#include "params.h"

typedef struct {
    uint32_t id;
    uint8_t len;
    uint8_t data[8];
    double ts; /* arrival, monotonic s; < 0: none (the drain's time is used) */
} kh_frame;

/* Frames a cycle sends at most before they are flushed (HeatCmd and the three status
 * frames take four). */
#define KH_TX_BATCH 8

typedef struct {
    /* 1 with a frame, 0 when none is waiting (never blocks) */
    int (*recv)(void *ctx, kh_frame *f);
    /* 0 on success: the frame is sent, or queued when there is a flush */
    int (*send)(void *ctx, uint32_t id, const uint8_t data[8]);
    /* sends the queued frames in their order (at most KH_TX_BATCH) and returns how many
     * went, the first ones; the rest failed.  NULL: send sends at once */
    int (*flush)(void *ctx);
    /* the monotonic clock (s), read after the cycle's frames are sent; NULL: the cycle's
     * time */
    double (*clock)(void *ctx);
    void *ctx;
} kh_io;

#define KH_STATS 4096

/* Samples kept for percentiles: a fixed ring of the newest KH_STATS. */
typedef struct {
    double v[KH_STATS];
    int64_t n;
    double max;
} kh_stats;

typedef struct {
    const kh_params *p;
    double speed;
    double mono0;
    kh_rx rx;
    kh_tx tx;
    kh_modes modes;
    kh_decision last;
    int64_t status_every;
    int64_t tx_frames, tx_errors;
    uint32_t tx_queued[KH_TX_BATCH]; /* ids of the frames queued this cycle, in order */
    int32_t n_queued;
    int32_t stop;
    double duration_s; /* < 0: none */
    double sent_at;    /* monotonic s after the last cycle's frames went (io->clock) */
    kh_stats latency;
} kh_ctrl;

void kh_ctrl_init(kh_ctrl *c, const kh_params *p, double speed, double duration_s, double mono0);
/* One cycle at monotonic time `now`, its frames sent in one flush at its end;
 * *rx_temps: the arrival of a fresh PlantTemps frame that the law used this cycle
 * (< 0 when none), for phase locking. */
void kh_ctrl_step(kh_ctrl *c, const kh_io *io, int64_t index, double now, double *rx_temps);
/* On a clean stop: SAFE with zero heat on the bus. */
void kh_ctrl_final_safe(kh_ctrl *c, const kh_io *io);
void kh_stats_add(kh_stats *s, double v);
/* p50, p99 and max of the kept samples. */
void kh_stats_summary(const kh_stats *s, double out[3]);

#endif
