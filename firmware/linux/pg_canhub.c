#define _GNU_SOURCE
#include "pg_canhub.h"

#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <time.h>
#include <unistd.h>

/* canhub.py: PROTOCOL_VERSION, the datagram kinds, FRAME "<BBBxdI" + data,
 * HELLO "<BBBxII" + name, WELCOME "<BBxxI", FILTERS "<BxH" + n x FILTER "<IIb3x" */
#define HUB_VERSION 1u
#define K_FRAME 'F'
#define K_HELLO 'H'
#define K_WELCOME 'W'
#define K_READY 'R'
#define K_REFUSE 'X'
#define K_FILTERS 'S'
#define K_BYE 'B'
#define FRAME_HDR 16u
#define F_EXT 1u
#define F_RTR 2u
#define F_ERR 4u
#define F_UNSUPPORTED 0xF8u /* FD, BRS, ESI, echo, unknown: never sent to a board */
#define RCVBUF_BYTES (1u << 20)
#define RETRY_NS 100000000ull /* a lost hub is looked for again this often */
#define REGISTER_MS 50        /* ... each time waiting this long for it */

static char hub_path[sizeof(((struct sockaddr_un *)0)->sun_path)];
static int hub_dead;
static uint64_t last_try;

static uint64_t mono_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000000ull + (uint64_t)ts.tv_nsec;
}

static void put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

static uint32_t get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

/* Until `fd` is readable or the monotonic deadline `end` [ns] passes (-1, ETIMEDOUT). */
static int wait_readable(int fd, uint64_t end)
{
    struct pollfd p = {fd, POLLIN, 0};
    uint64_t now = mono_ns();
    if (now >= end) {
        errno = ETIMEDOUT;
        return -1;
    }
    (void)poll(&p, 1, (int)((end - now) / 1000000ull) + 1);
    return 0;
}

/* One registration (HELLO -> WELCOME, connect, FILTERS -> READY) on a new socket; the
 * socket, or -1 with errno set. */
static int hub_register(int timeout_ms)
{
    struct sockaddr_un hub, from;
    socklen_t fromlen;
    sa_family_t autobind = AF_UNIX;
    uint8_t buf[256];
    static const char name[] = "proxgate-board";
    int sndbuf = (int)RCVBUF_BYTES;
    uint64_t end = mono_ns() + (uint64_t)timeout_ms * 1000000ull;
    ssize_t n;
    int e, fd = socket(AF_UNIX, SOCK_DGRAM | SOCK_CLOEXEC | SOCK_NONBLOCK, 0);
    if (fd < 0) {
        return -1;
    }
    memset(&hub, 0, sizeof hub);
    hub.sun_family = AF_UNIX;
    memcpy(hub.sun_path, hub_path, sizeof hub.sun_path);
    /* an unnamed (autobound, abstract) address the hub can answer to */
    if (bind(fd, (struct sockaddr *)&autobind, sizeof autobind) < 0) {
        goto fail;
    }
    (void)setsockopt(fd, SOL_SOCKET, SO_SNDBUF, &sndbuf, sizeof sndbuf);
    buf[0] = K_HELLO;
    buf[1] = HUB_VERSION;
    buf[2] = 0; /* options: not our own frames */
    buf[3] = 0;
    put_u32(buf + 4, (uint32_t)getpid());
    put_u32(buf + 8, RCVBUF_BYTES); /* frames that may wait for us: the hub's SO_SNDBUF */
    memcpy(buf + 12, name, sizeof name - 1);
    if (sendto(fd, buf, 12 + sizeof name - 1, 0, (struct sockaddr *)&hub,
               (socklen_t)(offsetof(struct sockaddr_un, sun_path) + strlen(hub.sun_path) + 1))
        < 0) {
        goto fail;
    }
    for (;;) { /* the WELCOME comes from the hub's own socket for this client */
        if (wait_readable(fd, end) < 0) goto fail;
        fromlen = sizeof from;
        n = recvfrom(fd, buf, sizeof buf, 0, (struct sockaddr *)&from, &fromlen);
        if (n < 0) {
            if (errno == EAGAIN || errno == EINTR) continue;
            goto fail;
        }
        if (n >= 1 && buf[0] == K_REFUSE) {
            fprintf(stderr, "proxgate-board: the can-hub refused: %.*s\n", (int)(n - 1),
                    (const char *)buf + 1);
            errno = ECONNREFUSED;
            goto fail;
        }
        if (n == 8 && buf[0] == K_WELCOME) break;
    }
    if (connect(fd, (struct sockaddr *)&from, fromlen) < 0) {
        goto fail;
    }
    /* one filter: the command frames, PG_ID_COMMAND_BASE + board (standard ids), as the
     * kernel filter of pg_socketcan.c */
    memset(buf, 0, 16);
    buf[0] = K_FILTERS;
    buf[2] = 1;
    put_u32(buf + 4, PG_ID_COMMAND_BASE);
    put_u32(buf + 8, 0x7F0u);
    buf[12] = 0; /* standard ids only */
    if (send(fd, buf, 16, 0) < 0) {
        goto fail;
    }
    for (;;) { /* from READY on every frame sent on the bus reaches us */
        if (wait_readable(fd, end) < 0) goto fail;
        n = recv(fd, buf, sizeof buf, 0);
        if (n < 0) {
            if (errno == EAGAIN || errno == EINTR) continue;
            goto fail;
        }
        if (n == 1 && buf[0] == K_READY) break;
        /* a frame before READY is dropped: a command is resent until acknowledged */
    }
    return fd;
fail:
    e = errno;
    close(fd);
    errno = e;
    return -1;
}

int pg_canhub_open(const char *path, int timeout_ms)
{
    uint64_t end = mono_ns() + (uint64_t)timeout_ms * 1000000ull;
    if (strlen(path) >= sizeof hub_path) {
        errno = ENAMETOOLONG;
        return -1;
    }
    strcpy(hub_path, path);
    for (;;) { /* the hub may still be starting: try until the time is up */
        int fd = hub_register(REGISTER_MS * 4);
        if (fd >= 0 || errno == ECONNREFUSED || mono_ns() >= end) {
            if (fd < 0 && errno == ENOENT) errno = ETIMEDOUT;
            return fd;
        }
        if (errno != ETIMEDOUT && errno != ENOENT && errno != ECONNREFUSED) {
            return -1;
        }
        {
            struct timespec ts = {0, 50000000L};
            nanosleep(&ts, 0);
        }
    }
}

/* The hub went away (killed, or BYE on its way out): register again on the same fd
 * number, so that the shell's descriptor stays valid. At most every RETRY_NS. */
static void hub_reconnect(int fd)
{
    int nfd;
    uint64_t now = mono_ns();
    hub_dead = 1;
    if (now - last_try < RETRY_NS) return;
    last_try = now;
    nfd = hub_register(REGISTER_MS);
    if (nfd < 0) return;
    if (dup3(nfd, fd, O_CLOEXEC) < 0) {
        close(nfd);
        return;
    }
    close(nfd);
    hub_dead = 0;
    fprintf(stderr, "proxgate-board: registered again with the can-hub %s\n", hub_path);
}

int pg_canhub_send(int fd, const pg_can_frame_t *f)
{
    uint8_t buf[FRAME_HDR + 8];
    unsigned dlc = f->dlc > 8 ? 8u : f->dlc;
    if (hub_dead) {
        hub_reconnect(fd);
        if (hub_dead) return -1;
    }
    memset(buf, 0, FRAME_HDR);
    buf[0] = K_FRAME;
    buf[1] = 0; /* a board sends standard data frames only */
    buf[2] = (uint8_t)dlc;
    /* bytes 4..11: the timestamp, set by the hub on reception (0.0 here) */
    put_u32(buf + 12, f->id & 0x7FFu);
    memcpy(buf + FRAME_HDR, f->data, dlc);
    if (send(fd, buf, FRAME_HDR + dlc, MSG_DONTWAIT) == (ssize_t)(FRAME_HDR + dlc)) {
        return 0;
    }
    if (errno == ECONNREFUSED || errno == ENOTCONN || errno == ECONNRESET) {
        hub_reconnect(fd);
    }
    return -1;
}

int pg_canhub_recv(int fd, pg_can_frame_t *f)
{
    uint8_t buf[512];
    for (;;) {
        ssize_t n;
        if (hub_dead) {
            hub_reconnect(fd);
            if (hub_dead) return 0;
        }
        n = recv(fd, buf, sizeof buf, MSG_DONTWAIT);
        if (n < 0) {
            if (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR) return 0;
            if (errno == ECONNREFUSED || errno == ENOTCONN || errno == ECONNRESET) {
                hub_reconnect(fd);
                return 0;
            }
            return -1;
        }
        if (n == 1 && buf[0] == K_BYE) { /* the hub is going away */
            hub_reconnect(fd);
            return 0;
        }
        if (n < (ssize_t)FRAME_HDR || buf[0] != K_FRAME || (buf[1] & F_UNSUPPORTED)
            || buf[2] > 8 || (size_t)n != FRAME_HDR + ((buf[1] & F_RTR) ? 0u : buf[2])) {
            continue; /* WELCOME/READY late, or not a classic CAN frame: not for a board */
        }
        memset(f, 0, sizeof *f);
        f->flags = (uint8_t)(((buf[1] & F_EXT) ? PG_CAN_EXT : 0u)
                             | ((buf[1] & F_RTR) ? PG_CAN_RTR : 0u)
                             | ((buf[1] & F_ERR) ? PG_CAN_ERR : 0u));
        f->id = get_u32(buf + 12);
        f->dlc = buf[2];
        if (!(buf[1] & F_RTR)) memcpy(f->data, buf + FRAME_HDR, f->dlc);
        return 1;
    }
}

void pg_canhub_close(int fd)
{
    uint8_t bye = K_BYE;
    if (!hub_dead) (void)send(fd, &bye, 1, MSG_DONTWAIT);
    close(fd);
}
