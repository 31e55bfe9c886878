/*
 * kiln-ctrl: the embedded reference controller.  The SMC of the Python core on a
 * SocketCAN raw socket, a fixed-rate loop on CLOCK_MONOTONIC (clock_nanosleep with
 * TIMER_ABSTIME) phase-locked to the PlantTemps frames, the same fail-safes and
 * status frames as controller/daemon.py.  No heap after start-up.
 *
 * Configuration: the parameter file (`hil embedded params`) and the rig's
 * environment (KILN_HIL_CHANNEL, KILN_HIL_INTERFACE, KILN_HIL_SPEED,
 * KILN_HIL_DURATION_S, KILN_HIL_READY_FILE), which the options override.  An
 * infeasible design is refused before the bus is opened: exit 4, the failing
 * condition named.
 */
#include <errno.h>
#include <math.h>
#include <sched.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/prctl.h>
#include <sys/resource.h>
#include <time.h>
#include <unistd.h>

#include "bus.h"
#include "ctrl.h"
#include "params.h"

/* hil.errors' exit codes */
#define EXIT_ENV 1
#define EXIT_USAGE 2
#define EXIT_CONFIG 3
#define EXIT_INFEASIBLE 4

static volatile sig_atomic_t g_signal;

static void on_signal(int sig) { g_signal = sig; }

static void usage(void)
{
    fprintf(stderr,
            "usage: kiln-ctrl --params FILE [--channel IF] [--speed N] [--duration S]\n"
            "                 [--ready-file PATH] [--summary FILE.json] [--check]\n"
            "                 [--replay FILE]\n"
            "environment: KILN_HIL_CHANNEL, KILN_HIL_INTERFACE (socketcan), KILN_HIL_SPEED,\n"
            "             KILN_HIL_DURATION_S, KILN_HIL_READY_FILE; the options override them\n");
}

static int number(const char *what, const char *s, double *v)
{
    char *end;
    errno = 0;
    *v = strtod(s, &end);
    if (end == s || *end != '\0' || errno != 0 || !isfinite(*v)) {
        fprintf(stderr, "error: %s: '%s' is not a number\n", what, s);
        return -1;
    }
    return 0;
}

static void write_file(const char *path, const char *text)
{
    char tmp[4096];
    FILE *f;
    snprintf(tmp, sizeof tmp, "%s.tmp", path);
    f = fopen(tmp, "w");
    if (f == NULL) {
        fprintf(stderr, "embedded controller: cannot write %s: %s\n", path, strerror(errno));
        return;
    }
    fputs(text, f);
    fclose(f);
    rename(tmp, path);
}

static void realtime_setup(const kh_params *p)
{
    if (p->timer_slack_ns >= 0 && prctl(PR_SET_TIMERSLACK, (unsigned long)p->timer_slack_ns, 0, 0, 0) != 0) {
        fprintf(stderr, "embedded controller: real-time setting not applied (running without): "
                        "timer slack: %s\n", strerror(errno));
    }
    if (p->sched_fifo_priority > 0) {
        struct sched_param sp;
        memset(&sp, 0, sizeof sp);
        sp.sched_priority = p->sched_fifo_priority;
        if (sched_setscheduler(0, SCHED_FIFO | SCHED_RESET_ON_FORK, &sp) != 0) {
            fprintf(stderr, "embedded controller: real-time setting not applied (running "
                            "without): SCHED_FIFO priority %d: %s\n",
                    (int)p->sched_fifo_priority, strerror(errno));
        }
    }
    if (p->mlockall && mlockall(MCL_CURRENT | MCL_FUTURE) != 0) {
        fprintf(stderr, "embedded controller: real-time setting not applied (running without): "
                        "mlockall: %s\n", strerror(errno));
    }
}

/* ------------------------------------------------------------------ replay */

/* A recording on a file: `F <id> <data>` lines are frames for the next cycle,
 * `T <index> <now>` lines run one cycle; every frame sent goes to stdout as
 * `S <index> <id> <data>` (hex).  The cycle is the one the bus runs. */
typedef struct {
    FILE *in;
    kh_frame pending[64];
    int n, next;
    int64_t index;
} replay_t;

static int replay_recv(void *ctx, kh_frame *f)
{
    replay_t *r = ctx;
    if (r->next >= r->n) {
        r->n = r->next = 0;
        return 0;
    }
    *f = r->pending[r->next++];
    return 1;
}

static int replay_send(void *ctx, uint32_t id, const uint8_t data[8])
{
    replay_t *r = ctx;
    int i;
    printf("S %lld %03X ", (long long)r->index, (unsigned)id);
    for (i = 0; i < 8; i++) {
        printf("%02X", data[i]);
    }
    printf("\n");
    return 0;
}

static int run_replay(const kh_params *p, const char *path, double speed)
{
    static replay_t r;
    static kh_ctrl c;
    char line[256];
    kh_io io;
    double rx;
    r.in = fopen(path, "r");
    if (r.in == NULL) {
        fprintf(stderr, "error: --replay %s: %s\n", path, strerror(errno));
        return EXIT_CONFIG;
    }
    io.recv = replay_recv;
    io.send = replay_send;
    io.flush = NULL;
    io.clock = NULL;
    io.ctx = &r;
    kh_ctrl_init(&c, p, speed, -1.0, 0.0);
    while (fgets(line, sizeof line, r.in) != NULL) {
        if (line[0] == 'F' && r.n < 64) {
            kh_frame *f = &r.pending[r.n];
            unsigned id, b;
            int i, off = 0;
            char hex[17];
            if (sscanf(line + 1, "%x %16s%n", &id, hex, &off) != 2 || strlen(hex) != 16) {
                continue;
            }
            f->id = id;
            f->len = 8;
            f->ts = -1.0;
            for (i = 0; i < 8; i++) {
                sscanf(hex + 2 * i, "%2x", &b);
                f->data[i] = (uint8_t)b;
            }
            r.n++;
        } else if (line[0] == 'T') {
            long long index;
            double now;
            if (sscanf(line + 1, "%lld %lf", &index, &now) == 2) {
                r.index = index;
                kh_ctrl_step(&c, &io, (int64_t)index, now, &rx);
            }
        }
    }
    fclose(r.in);
    fflush(stdout);
    return 0;
}

/* ------------------------------------------------------------------ the loop */

typedef struct {
    kh_stats lateness, compute;
    int64_t cycles, overruns, realigns;
} loop_stats;

static void sleep_until(double t)
{
    struct timespec ts;
    ts.tv_sec = (time_t)floor(t);
    ts.tv_nsec = (long)((t - floor(t)) * 1e9);
    if (ts.tv_nsec >= 1000000000L) {
        ts.tv_sec++;
        ts.tv_nsec -= 1000000000L;
    }
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {
        if (g_signal) {
            break;
        }
    }
}

static void write_summary(const char *path, const kh_ctrl *c, const loop_stats *ls, double sim_time)
{
    static char buf[4096];
    double lat[3], cmp[3], late[3];
    struct rusage ru;
    double cpu;
    getrusage(RUSAGE_SELF, &ru);
    cpu = (double)ru.ru_utime.tv_sec + 1e-6 * (double)ru.ru_utime.tv_usec +
          (double)ru.ru_stime.tv_sec + 1e-6 * (double)ru.ru_stime.tv_usec;
    kh_stats_summary(&c->latency, lat);
    kh_stats_summary(&ls->compute, cmp);
    kh_stats_summary(&ls->lateness, late);
    snprintf(buf, sizeof buf,
             "{\"controller\": \"embedded\", \"state\": \"%s\", \"t0\": %s, "
             "\"sim_time_s\": %.6f, \"cycles\": %lld, \"overruns\": %lld, \"realigns\": %lld, "
             "\"lateness_p50\": %.9f, \"lateness_p99\": %.9f, \"lateness_max\": %.9f, "
             "\"compute_p50\": %.9f, \"compute_p99\": %.9f, \"compute_max\": %.9f, "
             "\"latency_p50\": %.9f, \"latency_p99\": %.9f, \"latency_max\": %.9f, "
             "\"cpu_s\": %.6f, \"infeasible_cycles\": %lld, \"takeovers\": %lld, "
             "\"saturated_cycles\": %lld, \"tx_frames\": %lld, \"tx_errors\": %lld, "
             "\"rx_ok\": %lld, \"rx_ignored\": %lld, \"rx_bad_length\": %lld, "
             "\"rx_bad_crc\": %lld, \"rx_bad_counter\": %lld, \"rx_out_of_range\": %lld}\n",
             c->modes.state == KH_WAITING ? "WAITING"
             : c->modes.state == KH_RUNNING ? "RUNNING"
             : c->modes.state == KH_SAFE    ? "SAFE"
                                            : "FAULT",
             c->modes.has_t0 ? "1" : "null", sim_time, (long long)ls->cycles,
             (long long)ls->overruns, (long long)ls->realigns, late[0], late[1], late[2], cmp[0],
             cmp[1], cmp[2], lat[0], lat[1], lat[2], cpu, (long long)c->modes.infeasible_cycles,
             (long long)c->modes.takeovers, (long long)c->modes.saturated_cycles,
             (long long)c->tx_frames, (long long)c->tx_errors, (long long)c->rx.counts[KH_RX_OK],
             (long long)c->rx.counts[KH_RX_IGNORED], (long long)c->rx.counts[KH_RX_BAD_LENGTH],
             (long long)c->rx.counts[KH_RX_BAD_CRC], (long long)c->rx.counts[KH_RX_BAD_COUNTER],
             (long long)c->rx.counts[KH_RX_OUT_OF_RANGE]);
    if (c->modes.has_t0) { /* t0 as a number */
        char t0[64], *at = strstr(buf, "\"t0\": 1");
        snprintf(t0, sizeof t0, "\"t0\": %.6f", c->modes.t0);
        if (at != NULL) {
            static char out[4200];
            size_t head = (size_t)(at - buf);
            snprintf(out, sizeof out, "%.*s%s%s", (int)head, buf, t0, at + strlen("\"t0\": 1"));
            write_file(path, out);
            return;
        }
    }
    write_file(path, buf);
}

static int run_bus(const kh_params *p, const char *channel, double speed, double duration,
                   const char *ready, const char *summary)
{
    static kh_bus bus;
    static kh_ctrl c;
    static loop_stats ls;
    char err[256];
    kh_io io;
    double period = 1.0 / p->rate_hz / speed;
    double margin = p->phase_margin_s < 0.5 * period ? p->phase_margin_s : 0.5 * period;
    double due, wake, end, rx, phase_err = 0.0, last_realign = -INFINITY;
    int64_t index = 0;
    int ready_done = 0;
    if (kh_bus_open(&bus, channel, KH_RX_IDS, KH_NRX, err, sizeof err) != 0) {
        fprintf(stderr, "error: %s\n", err);
        return EXIT_ENV;
    }
    io = kh_bus_io(&bus);
    realtime_setup(p);
    kh_ctrl_init(&c, p, speed, duration, kh_monotonic());
    due = kh_monotonic() + period;
    while (!g_signal && !c.stop) {
        int realigned = 0;
        sleep_until(due);
        if (g_signal) {
            break;
        }
        wake = kh_monotonic();
        kh_stats_add(&ls.lateness, wake - due);
        ls.cycles++;
        kh_ctrl_step(&c, &io, index, wake, &rx);
        if (rx >= 0.0) { /* phase-lock the deadline grid to the temperature frames */
            double e = fmod((due - (rx + margin)) + 0.5 * period, period);
            if (e < 0) {
                e += period;
            }
            e -= 0.5 * period;
            phase_err = 0.9 * phase_err + 0.1 * e;
            if (ls.realigns == 0 || (fabs(phase_err) > 0.2 * period && wake - last_realign > 1.0)) {
                double nxt = rx + margin;
                while (nxt <= wake + 0.25 * period) {
                    nxt += period;
                }
                due = nxt;
                last_realign = wake;
                phase_err = 0.0;
                ls.realigns++;
                realigned = 1;
            }
        }
        end = c.sent_at; /* read once, after the cycle's frames went */
        if (!ready_done) {
            ready_done = 1;
            if (ready != NULL) {
                char text[64];
                struct timespec ts;
                clock_gettime(CLOCK_REALTIME, &ts);
                snprintf(text, sizeof text, "%.6f\n", (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec);
                write_file(ready, text);
            }
            fprintf(stderr, "embedded controller ready: %g Hz (sim), speed %g, on %s\n",
                    p->rate_hz, speed, channel);
            end = kh_monotonic();
        }
        kh_stats_add(&ls.compute, end - wake);
        if (!realigned) {
            double nxt = due + period;
            if (end > nxt) { /* overrun: skip the missed deadlines, do not burst */
                int64_t missed = (int64_t)floor((end - due) / period);
                ls.overruns += missed;
                nxt = due + (double)(missed + 1) * period;
                index += missed;
            }
            due = nxt;
        }
        index++;
    }
    kh_ctrl_final_safe(&c, &io);
    {
        double lat[3], cmp[3];
        kh_stats_summary(&c.latency, lat);
        kh_stats_summary(&ls.compute, cmp);
        fprintf(stderr,
                "embedded controller stopped: %lld cycles, %lld overruns; compute p50/p99/max = "
                "%.0f/%.0f/%.0f us, sensor-to-command %.0f/%.0f/%.0f us\n",
                (long long)ls.cycles, (long long)ls.overruns, 1e6 * cmp[0], 1e6 * cmp[1],
                1e6 * cmp[2], 1e6 * lat[0], 1e6 * lat[1], 1e6 * lat[2]);
    }
    if (summary != NULL) {
        double now = kh_monotonic();
        double t = c.rx.have[KH_PLANT_CLOCK]
                       ? c.rx.sim_time + (now - c.rx.arrived[KH_PLANT_CLOCK]) * speed
                       : (now - c.mono0) * speed;
        write_summary(summary, &c, &ls, t);
    }
    kh_bus_close(&bus);
    return g_signal ? 128 + (int)g_signal : 0;
}

int main(int argc, char **argv)
{
    static kh_params p;
    const char *params = NULL, *channel = getenv("KILN_HIL_CHANNEL");
    const char *ready = getenv("KILN_HIL_READY_FILE");
    const char *summary = NULL, *replay = NULL, *iface = getenv("KILN_HIL_INTERFACE");
    const char *env;
    double speed = 1.0, duration = -1.0, value, state[2];
    int check_only = 0, i;
    int32_t failing;
    char err[512];
    struct sigaction sa;

    if ((env = getenv("KILN_HIL_SPEED")) != NULL && *env && number("KILN_HIL_SPEED", env, &speed)) {
        return EXIT_CONFIG;
    }
    if ((env = getenv("KILN_HIL_DURATION_S")) != NULL && *env &&
        number("KILN_HIL_DURATION_S", env, &duration)) {
        return EXIT_CONFIG;
    }
    for (i = 1; i < argc; i++) {
        const char *a = argv[i];
        const char *v = i + 1 < argc ? argv[i + 1] : NULL;
        if (strcmp(a, "--check") == 0) {
            check_only = 1;
            continue;
        }
        if (strcmp(a, "-h") == 0 || strcmp(a, "--help") == 0) {
            usage();
            return 0;
        }
        if (v == NULL) {
            fprintf(stderr, "error: %s needs a value\n", a);
            usage();
            return EXIT_USAGE;
        }
        i++;
        if (strcmp(a, "--params") == 0) {
            params = v;
        } else if (strcmp(a, "--channel") == 0) {
            channel = v;
        } else if (strcmp(a, "--speed") == 0) {
            if (number("--speed", v, &speed)) {
                return EXIT_USAGE;
            }
        } else if (strcmp(a, "--duration") == 0) {
            if (number("--duration", v, &duration)) {
                return EXIT_USAGE;
            }
        } else if (strcmp(a, "--ready-file") == 0) {
            ready = v;
        } else if (strcmp(a, "--summary") == 0) {
            summary = v;
        } else if (strcmp(a, "--replay") == 0) {
            replay = v;
        } else {
            fprintf(stderr, "error: unknown option %s\n", a);
            usage();
            return EXIT_USAGE;
        }
    }
    if (params == NULL) {
        fprintf(stderr, "error: no parameter file: write one with `hil embedded params "
                        "--scenario NAME -o FILE` and pass --params FILE\n");
        return EXIT_USAGE;
    }
    if (!(speed > 0.0 && speed <= 1000.0)) {
        fprintf(stderr, "error: speed %g outside (0, 1000]\n", speed);
        return EXIT_CONFIG;
    }
    if (kh_params_load(params, &p, err, sizeof err) != 0) {
        fprintf(stderr, "error: %s\n", err);
        return EXIT_CONFIG;
    }
    failing = kh_params_check(&p, &value, state);
    if (failing != KH_FEAS_OK) {
        fprintf(stderr,
                "error: SMC design not feasible: %s (value %.5g) at state dT=(%.1f, %.1f); no "
                "positive gains satisfy eq. 22; the embedded controller refuses to run "
                "(scenario %s), no heat is sent\n",
                kh_feas_name(failing), value, state[0], state[1], p.scenario);
        return EXIT_INFEASIBLE;
    }
    if (check_only) {
        printf("feasible: scenario %s\n", p.scenario);
        return 0;
    }
    if (replay != NULL) {
        return run_replay(&p, replay, speed);
    }
    if (iface != NULL && *iface && strcmp(iface, "socketcan") != 0) {
        fprintf(stderr, "error: KILN_HIL_INTERFACE=%s: the embedded controller speaks "
                        "SocketCAN only (socketcan)\n", iface);
        return EXIT_CONFIG;
    }
    if (channel == NULL || !*channel) {
        channel = "vcan0";
    }
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);
    return run_bus(&p, channel, speed, duration, ready, summary);
}
