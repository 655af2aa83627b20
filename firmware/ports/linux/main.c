/* twmr-fw-linux: the firmware core on Linux SocketCAN (raw CAN_RAW socket), for HIL runs on vcan or a real adapter.
 *
 *   twmr-fw-linux --channel vcan0 [--clock wall|can|none] [--tick-us US] [--clock-timeout-ms MS]
 *                 [--exit-after-idle-s S]
 *
 * Binds a raw CAN socket to the channel with a kernel filter that passes only
 * standard data frames of the robot's ID block (0x100-0x10F; on the ODrive bus
 * profile also those of the two axes' node IDs), prints "ready"
 * on stdout, then blocks in ppoll() on the socket and a timerfd: every frame
 * goes to fw_on_frame(), every timer period to fw_on_tick(), and whatever the
 * core returns is written to the socket. SIGTERM/SIGINT end it cleanly (exit
 * status 0) with a one-line summary on stderr.
 *
 * --clock says where the control periods of the watchdog and heartbeat come from:
 *   wall  a timerfd every --tick-us (default: the design's Ts, OISMC_TS_US of the
 *         generated config): a real robot, realtime HIL;
 *   can   the simulator's SimClock frames (lockstep HIL: time belongs to the host
 *         simulator, PX4-style, so a slow guest never looks like a lost bus); if no
 *         valid SimClock arrives in RUN for --clock-timeout-ms of wall time (default
 *         2000, 0 = never) the core latches FAULT CLOCK_LOST;
 *   none  no clock at all: no watchdog, no heartbeat (the host's reply timeout is the
 *         only watchdog). --tick-us 0 without --clock means none, as before.
 * --exit-after-idle-s S exits (status 0) after S seconds without a received
 * frame, so a runner that dies cannot leave the process behind.
 */
#define _GNU_SOURCE

#include <errno.h>
#include <inttypes.h>
#include <linux/can.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <sys/timerfd.h>
#include <time.h>
#include <unistd.h>

#include "fw.h"
#include "twmr_e2e.h"

#ifdef OISMC_TS_US
#define PORT_DEFAULT_TICK_US ((long)OISMC_TS_US) /* the design's Ts (generated) */
#else
#define PORT_DEFAULT_TICK_US (5000L)
#endif
#define PORT_TX_RETRIES (3)
#define PORT_TX_RETRY_NS (200000L)

static volatile sig_atomic_t port_stop_signal = 0;

static void port_on_signal(int signo)
{
    port_stop_signal = signo;
}

typedef enum {
    PORT_CLOCK_WALL = 0,
    PORT_CLOCK_CAN = 1,
    PORT_CLOCK_NONE = 2
} port_clock_t;

typedef struct {
    const char *channel;
    long tick_us;
    double exit_after_idle_s;
    port_clock_t clock;
    long clock_timeout_ms;
} port_options;

typedef struct {
    uint64_t rx_frames;
    uint64_t tx_frames;
    uint64_t tx_errors;
    uint64_t ticks;
    uint64_t ticks_late; /* timer expirations that coalesced into one tick */
    uint64_t clock_lost; /* CAN clock: timeouts that reached the core */
} port_stats;

static void port_usage(FILE *f)
{
    fprintf(f,
            "usage: twmr-fw-linux --channel IFACE [--clock wall|can|none] [--tick-us US]\n"
            "                     [--clock-timeout-ms MS] [--exit-after-idle-s S]\n"
            "  --channel IFACE        SocketCAN interface (e.g. vcan0, can0)\n"
            "  --clock SRC            watchdog/heartbeat clock: wall (a timer, default), can (the\n"
            "                         lockstep simulator's SimClock frames), none\n"
            "  --tick-us US           wall clock period in microseconds (default: the design's\n"
            "                         Ts, %ld; 0 = --clock none)\n"
            "  --clock-timeout-ms MS  --clock can: FAULT CLOCK_LOST after MS ms of wall time in RUN\n"
            "                         without a valid SimClock (default 2000, 0 = never)\n"
            "  --exit-after-idle-s S  exit after S seconds without a received frame (default: never)\n",
            PORT_DEFAULT_TICK_US);
}

static int port_parse(int argc, char **argv, port_options *opt_p)
{
    int i;
    int clock_given = 0;
    opt_p->channel = NULL;
    opt_p->tick_us = PORT_DEFAULT_TICK_US;
    opt_p->exit_after_idle_s = 0.0;
    opt_p->clock = PORT_CLOCK_WALL;
    opt_p->clock_timeout_ms = 2000L;
    for (i = 1; i < argc; i++) {
        const char *a = argv[i];
        const char *v = (i + 1 < argc) ? argv[i + 1] : NULL;
        char *end = NULL;
        if (strcmp(a, "-h") == 0 || strcmp(a, "--help") == 0) {
            port_usage(stdout);
            exit(0);
        } else if (strcmp(a, "--channel") == 0 && v != NULL) {
            opt_p->channel = v;
            i++;
        } else if (strcmp(a, "--tick-us") == 0 && v != NULL) {
            errno = 0;
            opt_p->tick_us = strtol(v, &end, 10);
            if (errno != 0 || end == v || *end != '\0' || opt_p->tick_us < 0 || opt_p->tick_us > 10000000L) {
                fprintf(stderr, "twmr-fw-linux: --tick-us wants 0..10000000, got '%s'\n", v);
                return -1;
            }
            i++;
        } else if (strcmp(a, "--clock") == 0 && v != NULL) {
            if (strcmp(v, "wall") == 0) {
                opt_p->clock = PORT_CLOCK_WALL;
            } else if (strcmp(v, "can") == 0) {
                opt_p->clock = PORT_CLOCK_CAN;
            } else if (strcmp(v, "none") == 0) {
                opt_p->clock = PORT_CLOCK_NONE;
            } else {
                fprintf(stderr, "twmr-fw-linux: --clock wants wall, can or none, got '%s'\n", v);
                return -1;
            }
            clock_given = 1;
            i++;
        } else if (strcmp(a, "--clock-timeout-ms") == 0 && v != NULL) {
            errno = 0;
            opt_p->clock_timeout_ms = strtol(v, &end, 10);
            if (errno != 0 || end == v || *end != '\0' || opt_p->clock_timeout_ms < 0
                || opt_p->clock_timeout_ms > 3600000L) {
                fprintf(stderr, "twmr-fw-linux: --clock-timeout-ms wants 0..3600000, got '%s'\n", v);
                return -1;
            }
            i++;
        } else if (strcmp(a, "--exit-after-idle-s") == 0 && v != NULL) {
            errno = 0;
            opt_p->exit_after_idle_s = strtod(v, &end);
            if (errno != 0 || end == v || *end != '\0' || !(opt_p->exit_after_idle_s >= 0.0)) {
                fprintf(stderr, "twmr-fw-linux: --exit-after-idle-s wants seconds >= 0, got '%s'\n", v);
                return -1;
            }
            i++;
        } else {
            fprintf(stderr, "twmr-fw-linux: unknown or incomplete option '%s'\n", a);
            port_usage(stderr);
            return -1;
        }
    }
    if (opt_p->channel == NULL) {
        fprintf(stderr, "twmr-fw-linux: --channel is required\n");
        port_usage(stderr);
        return -1;
    }
    if (opt_p->tick_us == 0) {
        if (clock_given && opt_p->clock == PORT_CLOCK_WALL) {
            fprintf(stderr, "twmr-fw-linux: --clock wall needs --tick-us > 0\n");
            return -1;
        }
        if (!clock_given) {
            opt_p->clock = PORT_CLOCK_NONE; /* the old spelling of lockstep */
        }
    }
    return 0;
}

static int port_open(const char *channel)
{
    struct sockaddr_can addr;
#if BUS_PROFILE == BUS_PROFILE_ODRIVE
    struct can_filter filter[3];
#else
    struct can_filter filter[1];
#endif
    unsigned int ifindex;
    int fd = socket(PF_CAN, SOCK_RAW, CAN_RAW);
    if (fd < 0) {
        fprintf(stderr, "twmr-fw-linux: socket(PF_CAN, SOCK_RAW, CAN_RAW): %s%s\n", strerror(errno),
                errno == EAFNOSUPPORT ? " (this kernel has no SocketCAN: use hil/vm/run-in-guest.sh)" : "");
        return -1;
    }
    ifindex = if_nametoindex(channel);
    if (ifindex == 0u) {
        fprintf(stderr,
                "twmr-fw-linux: no CAN interface '%s' (%s); for a virtual one: "
                "ip link add dev %s type vcan && ip link set up %s\n",
                channel, strerror(errno), channel, channel);
        close(fd);
        return -1;
    }
    /* Only standard (EFF clear) data (RTR clear) frames of the robot's block,
     * like the STM32 port's hardware filter: the core still counts any other
     * ID of the block it does not consume. */
    filter[0].can_id = TWMR_ID_BLOCK_BASE;
    filter[0].can_mask = TWMR_ID_BLOCK_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG;
#if BUS_PROFILE == BUS_PROFILE_ODRIVE
    /* and every CANSimple message of the two axes: ID = node_id << 5 | cmd_id */
    filter[1].can_id = ODRIVE_LEFT_NODE_ID << 5;
    filter[1].can_mask = 0x7E0u | CAN_EFF_FLAG | CAN_RTR_FLAG;
    filter[2].can_id = ODRIVE_RIGHT_NODE_ID << 5;
    filter[2].can_mask = 0x7E0u | CAN_EFF_FLAG | CAN_RTR_FLAG;
#endif
    if (setsockopt(fd, SOL_CAN_RAW, CAN_RAW_FILTER, filter, sizeof(filter)) != 0) {
        fprintf(stderr, "twmr-fw-linux: CAN_RAW_FILTER: %s\n", strerror(errno));
        close(fd);
        return -1;
    }
    memset(&addr, 0, sizeof(addr));
    addr.can_family = AF_CAN;
    addr.can_ifindex = (int)ifindex;
    if (bind(fd, (struct sockaddr *)&addr, sizeof(addr)) != 0) {
        fprintf(stderr, "twmr-fw-linux: bind to %s: %s\n", channel, strerror(errno));
        close(fd);
        return -1;
    }
    return fd;
}

static int port_open_timer(long tick_us)
{
    struct itimerspec its;
    int fd;
    if (tick_us == 0) {
        return -1;
    }
    fd = timerfd_create(CLOCK_MONOTONIC, TFD_NONBLOCK | TFD_CLOEXEC);
    if (fd < 0) {
        fprintf(stderr, "twmr-fw-linux: timerfd_create: %s\n", strerror(errno));
        return -2;
    }
    its.it_interval.tv_sec = (time_t)(tick_us / 1000000L);
    its.it_interval.tv_nsec = (tick_us % 1000000L) * 1000L;
    its.it_value = its.it_interval;
    if (timerfd_settime(fd, 0, &its, NULL) != 0) {
        fprintf(stderr, "twmr-fw-linux: timerfd_settime: %s\n", strerror(errno));
        close(fd);
        return -2;
    }
    return fd;
}

static double port_now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

static int port_write(int fd, const can_frame_t *f_p)
{
    struct can_frame cf;
    int attempt;
    memset(&cf, 0, sizeof(cf));
    cf.can_id = f_p->id & CAN_SFF_MASK;
    cf.can_dlc = f_p->dlc;
    memcpy(cf.data, f_p->data, f_p->dlc);
    for (attempt = 0; attempt <= PORT_TX_RETRIES; attempt++) {
        ssize_t n = write(fd, &cf, sizeof(cf));
        if (n == (ssize_t)sizeof(cf)) {
            return 0;
        }
        if (n < 0 && errno == EINTR) {
            continue;
        }
        if (n < 0 && (errno == ENOBUFS || errno == EAGAIN)) {
            /* The interface queue is full for a moment: a real bus under
             * load, or the host not draining vcan. Back off briefly. */
            struct timespec pause = {0, PORT_TX_RETRY_NS};
            nanosleep(&pause, NULL);
            continue;
        }
        break;
    }
    return -1;
}

static void port_send_all(fw_state *fw_p, int fd, const fw_out_frames *out_p, port_stats *stats_p)
{
    unsigned i;
    for (i = 0u; i < out_p->count; i++) {
        if (port_write(fd, &out_p->frame[i]) == 0) {
            stats_p->tx_frames++;
        } else {
            fw_out_frames fault_out;
            unsigned j;
            stats_p->tx_errors++;
            fprintf(stderr, "twmr-fw-linux: write of frame 0x%03" PRIX32 " failed: %s\n", out_p->frame[i].id,
                    strerror(errno));
            /* Latch TX_FAILED and try once to tell the host; no recursion. */
            fw_on_tx_failed(fw_p, &fault_out);
            for (j = 0u; j < fault_out.count; j++) {
                if (port_write(fd, &fault_out.frame[j]) == 0) {
                    stats_p->tx_frames++;
                }
            }
            return;
        }
    }
}

/* Read every frame waiting on the socket; returns the number read, -1 on a fatal error. */
static int port_drain(fw_state *fw_p, int fd, port_stats *stats_p)
{
    int n_read = 0;
    for (;;) {
        struct can_frame cf;
        can_frame_t f;
        fw_out_frames out;
        ssize_t n = recv(fd, &cf, sizeof(cf), MSG_DONTWAIT);
        if (n < 0) {
            if (errno == EAGAIN || errno == EWOULDBLOCK) {
                return n_read;
            }
            if (errno == EINTR) {
                return n_read;
            }
            fprintf(stderr, "twmr-fw-linux: recv: %s\n", strerror(errno));
            return -1;
        }
        if (n != (ssize_t)sizeof(cf)) {
            continue; /* not a classic CAN frame (CAN FD is off on this socket) */
        }
        stats_p->rx_frames++;
        n_read++;
        f.flags = 0u;
        if ((cf.can_id & CAN_EFF_FLAG) != 0u) {
            f.flags = (uint8_t)(f.flags | CAN_FRAME_FLAG_EXT);
            f.id = cf.can_id & CAN_EFF_MASK;
        } else {
            f.id = cf.can_id & CAN_SFF_MASK;
        }
        if ((cf.can_id & CAN_RTR_FLAG) != 0u) {
            f.flags = (uint8_t)(f.flags | CAN_FRAME_FLAG_RTR);
        }
        /* The core sees the DLC as received (a wrong one is counted there). */
        f.dlc = cf.can_dlc;
        memset(f.data, 0, sizeof(f.data));
        memcpy(f.data, cf.data, cf.can_dlc < CAN_FRAME_DATA_MAX ? cf.can_dlc : CAN_FRAME_DATA_MAX);
        fw_on_frame(fw_p, &f, &out);
        port_send_all(fw_p, fd, &out, stats_p);
    }
}

int main(int argc, char **argv)
{
    port_options opt;
    port_stats stats;
    static fw_state fw; /* static: the state lives for the whole run, off the stack */
    struct sigaction sa;
    sigset_t block, orig;
    struct pollfd pfd[2];
    int can_fd, timer_fd;
    int rc = 0;
    double last_rx_s;
    double clock_ref_s; /* --clock can: last valid SimClock, or entry into RUN (wall) */
    uint32_t clock_frames_seen = 0u;
    fw_mode_t mode_seen = FW_MODE_IDLE;

    if (port_parse(argc, argv, &opt) != 0) {
        return 2;
    }
    memset(&stats, 0, sizeof(stats));

    /* SIGINT/SIGTERM are blocked except inside ppoll(), so a signal can
     * never slip in between the stop check and the wait. */
    memset(&sa, 0, sizeof(sa));
    sa.sa_handler = port_on_signal;
    sigemptyset(&sa.sa_mask);
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);
    sigemptyset(&block);
    sigaddset(&block, SIGINT);
    sigaddset(&block, SIGTERM);
    sigprocmask(SIG_BLOCK, &block, &orig);
    sigdelset(&orig, SIGINT);
    sigdelset(&orig, SIGTERM);

    can_fd = port_open(opt.channel);
    if (can_fd < 0) {
        return 1;
    }
    timer_fd = port_open_timer(opt.clock == PORT_CLOCK_WALL ? opt.tick_us : 0L);
    if (timer_fd == -2) {
        close(can_fd);
        return 1;
    }
    fw_init(&fw, &OISMC_CONFIG);
    if (opt.clock == PORT_CLOCK_CAN) {
        fw_set_clock(&fw, FW_CLOCK_CAN);
    }

    printf("ready\n");
    fflush(stdout);
    {
        fw_out_frames boot; /* FwIdentity: the host refuses another protocol version or design */
        fw_on_boot(&fw, &boot);
        port_send_all(&fw, can_fd, &boot, &stats);
    }
    if (opt.clock == PORT_CLOCK_CAN) {
        fprintf(stderr, "twmr-fw-linux: on %s, clock can (timeout %ld ms), ids 0x%03X/0x%03X\n", opt.channel,
                opt.clock_timeout_ms, (unsigned)TWMR_ID_BLOCK_BASE, (unsigned)TWMR_ID_BLOCK_MASK);
    } else {
        fprintf(stderr, "twmr-fw-linux: on %s, tick %ld us, ids 0x%03X/0x%03X\n", opt.channel,
                opt.clock == PORT_CLOCK_WALL ? opt.tick_us : 0L, (unsigned)TWMR_ID_BLOCK_BASE,
                (unsigned)TWMR_ID_BLOCK_MASK);
    }

    last_rx_s = port_now_s();
    clock_ref_s = last_rx_s;
    pfd[0].fd = can_fd;
    pfd[0].events = POLLIN;
    pfd[1].fd = timer_fd;
    pfd[1].events = POLLIN;
    while (port_stop_signal == 0) {
        struct timespec timeout;
        struct timespec *timeout_p = NULL;
        double wait_s = -1.0; /* < 0: no timeout */
        int n;
        if (opt.exit_after_idle_s > 0.0) {
            double left = last_rx_s + opt.exit_after_idle_s - port_now_s();
            if (left <= 0.0) {
                fprintf(stderr, "twmr-fw-linux: no frame for %.3g s: exiting\n", opt.exit_after_idle_s);
                break;
            }
            wait_s = left;
        }
        /* The CAN clock's backstop: in RUN, the simulator must keep time. */
        if (opt.clock == PORT_CLOCK_CAN && opt.clock_timeout_ms > 0 && fw_mode(&fw) == FW_MODE_RUN) {
            double left = clock_ref_s + (double)opt.clock_timeout_ms * 1e-3 - port_now_s();
            if (left <= 0.0) {
                fw_out_frames out;
                stats.clock_lost++;
                fprintf(stderr, "twmr-fw-linux: no SimClock for %ld ms in RUN: FAULT CLOCK_LOST\n",
                        opt.clock_timeout_ms);
                fw_on_clock_lost(&fw, &out);
                port_send_all(&fw, can_fd, &out, &stats);
                mode_seen = fw_mode(&fw);
                continue;
            }
            if (wait_s < 0.0 || left < wait_s) {
                wait_s = left;
            }
        }
        if (wait_s >= 0.0) {
            timeout.tv_sec = (time_t)wait_s;
            timeout.tv_nsec = (long)((wait_s - (double)timeout.tv_sec) * 1e9);
            timeout_p = &timeout;
        }
        n = ppoll(pfd, timer_fd >= 0 ? 2u : 1u, timeout_p, &orig);
        if (n < 0) {
            if (errno == EINTR) {
                continue;
            }
            fprintf(stderr, "twmr-fw-linux: ppoll: %s\n", strerror(errno));
            rc = 1;
            break;
        }
        /* Frames first: a set that arrived in this period counts for it
         * before the tick looks at the watchdog. */
        if ((pfd[0].revents & (POLLIN | POLLERR)) != 0) {
            int got = port_drain(&fw, can_fd, &stats);
            if (got < 0) {
                rc = 1;
                break;
            }
            if (got > 0) {
                last_rx_s = port_now_s();
                if (fw_clock_frames(&fw) != clock_frames_seen
                    || (fw_mode(&fw) == FW_MODE_RUN && mode_seen != FW_MODE_RUN)) {
                    clock_frames_seen = fw_clock_frames(&fw);
                    clock_ref_s = last_rx_s;
                }
                mode_seen = fw_mode(&fw);
            }
        }
        if (timer_fd >= 0 && (pfd[1].revents & POLLIN) != 0) {
            uint64_t expirations = 0u;
            if (read(timer_fd, &expirations, sizeof(expirations)) == (ssize_t)sizeof(expirations) && expirations > 0u) {
                fw_out_frames out;
                /* Periods this process slept through (it was not scheduled)
                 * are not the host's silence: one tick per wake-up. */
                stats.ticks++;
                stats.ticks_late += expirations - 1u;
                fw_on_tick(&fw, &out);
                port_send_all(&fw, can_fd, &out, &stats);
            }
        }
    }
    if (port_stop_signal != 0) {
        fprintf(stderr, "twmr-fw-linux: signal %d: exiting\n", (int)port_stop_signal);
    }
    fprintf(stderr,
            "twmr-fw-linux: rx %" PRIu64 " tx %" PRIu64 " tx_errors %" PRIu64 " ticks %" PRIu64 " late %" PRIu64
            " steps %" PRIu32 " mode %d fault %d rejects id %" PRIu32 " dlc %" PRIu32 " crc %" PRIu32
            " repeated %" PRIu32 " skipped %" PRIu32 " range %" PRIu32 " clock_frames %" PRIu32 " clock_lost %" PRIu64
            " lost_frames %" PRIu32 "\n",
            stats.rx_frames, stats.tx_frames, stats.tx_errors, stats.ticks, stats.ticks_late, fw_steps_done(&fw),
            (int)fw_mode(&fw), (int)fw_fault(&fw), fw_rejects(&fw, PROTO_REJ_WRONG_ID),
            fw_rejects(&fw, PROTO_REJ_WRONG_DLC), fw_rejects(&fw, PROTO_REJ_BAD_CRC),
            fw_rejects(&fw, PROTO_REJ_REPEATED_COUNTER), fw_rejects(&fw, PROTO_REJ_SKIPPED_COUNTER),
            fw_rejects(&fw, PROTO_REJ_OUT_OF_RANGE), fw_clock_frames(&fw), stats.clock_lost, fw_lost_frames(&fw));
    if (timer_fd >= 0) {
        close(timer_fd);
    }
    close(can_fd);
    return rc;
}
