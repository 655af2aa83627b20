/* canserver: one SocketCAN interface served over TCP in socketcand's raw mode, for python-can's
 * `socketcand` interface (can.interfaces.socketcand) on another machine.
 *
 *   canserver [--bind ADDR] [--port PORT] [--once] [--serial NAME]... [--serial-tx NAME]...
 *
 * Why it exists: the vcan bus lives in a guest kernel (this machine's kernel has no CAN), and Python
 * runs 8-10x slower there under TCG; with this server the HIL loop runs on the host and only the bus
 * and the firmware stay in the guest. socketcand itself (linux-can/socketcand) is the tool for this,
 * but neither Debian bookworm nor PyPI packages it, so this is the subset python-can's client speaks:
 *
 *   server: < hi >                    client: < open CHANNEL >     server: < ok >
 *   client: < rawmode >               server: < ok >
 *   then    client: < send ID LEN B0 B1 ... >   (hex; ID of 3 digits standard, 8 extended)
 *           server: < frame ID SECS.USECS DATA >  for every frame received on CHANNEL
 *
 * Up to 8 clients at once (the HIL loop's fault layer opens a second one for the frames it forges),
 * each with its own raw CAN socket, so each receives the others' frames but not its own, as local
 * SocketCAN sockets do; --once exits when the last client has left. A malformed command gets `< error ... >` and is
 * skipped; the connection stays up.
 *
 * --serial NAME serves the same protocol on the virtio-serial port NAME (QEMU's virtserialport, whose host side
 * is a TCP socket QEMU listens on): the guest's TCP/IP stack and QEMU's user-mode network are then off the
 * path, a third of the guest's time per HIL step under TCG (perf, December 2026). A port is one client slot
 * for good: the host connects (greeted with `< hi >`), leaves (its CAN socket closed), connects again. With
 * --serial and no --port there is no TCP listener. --serial-tx NAME: the same, for a client that only sends
 * (a fault injector's forging node): it is given no bus frames, which would cost the guest a write to a port
 * nobody reads for every frame on the bus.
 */
#define _GNU_SOURCE
#include <arpa/inet.h>
#include <dirent.h>
#include <errno.h>
#include <fcntl.h>
#include <linux/can.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <sys/time.h>
#include <unistd.h>

enum {
    CMD_MAX = 256,
    BUF_MAX = 8192,
    OUT_MAX = 65536,
    MAX_CLIENTS = 8
};

static int send_all(int fd, const char *s, size_t n)
{
    while (n > 0) {
        ssize_t w = send(fd, s, n, MSG_NOSIGNAL);
        if (w < 0) {
            if (errno == EINTR)
                continue;
            return -1;
        }
        s += w;
        n -= (size_t)w;
    }
    return 0;
}

static int say(int fd, const char *s)
{
    return send_all(fd, s, strlen(s));
}

static int open_can(const char *name)
{
    if (strlen(name) >= IFNAMSIZ)
        return -1;
    int s = socket(PF_CAN, SOCK_RAW, CAN_RAW);
    if (s < 0)
        return -1;
    struct ifreq ifr;
    memset(&ifr, 0, sizeof ifr);
    memcpy(ifr.ifr_name, name, strlen(name));
    struct sockaddr_can addr;
    memset(&addr, 0, sizeof addr);
    addr.can_family = AF_CAN;
    if (ioctl(s, SIOCGIFINDEX, &ifr) < 0)
        goto fail;
    addr.can_ifindex = ifr.ifr_ifindex;
    if (bind(s, (struct sockaddr *)&addr, sizeof addr) < 0)
        goto fail;
    return s;
fail:
    close(s);
    return -1;
}

/* One frame as `< frame ID SECS.USECS DATA >` (ID: 3 hex digits standard, 8 extended) into out; its length. */
static size_t format_frame(char *out, size_t cap, const struct can_frame *f)
{
    struct timeval tv;
    gettimeofday(&tv, NULL);
    int n;
    if (f->can_id & CAN_EFF_FLAG)
        n = snprintf(out, cap, "< frame %08X %lld.%06ld ", f->can_id & CAN_EFF_MASK, (long long)tv.tv_sec,
                     (long)tv.tv_usec);
    else
        n = snprintf(out, cap, "< frame %03X %lld.%06ld ", f->can_id & CAN_SFF_MASK, (long long)tv.tv_sec,
                     (long)tv.tv_usec);
    if (n < 0 || (size_t)n + 20 > cap)
        return 0;
    size_t len = (size_t)n;
    unsigned dlc = f->len > 8 ? 8u : f->len;
    static const char hex[] = "0123456789ABCDEF";
    for (unsigned i = 0; i < dlc; i++) {
        out[len++] = hex[f->data[i] >> 4];
        out[len++] = hex[f->data[i] & 0xF];
    }
    memcpy(out + len, " >", 2);
    return len + 2;
}

/* `send ID LEN B0 ...` (the text between "< " and " >") onto the bus; 0 on success. */
static int send_command(int can, const char *args)
{
    char id_s[16];
    unsigned len;
    int used = 0;
    if (sscanf(args, "%15s %x%n", id_s, &len, &used) != 2 || len > 8)
        return -1;
    size_t id_digits = strlen(id_s);
    char *end;
    unsigned long id = strtoul(id_s, &end, 16);
    if (*end != '\0' || (id_digits != 3 && id_digits != 8))
        return -1;
    struct can_frame f;
    memset(&f, 0, sizeof f);
    if (id_digits == 8) {
        if (id > CAN_EFF_MASK)
            return -1;
        f.can_id = (canid_t)id | CAN_EFF_FLAG;
    } else {
        if (id > CAN_SFF_MASK)
            return -1;
        f.can_id = (canid_t)id;
    }
    f.len = (__u8)len;
    const char *p = args + used;
    for (unsigned i = 0; i < len; i++) {
        unsigned b;
        int k = 0;
        if (sscanf(p, "%x%n", &b, &k) != 1 || b > 0xFF)
            return -1;
        f.data[i] = (__u8)b;
        p += k;
    }
    while (*p == ' ')
        p++;
    if (*p != '\0')
        return -1;
    ssize_t w = write(can, &f, sizeof f);
    return w == (ssize_t)sizeof f ? 0 : -1;
}

/* How often a virtio port nobody is connected to is looked at (its poll says only POLLHUP until then). */
enum {
    PORT_LOOK_MS = 20
};

/* A virtio port's host side: not connected, connected (greeted), or failed (its input ignored until it leaves). */
enum port_state {
    PORT_WAIT,
    PORT_LIVE,
    PORT_FAILED
};

/* One client: its TCP connection or virtio port, its own raw CAN socket once opened, its unparsed input. */
struct client {
    int fd; /* the TCP connection or the port's device; -1: a free TCP slot */
    int is_port;
    int tx_only; /* --serial-tx: its CAN socket receives nothing */
    enum port_state port;
    int can;
    int raw;
    size_t have;    /* bytes of buf not yet parsed */
    size_t pending; /* bytes of out not yet sent */
    char buf[BUF_MAX];
    char out[OUT_MAX];
};

static struct client clients[MAX_CLIENTS];

static void reset(struct client *c)
{
    c->can = -1;
    c->raw = 0;
    c->have = c->pending = 0;
}

/* The end of a client: its connection closed; a port stays open for the next host connection (and ignores
 * what the host still sends until it leaves). */
static void drop(struct client *c)
{
    if (c->can >= 0)
        close(c->can);
    c->can = -1;
    if (c->is_port) {
        c->port = c->port == PORT_LIVE ? PORT_FAILED : c->port;
        return;
    }
    close(c->fd);
    c->fd = -1;
}

/* Write or read a client's connection (a socket: send/recv, so a peer gone is EPIPE, never SIGPIPE). */
static ssize_t put(struct client *c, const char *s, size_t n)
{
    return c->is_port ? write(c->fd, s, n) : send(c->fd, s, n, MSG_NOSIGNAL | MSG_DONTWAIT);
}

static ssize_t get(struct client *c, char *s, size_t n)
{
    return c->is_port ? read(c->fd, s, n) : recv(c->fd, s, n, 0);
}

/* Send what the socket takes now of c's queued frames (non-blocking); -1 when the connection is gone. */
static int flush(struct client *c)
{
    while (c->pending > 0) {
        ssize_t w = put(c, c->out, c->pending);
        if (w < 0)
            return (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR) ? 0 : -1;
        memmove(c->out, c->out + w, c->pending - (size_t)w);
        c->pending -= (size_t)w;
    }
    return 0;
}

/* A frame from the bus for c: queued whole, or dropped whole when c does not read (a full receive
 * queue drops frames on a CAN socket too); a client that stalls never stalls the others. */
static void queue_frame(struct client *c, const struct can_frame *f)
{
    char line[96];
    size_t n = format_frame(line, sizeof line, f);
    if (n == 0 || c->pending + n > sizeof c->out)
        return;
    memcpy(c->out + c->pending, line, n);
    c->pending += n;
}

/* A reply to c's command, in order with the frames queued before it. */
static int reply(struct client *c, const char *text)
{
    size_t n = strlen(text);
    if (c->pending + n > sizeof c->out)
        return -1; /* a client that sends commands and never reads */
    memcpy(c->out + c->pending, text, n);
    c->pending += n;
    return flush(c);
}

/* Run every complete `< ... >` command in c's buffer; -1 when the connection must end. */
static int commands(struct client *c)
{
    c->buf[c->have] = '\0';
    char *start = c->buf;
    for (;;) {
        char *lt = strchr(start, '<');
        if (lt == NULL) {
            start = c->buf + c->have;
            break;
        }
        char *gt = strchr(lt, '>');
        if (gt == NULL) {
            start = lt;
            break;
        }
        *gt = '\0';
        char *cmd = lt + 1;
        while (*cmd == ' ')
            cmd++;
        for (char *e = gt - 1; e >= cmd && *e == ' '; e--)
            *e = '\0';
        int rc = 0;
        if (strncmp(cmd, "open ", 5) == 0 && c->can < 0) {
            c->can = open_can(cmd + 5);
            if (c->can >= 0 && c->tx_only)
                setsockopt(c->can, SOL_CAN_RAW, CAN_RAW_FILTER, NULL, 0); /* no filter: no frame */
            rc = reply(c, c->can >= 0 ? "< ok >" : "< error could not open bus >");
        } else if (strcmp(cmd, "rawmode") == 0 && c->can >= 0) {
            c->raw = 1;
            rc = reply(c, "< ok >");
        } else if (strncmp(cmd, "send ", 5) == 0 && c->can >= 0) {
            if (send_command(c->can, cmd + 5) != 0)
                rc = reply(c, "< error bad send >");
        } else {
            rc = reply(c, "< error unknown command >");
        }
        if (rc < 0)
            return -1;
        start = gt + 1;
    }
    size_t rest = (size_t)(c->buf + c->have - start);
    if (rest >= CMD_MAX)
        rest = 0; /* a command longer than any valid one: drop it */
    memmove(c->buf, start, rest);
    c->have = rest;
    return 0;
}

/* A port whose host side left: its CAN socket closed; it waits for the next connection. */
static void port_hangup(struct client *c)
{
    if (c->can >= 0)
        close(c->can);
    reset(c);
    c->port = PORT_WAIT;
}

/* A port not (yet) live: is its host side there now? A new connection is greeted (what an earlier one left
 * unread is dropped first); a failed one is drained until it leaves. 1 when it is live now. */
static int port_look(struct client *c)
{
    struct pollfd p = {c->fd, POLLOUT, 0};
    if (poll(&p, 1, 0) < 0 || (p.revents & POLLHUP)) {
        if (c->port != PORT_WAIT)
            port_hangup(c);
        return 0;
    }
    char sink[512];
    while (read(c->fd, sink, sizeof sink) > 0)
        ;
    if (c->port == PORT_FAILED)
        return 0;
    reset(c);
    c->port = PORT_LIVE;
    if (reply(c, "< hi >") < 0)
        drop(c);
    return c->port == PORT_LIVE;
}

/* Serve the listening socket (if any) and every client until --once's client leaves (or forever). */
static int serve(int listener, int once)
{
    int served = 0;
    for (;;) {
        struct pollfd fds[1 + 2 * MAX_CLIENTS];
        struct client *owner[1 + 2 * MAX_CLIENTS];
        nfds_t n = 0;
        fds[n] = (struct pollfd){listener, POLLIN, 0}; /* poll skips a negative fd: no listener */
        owner[n++] = NULL;
        int live = 0, looking = 0;
        for (size_t i = 0; i < MAX_CLIENTS; i++) {
            struct client *c = &clients[i];
            if (c->fd < 0)
                continue;
            if (c->is_port && c->port != PORT_LIVE && !port_look(c)) {
                looking = 1;
                continue;
            }
            live += !c->is_port;
            fds[n] = (struct pollfd){c->fd, (short)(POLLIN | (c->pending > 0 ? POLLOUT : 0)), 0};
            owner[n++] = c;
            if (c->can >= 0 && c->raw && !c->tx_only) {
                fds[n] = (struct pollfd){c->can, POLLIN, 0};
                owner[n++] = c;
            }
        }
        if (once && served && live == 0)
            return 0;
        if (poll(fds, n, looking ? PORT_LOOK_MS : -1) < 0) {
            if (errno == EINTR)
                continue;
            return 1;
        }
        for (nfds_t k = 1; k < n; k++) {
            struct client *c = owner[k];
            if (c->fd < 0 || (c->is_port && c->port != PORT_LIVE))
                continue;
            if (fds[k].fd == c->can) {
                struct can_frame f;
                if (!(fds[k].revents & POLLIN))
                    continue;
                /* Every frame waiting, then one send: the firmware's frames of a tick in one TCP segment. */
                while (recv(c->can, &f, sizeof f, MSG_DONTWAIT) == (ssize_t)sizeof f)
                    if (!(f.can_id & (CAN_ERR_FLAG | CAN_RTR_FLAG)))
                        queue_frame(c, &f);
                if (flush(c) < 0)
                    drop(c);
                continue;
            }
            if (c->is_port && (fds[k].revents & POLLHUP)) {
                port_hangup(c);
                continue;
            }
            if ((fds[k].revents & POLLOUT) && flush(c) < 0) {
                drop(c);
                continue;
            }
            if (!(fds[k].revents & (POLLIN | POLLHUP | POLLERR)))
                continue;
            ssize_t r = get(c, c->buf + c->have, sizeof c->buf - 1 - c->have);
            if (r < 0 && c->is_port && (errno == EAGAIN || errno == EINTR))
                continue;
            if (r == 0 && c->is_port) {
                port_hangup(c);
                continue;
            }
            if (r <= 0) {
                drop(c);
                continue;
            }
            /* The parser works on C strings: a NUL byte becomes a character no command has. */
            for (size_t i = c->have; i < c->have + (size_t)r; i++)
                if (c->buf[i] == '\0')
                    c->buf[i] = '?';
            c->have += (size_t)r;
            if (commands(c) < 0)
                drop(c);
        }
        if (listener >= 0 && (fds[0].revents & POLLIN)) {
            int t = accept(listener, NULL, NULL);
            if (t < 0)
                continue;
            struct client *slot = NULL;
            for (size_t i = 0; i < MAX_CLIENTS && slot == NULL; i++)
                if (clients[i].fd < 0)
                    slot = &clients[i];
            if (slot == NULL) {
                (void)say(t, "< error too many clients >");
                close(t);
                continue;
            }
            int one = 1;
            setsockopt(t, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
            slot->fd = t;
            reset(slot);
            served = 1;
            if (reply(slot, "< hi >") < 0)
                drop(slot);
        }
    }
}

/* The device of the virtio-serial port called name (/sys/class/virtio-ports/vportNpM/name), opened; -1 if none. */
static int open_port(const char *name)
{
    DIR *d = opendir("/sys/class/virtio-ports");
    if (d == NULL)
        return -1;
    int fd = -1;
    struct dirent *e;
    while (fd < 0 && (e = readdir(d)) != NULL) {
        if (e->d_name[0] == '.' || strlen(e->d_name) > 64)
            continue;
        char path[128], got[128];
        snprintf(path, sizeof path, "/sys/class/virtio-ports/%s/name", e->d_name);
        FILE *f = fopen(path, "r");
        if (f == NULL)
            continue;
        int ok = fgets(got, sizeof got, f) != NULL;
        fclose(f);
        got[strcspn(got, "\n")] = '\0';
        if (ok && strcmp(got, name) == 0) {
            snprintf(path, sizeof path, "/dev/%s", e->d_name);
            fd = open(path, O_RDWR | O_NONBLOCK | O_CLOEXEC);
        }
    }
    closedir(d);
    return fd;
}

int main(int argc, char **argv)
{
    const char *bind_addr = "0.0.0.0";
    long port = 29536; /* socketcand's default */
    int once = 0, port_given = 0;
    size_t nports = 0;
    for (size_t i = 0; i < MAX_CLIENTS; i++)
        clients[i].fd = clients[i].can = -1;
    for (int i = 1; i < argc; i++) {
        if (strcmp(argv[i], "--bind") == 0 && i + 1 < argc) {
            bind_addr = argv[++i];
        } else if (strcmp(argv[i], "--port") == 0 && i + 1 < argc) {
            char *end;
            port = strtol(argv[++i], &end, 10);
            port_given = 1;
            if (*end != '\0' || port < 1 || port > 65535) {
                fprintf(stderr, "canserver: --port wants 1-65535, got '%s'\n", argv[i]);
                return 2;
            }
        } else if (strcmp(argv[i], "--once") == 0) {
            once = 1;
        } else if ((strcmp(argv[i], "--serial") == 0 || strcmp(argv[i], "--serial-tx") == 0) && i + 1 < argc) {
            int tx_only = strcmp(argv[i], "--serial-tx") == 0;
            const char *name = argv[++i];
            if (nports == MAX_CLIENTS - 1) {
                fprintf(stderr, "canserver: at most %d serial ports\n", MAX_CLIENTS - 1);
                return 2;
            }
            int fd = open_port(name);
            if (fd < 0) {
                fprintf(stderr, "canserver: no virtio-serial port named '%s' (is virtio_console loaded?)\n", name);
                return 1;
            }
            struct client *c = &clients[nports++];
            c->fd = fd;
            c->is_port = 1;
            c->tx_only = tx_only;
            c->port = PORT_WAIT;
            reset(c);
        } else {
            fprintf(stderr, "usage: canserver [--bind ADDR] [--port PORT] [--once] [--serial NAME]... "
                            "[--serial-tx NAME]...\n");
            return 2;
        }
    }
    int s = -1;
    if (port_given || nports == 0) {
        int one = 1;
        s = socket(AF_INET, SOCK_STREAM, 0);
        struct sockaddr_in a;
        memset(&a, 0, sizeof a);
        a.sin_family = AF_INET;
        a.sin_port = htons((uint16_t)port);
        if (s < 0 || inet_pton(AF_INET, bind_addr, &a.sin_addr) != 1) {
            fprintf(stderr, "canserver: bad --bind address '%s'\n", bind_addr);
            return 2;
        }
        setsockopt(s, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
        if (bind(s, (struct sockaddr *)&a, sizeof a) < 0 || listen(s, 1) < 0) {
            fprintf(stderr, "canserver: cannot listen on %s:%ld: %s\n", bind_addr, port, strerror(errno));
            return 1;
        }
    }
    printf("ready\n");
    fflush(stdout);
    return serve(s, once);
}
