#define _GNU_SOURCE
#include "pg_socketcan.h"

#include <errno.h>
#include <fcntl.h>
#include <linux/can.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <unistd.h>

int pg_socketcan_open(const char *ifname)
{
    struct sockaddr_can addr;
    struct ifreq ifr;
    struct can_filter filter;
    int sndbuf = 1 << 20;
    int fd = socket(PF_CAN, SOCK_RAW, CAN_RAW);
    if (fd < 0) {
        return -1;
    }
    memset(&ifr, 0, sizeof ifr);
    strncpy(ifr.ifr_name, ifname, IFNAMSIZ - 1);
    if (ioctl(fd, SIOCGIFINDEX, &ifr) < 0) {
        int e = errno;
        close(fd);
        errno = e;
        return -1;
    }
    filter.can_id = PG_ID_COMMAND_BASE;
    filter.can_mask = 0x7F0u | CAN_EFF_FLAG;
    (void)setsockopt(fd, SOL_CAN_RAW, CAN_RAW_FILTER, &filter, sizeof filter);
    (void)setsockopt(fd, SOL_SOCKET, SO_SNDBUF, &sndbuf, sizeof sndbuf);
    memset(&addr, 0, sizeof addr);
    addr.can_family = AF_CAN;
    addr.can_ifindex = ifr.ifr_ifindex;
    if (bind(fd, (struct sockaddr *)&addr, sizeof addr) < 0
        || fcntl(fd, F_SETFL, fcntl(fd, F_GETFL) | O_NONBLOCK) < 0) {
        int e = errno;
        close(fd);
        errno = e;
        return -1;
    }
    return fd;
}

int pg_socketcan_send(int fd, const pg_can_frame_t *f)
{
    struct can_frame cf;
    memset(&cf, 0, sizeof cf);
    cf.can_id = f->id & CAN_SFF_MASK;
    cf.can_dlc = f->dlc > 8 ? 8 : f->dlc;
    memcpy(cf.data, f->data, cf.can_dlc);
    return send(fd, &cf, sizeof cf, MSG_DONTWAIT) == (ssize_t)sizeof cf ? 0 : -1;
}

int pg_socketcan_recv(int fd, pg_can_frame_t *f)
{
    struct can_frame cf;
    ssize_t n = recv(fd, &cf, sizeof cf, MSG_DONTWAIT);
    if (n < 0) {
        return (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR) ? 0 : -1;
    }
    if (n != (ssize_t)sizeof cf) {
        return 0;
    }
    memset(f, 0, sizeof *f);
    f->flags = (uint8_t)(((cf.can_id & CAN_EFF_FLAG) ? PG_CAN_EXT : 0u)
                         | ((cf.can_id & CAN_RTR_FLAG) ? PG_CAN_RTR : 0u)
                         | ((cf.can_id & CAN_ERR_FLAG) ? PG_CAN_ERR : 0u));
    f->id = (cf.can_id & CAN_EFF_FLAG) ? (cf.can_id & CAN_EFF_MASK) : (cf.can_id & CAN_SFF_MASK);
    f->dlc = cf.can_dlc > 8 ? 8 : cf.can_dlc;
    memcpy(f->data, cf.data, f->dlc);
    return 1;
}
