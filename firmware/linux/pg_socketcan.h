/* Linux HAL: one SocketCAN raw socket shared by the boards of a process. */
#ifndef PG_SOCKETCAN_H
#define PG_SOCKETCAN_H

#include "pg_frame.h"

/* Bound to `ifname`, non-blocking, receiving command frames only (kernel filter). Returns
 * the socket, or -1 with errno set. */
int pg_socketcan_open(const char *ifname);
/* 0 on success, -1 if the kernel refused the frame (a full queue: EAGAIN/ENOBUFS). */
int pg_socketcan_send(int fd, const pg_can_frame_t *f);
/* 1 and the frame if one is waiting, 0 if none, -1 on error. */
int pg_socketcan_recv(int fd, pg_can_frame_t *f);

#endif
