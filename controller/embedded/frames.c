/* Receive checks and send packing over the cantools-generated code (see frames.h). */
#include "frames.h"

#include <math.h>
#include <string.h>

#include "kiln_dbc.h"
#include "kiln_hil.h"
#include "modes.h"

/* The modes' state and fault numbers are the DBC's value tables. */
_Static_assert(KH_WAITING == KILN_HIL_CTRL_STATUS_STATE_WAITING_CHOICE, "CtrlState");
_Static_assert(KH_RUNNING == KILN_HIL_CTRL_STATUS_STATE_RUNNING_CHOICE, "CtrlState");
_Static_assert(KH_SAFE == KILN_HIL_CTRL_STATUS_STATE_SAFE_CHOICE, "CtrlState");
_Static_assert(KH_FAULT == KILN_HIL_CTRL_STATUS_STATE_FAULT_CHOICE, "CtrlState");
_Static_assert(KH_FC_SENSOR_STALE == KILN_HIL_CTRL_STATUS_FAULT_CODE_SENSOR_STALE_CHOICE, "FC");
_Static_assert(KH_FC_SENSOR_INVALID == KILN_HIL_CTRL_STATUS_FAULT_CODE_SENSOR_INVALID_CHOICE,
               "FC");
_Static_assert(KH_FC_INFEASIBLE_STATE == KILN_HIL_CTRL_STATUS_FAULT_CODE_INFEASIBLE_STATE_CHOICE,
               "FC");
_Static_assert(KH_FC_INTERNAL_ERROR == KILN_HIL_CTRL_STATUS_FAULT_CODE_INTERNAL_ERROR_CHOICE,
               "FC");
_Static_assert(KH_FC_NONFINITE_OUTPUT == KILN_HIL_CTRL_STATUS_FAULT_CODE_NONFINITE_OUTPUT_CHOICE,
               "FC");
_Static_assert(KH_FC_COMMAND_SATURATED ==
                   KILN_HIL_CTRL_STATUS_FAULT_CODE_COMMAND_SATURATED_CHOICE,
               "FC");
_Static_assert(KILN_HIL_PLANT_STATUS_PLANT_MODE_RUNNING_CHOICE == 1, "PlantMode");
_Static_assert(KILN_HIL_PLANT_TEMPS_SENSOR_STATUS_OK_CHOICE == 0, "SensorStatus");
_Static_assert(KILN_HIL_SET_POINTS_OVERRIDE_OVERRIDE_CHOICE == 1, "Override");

const uint32_t KH_RX_IDS[KH_NRX] = {
    KILN_HIL_PLANT_TEMPS_FRAME_ID, KILN_HIL_PLANT_STATUS_FRAME_ID, KILN_HIL_PLANT_CLOCK_FRAME_ID,
    KILN_HIL_PLANT_SESSION_FRAME_ID, KILN_HIL_SET_POINTS_FRAME_ID};

static const uint16_t RX_DATA_ID[KH_NRX] = {
    KH_DBC_PlantTemps_DATA_ID, KH_DBC_PlantStatus_DATA_ID, KH_DBC_PlantClock_DATA_ID,
    KH_DBC_PlantSession_DATA_ID, KH_DBC_SetPoints_DATA_ID};
static const int32_t RX_MAX_DELTA[KH_NRX] = {
    KH_DBC_PlantTemps_MAX_DELTA, KH_DBC_PlantStatus_MAX_DELTA, KH_DBC_PlantClock_MAX_DELTA,
    KH_DBC_PlantSession_MAX_DELTA, KH_DBC_SetPoints_MAX_DELTA};
static uint8_t rx_seed[KH_NRX];

void kh_rx_init(kh_rx *rx, const kh_e2e_cfg sm[KH_NCHECKED])
{
    int i;
    memset(rx, 0, sizeof *rx);
    for (i = 0; i < KH_NRX; i++) {
        kh_monitor_init(&rx->mon[i], RX_MAX_DELTA[i]);
        rx_seed[i] = kh_e2e_seed(RX_DATA_ID[i]);
    }
    for (i = 0; i < KH_NCHECKED; i++) {
        kh_e2e_rx_init(&rx->sm[i], &sm[i]);
    }
}

int32_t kh_rx_max_delta(int k) { return RX_MAX_DELTA[k]; }

static int unpack(kh_rx *rx, int k, const uint8_t *d)
{
    switch (k) {
    case KH_PLANT_TEMPS: {
        struct kiln_hil_plant_temps_t m;
        kiln_hil_plant_temps_unpack(&m, d, 8);
        if (!kiln_hil_plant_temps_sensor_status_is_in_range(m.sensor_status) ||
            !kiln_hil_plant_temps_d_t1_is_in_range(m.d_t1) ||
            !kiln_hil_plant_temps_d_t2_is_in_range(m.d_t2)) {
            return KH_RX_OUT_OF_RANGE;
        }
        rx->sensor_status = m.sensor_status;
        rx->dT1 = kiln_hil_plant_temps_d_t1_decode(m.d_t1);
        rx->dT2 = kiln_hil_plant_temps_d_t2_decode(m.d_t2);
        return KH_RX_OK;
    }
    case KH_PLANT_STATUS: {
        struct kiln_hil_plant_status_t m;
        kiln_hil_plant_status_unpack(&m, d, 8);
        if (!kiln_hil_plant_status_plant_mode_is_in_range(m.plant_mode) ||
            !kiln_hil_plant_status_tf1_act_is_in_range(m.tf1_act) ||
            !kiln_hil_plant_status_tf2_act_is_in_range(m.tf2_act)) {
            return KH_RX_OUT_OF_RANGE;
        }
        rx->plant_mode = m.plant_mode;
        rx->Tf1_act = kiln_hil_plant_status_tf1_act_decode(m.tf1_act);
        rx->Tf2_act = kiln_hil_plant_status_tf2_act_decode(m.tf2_act);
        return KH_RX_OK;
    }
    case KH_PLANT_CLOCK: {
        struct kiln_hil_plant_clock_t m;
        kiln_hil_plant_clock_unpack(&m, d, 8);
        if (!kiln_hil_plant_clock_clock_flags_is_in_range(m.clock_flags) ||
            !kiln_hil_plant_clock_sim_time_is_in_range(m.sim_time) ||
            !kiln_hil_plant_clock_rx_rejected_is_in_range(m.rx_rejected)) {
            return KH_RX_OUT_OF_RANGE;
        }
        rx->sim_time = kiln_hil_plant_clock_sim_time_decode(m.sim_time);
        return KH_RX_OK;
    }
    case KH_PLANT_SESSION: {
        struct kiln_hil_plant_session_t m;
        kiln_hil_plant_session_unpack(&m, d, 8);
        if (!kiln_hil_plant_session_session_flags_is_in_range(m.session_flags) ||
            !kiln_hil_plant_session_control_start_is_in_range(m.control_start)) {
            return KH_RX_OUT_OF_RANGE;
        }
        rx->session_flags = m.session_flags;
        rx->control_start = kiln_hil_plant_session_control_start_decode(m.control_start);
        return KH_RX_OK;
    }
    default: {
        struct kiln_hil_set_points_t m;
        kiln_hil_set_points_unpack(&m, d, 8);
        if (!kiln_hil_set_points_override_is_in_range(m.override) ||
            !kiln_hil_set_points_d_t1_ref_is_in_range(m.d_t1_ref) ||
            !kiln_hil_set_points_d_t2_ref_is_in_range(m.d_t2_ref)) {
            return KH_RX_OUT_OF_RANGE;
        }
        rx->override = m.override;
        rx->dT1_ref = kiln_hil_set_points_d_t1_ref_decode(m.d_t1_ref);
        rx->dT2_ref = kiln_hil_set_points_d_t2_ref_decode(m.d_t2_ref);
        return KH_RX_OK;
    }
    }
}

int kh_rx_frame(kh_rx *rx, uint32_t id, const uint8_t *data, uint8_t len, double t,
                double arrived)
{
    int k, rc;
    int32_t lost, verdict;
    for (k = 0; k < KH_NRX; k++) {
        if (KH_RX_IDS[k] == id) {
            break;
        }
    }
    if (k == KH_NRX) {
        rc = KH_RX_IGNORED;
    } else if (len != 8) {
        rc = KH_RX_BAD_LENGTH;
    } else if (kh_e2e_crc(rx_seed[k], data) != data[0]) {
        if (k < KH_NCHECKED) {
            kh_e2e_rx_crc_error(&rx->sm[k]);
        }
        rc = KH_RX_BAD_CRC;
    } else if (k < KH_NCHECKED) {
        if (kh_e2e_rx_check(&rx->sm[k], data[1] & 0x0F, t, &verdict, &lost)) {
            rc = unpack(rx, k, data);
        } else {
            /* a good frame at start-up, before the state machine confirms the stream */
            int startup = verdict == KH_P01_INITIAL ||
                          ((verdict == KH_P01_OK || verdict == KH_P01_OKSOMELOST) &&
                           rx->sm[k].state == KH_SM_INIT);
            rc = startup ? KH_RX_UNCONFIRMED : KH_RX_BAD_COUNTER;
        }
    } else {
        verdict = kh_monitor_check(&rx->mon[k], data[1] & 0x0F, &lost);
        rc = kh_verdict_accepted(verdict) ? unpack(rx, k, data) : KH_RX_BAD_COUNTER;
    }
    rx->counts[rc]++;
    if (rc == KH_RX_OK) {
        rx->have[k] = 1;
        rx->fresh[k] = 1;
        rx->arrived[k] = arrived;
    }
    return rc;
}

void kh_tx_init(kh_tx *tx)
{
    memset(tx, 0, sizeof *tx);
    tx->seed[KH_HEAT_CMD] = kh_e2e_seed(KH_DBC_HeatCmd_DATA_ID);
    tx->seed[KH_CTRL_STATUS] = kh_e2e_seed(KH_DBC_CtrlStatus_DATA_ID);
    tx->seed[KH_CTRL_GAINS] = kh_e2e_seed(KH_DBC_CtrlGains_DATA_ID);
    tx->seed[KH_CTRL_SLIDING] = kh_e2e_seed(KH_DBC_CtrlSliding_DATA_ID);
    tx->id[KH_HEAT_CMD] = KILN_HIL_HEAT_CMD_FRAME_ID;
    tx->id[KH_CTRL_STATUS] = KILN_HIL_CTRL_STATUS_FRAME_ID;
    tx->id[KH_CTRL_GAINS] = KILN_HIL_CTRL_GAINS_FRAME_ID;
    tx->id[KH_CTRL_SLIDING] = KILN_HIL_CTRL_SLIDING_FRAME_ID;
}

/* The value within [lo, hi] (a non-finite one at 0), as Node.clip does. */
static double clip(double v, double lo, double hi)
{
    if (!isfinite(v)) {
        return 0.0;
    }
    return v < lo ? lo : (v > hi ? hi : v);
}

/* The raw value of a linear signal: round((v - offset) / scale), ties to even, as the
 * Python encoder computes it (nearbyint in the default rounding mode). */
static double raw(double v, double lo, double hi, double scale, double offset)
{
    return nearbyint((clip(v, lo, hi) - offset) / scale);
}

#define RAW(F, S, v) raw((v), KH_DBC_##F##_##S##_MIN, KH_DBC_##F##_##S##_MAX, \
                         KH_DBC_##F##_##S##_SCALE, KH_DBC_##F##_##S##_OFFSET)

static uint32_t finish(kh_tx *tx, int k, uint8_t data[8])
{
    kh_e2e_protect(tx->seed[k], tx->counter[k], data);
    tx->counter[k] = (uint8_t)((tx->counter[k] + 1) % KH_E2E_COUNTER_MODULUS);
    return tx->id[k];
}

uint32_t kh_pack_heat_cmd(kh_tx *tx, int32_t state, double u1, double u2, uint8_t data[8])
{
    struct kiln_hil_heat_cmd_t m;
    kiln_hil_heat_cmd_init(&m);
    m.ctrl_state = (uint8_t)state;
    m.tf1_cmd = (int32_t)RAW(HeatCmd, Tf1_cmd, u1);
    m.tf2_cmd = (int32_t)RAW(HeatCmd, Tf2_cmd, u2);
    kiln_hil_heat_cmd_pack(data, &m, 8);
    return finish(tx, KH_HEAT_CMD, data);
}

uint32_t kh_pack_ctrl_status(kh_tx *tx, int32_t state, int32_t fault, double margin,
                             double sigma, double eps, int32_t flags, uint8_t data[8])
{
    struct kiln_hil_ctrl_status_t m;
    kiln_hil_ctrl_status_init(&m);
    m.state = (uint8_t)state;
    m.fault_code = (uint8_t)fault;
    m.feas_margin = (int16_t)RAW(CtrlStatus, FeasMargin, margin);
    m.sigma = (uint16_t)RAW(CtrlStatus, Sigma, sigma);
    m.eps = (uint8_t)RAW(CtrlStatus, Eps, eps);
    m.flags = (uint8_t)flags;
    kiln_hil_ctrl_status_pack(data, &m, 8);
    return finish(tx, KH_CTRL_STATUS, data);
}

uint32_t kh_pack_ctrl_gains(kh_tx *tx, double k1, double k2, uint8_t data[8])
{
    struct kiln_hil_ctrl_gains_t m;
    kiln_hil_ctrl_gains_init(&m);
    m.k1 = (int32_t)RAW(CtrlGains, k1, k1);
    m.k2 = (int32_t)RAW(CtrlGains, k2, k2);
    kiln_hil_ctrl_gains_pack(data, &m, 8);
    return finish(tx, KH_CTRL_GAINS, data);
}

uint32_t kh_pack_ctrl_sliding(kh_tx *tx, double s1, double s2, uint8_t data[8])
{
    struct kiln_hil_ctrl_sliding_t m;
    kiln_hil_ctrl_sliding_init(&m);
    m.s1 = (int32_t)RAW(CtrlSliding, s1, s1);
    m.s2 = (int32_t)RAW(CtrlSliding, s2, s2);
    kiln_hil_ctrl_sliding_pack(data, &m, 8);
    return finish(tx, KH_CTRL_SLIDING, data);
}

double kh_dbc_heat_cmd_lsb(void) { return KH_DBC_HeatCmd_Tf1_cmd_SCALE; }
