/* Linux HAL: a client of `proxgate can-hub` (proxgate/canhub.py), the AF_UNIX datagram
 * bus that joins a host's processes where the kernel has no CAN. Same calls as
 * pg_socketcan.h, so the shell picks one at start-up. The wire format and the registration
 * (HELLO, WELCOME, FILTERS, READY, BYE) are those of canhub.py's docstring, protocol 1. */
#ifndef PG_CANHUB_H
#define PG_CANHUB_H

#include "pg_frame.h"

/* Registered with the hub listening at `path` (its hub.sock), receiving command frames
 * only (a hub-side filter), non-blocking. Waits up to `timeout_ms` for the hub. Returns
 * the socket, or -1 with errno set (ECONNREFUSED: the hub refused this protocol version;
 * ETIMEDOUT: no hub answered). */
int pg_canhub_open(const char *path, int timeout_ms);
/* 0 on success, -1 if the frame could not be queued (a full queue, or the hub is gone:
 * then the next pg_canhub_recv/send on the socket registers again). */
int pg_canhub_send(int fd, const pg_can_frame_t *f);
/* 1 and the frame if one is waiting, 0 if none, -1 on error. */
int pg_canhub_recv(int fd, pg_can_frame_t *f);
/* Tell the hub this client leaves and close the socket. */
void pg_canhub_close(int fd);

#endif
