/*
 * The controller's frames: received ones checked (length, E2E CRC and counter, DBC
 * ranges) and unpacked, sent ones packed and protected.  The bit packing is the
 * code cantools generates from the DBC at build time (kiln_hil.h/.c); the E2E data
 * IDs, counter deltas, scales and ranges come from kiln_dbc.h, also generated.
 */
#ifndef KH_FRAMES_H
#define KH_FRAMES_H

#include <stdint.h>

#include "e2e.h"
#include "e2e_sm.h"

/* The receive result of one frame (the Python listener's reject kinds). */
enum {
    KH_RX_OK = 0,
    KH_RX_IGNORED = 1,
    KH_RX_BAD_LENGTH = 2,
    KH_RX_BAD_CRC = 3,
    KH_RX_BAD_COUNTER = 4,
    KH_RX_OUT_OF_RANGE = 5,
    KH_RX_UNCONFIRMED = 6, /* good, not confirmed yet by the E2E state machine */
    KH_RX_KINDS = 7
};

/* The frames the controller receives; the first KH_NCHECKED (the plant's cyclic
 * frames) through the E2E state machine, SetPoints through the plain counter check. */
enum { KH_PLANT_TEMPS, KH_PLANT_STATUS, KH_PLANT_CLOCK, KH_PLANT_SESSION, KH_SET_POINTS, KH_NRX };
#define KH_NCHECKED 4

/* The newest valid frame of each kind, its decoded values and its arrival. */
typedef struct {
    int32_t have[KH_NRX];
    int32_t fresh[KH_NRX]; /* arrived since the last cycle read it */
    double arrived[KH_NRX]; /* monotonic s */
    double dT1, dT2;
    int32_t sensor_status, plant_mode;
    double Tf1_act, Tf2_act, sim_time, control_start, dT1_ref, dT2_ref;
    int32_t session_flags, override;
    kh_counter_monitor mon[KH_NRX];
    kh_e2e_rx sm[KH_NCHECKED];
    int64_t counts[KH_RX_KINDS];
} kh_rx;

/* The frames the controller sends. */
enum { KH_HEAT_CMD, KH_CTRL_STATUS, KH_CTRL_GAINS, KH_CTRL_SLIDING, KH_NTX };

typedef struct {
    uint8_t counter[KH_NTX];
    uint8_t seed[KH_NTX];
    uint32_t id[KH_NTX];
} kh_tx;

/* The CAN IDs of the received frames (for the kernel's filters). */
extern const uint32_t KH_RX_IDS[KH_NRX];

/* `sm`: the E2E state machine's configuration of each checked frame. */
void kh_rx_init(kh_rx *rx, const kh_e2e_cfg sm[KH_NCHECKED]);
/* Check and store one received frame; its KH_RX_* result.  `t`: its receive
 * timestamp for the arrival-time check (<= 0: none); `arrived`: when it arrived. */
int kh_rx_frame(kh_rx *rx, uint32_t id, const uint8_t *data, uint8_t len, double t,
                double arrived);
void kh_tx_init(kh_tx *tx);
/* The DBC's E2E_MaxDeltaCounterInit of received frame k. */
int32_t kh_rx_max_delta(int k);

/* Pack a frame into data[8] (E2E included; the counter advances); its CAN ID. */
uint32_t kh_pack_heat_cmd(kh_tx *tx, int32_t state, double u1, double u2, uint8_t data[8]);
uint32_t kh_pack_ctrl_status(kh_tx *tx, int32_t state, int32_t fault, double margin,
                             double sigma, double eps, int32_t flags, uint8_t data[8]);
uint32_t kh_pack_ctrl_gains(kh_tx *tx, double k1, double k2, uint8_t data[8]);
uint32_t kh_pack_ctrl_sliding(kh_tx *tx, double s1, double s2, uint8_t data[8]);

/* The DBC's cycle time of CtrlStatus (s) and the resolution of HeatCmd's Tf*_cmd (W). */
double kh_dbc_heat_cmd_lsb(void);

#endif
