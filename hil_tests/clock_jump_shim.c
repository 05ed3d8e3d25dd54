/* LD_PRELOAD shim for the clock-jump SITL scenario (hil_tests/sitl.rs, issue 17): the wall
 * clock (CLOCK_REALTIME, gettimeofday, time) is set back GRIL_CLOCK_JUMP_S seconds once
 * GRIL_CLOCK_JUMP_AFTER_S seconds of monotonic time have passed since the process first read a
 * clock, as if an operator or NTP set the system clock back in flight. CLOCK_MONOTONIC is not
 * touched. Built by the test with the system C compiler. */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdlib.h>
#include <sys/time.h>
#include <time.h>

typedef int (*clock_gettime_fn)(clockid_t, struct timespec *);
static clock_gettime_fn real_clock_gettime;
static double start_mono = -1.0;

static int real(clockid_t id, struct timespec *ts) {
    if (!real_clock_gettime) real_clock_gettime = (clock_gettime_fn)dlsym(RTLD_NEXT, "clock_gettime");
    return real_clock_gettime(id, ts);
}

/* Seconds to subtract from the wall clock now. */
static double offset_s(void) {
    struct timespec m;
    if (real(CLOCK_MONOTONIC, &m) != 0) return 0.0;
    double now = m.tv_sec + m.tv_nsec * 1e-9;
    if (start_mono < 0.0) start_mono = now;
    const char *after = getenv("GRIL_CLOCK_JUMP_AFTER_S"), *jump = getenv("GRIL_CLOCK_JUMP_S");
    if (!after || !jump) return 0.0;
    return now - start_mono >= atof(after) ? atof(jump) : 0.0;
}

int clock_gettime(clockid_t id, struct timespec *ts) {
    int r = real(id, ts);
    if (r == 0 && (id == CLOCK_REALTIME || id == CLOCK_REALTIME_COARSE)) {
        double off = offset_s();
        long long ns = (long long)ts->tv_sec * 1000000000LL + ts->tv_nsec - (long long)(off * 1e9);
        ts->tv_sec = ns / 1000000000LL;
        ts->tv_nsec = ns % 1000000000LL;
    }
    return r;
}

int gettimeofday(struct timeval *tv, void *tz) {
    struct timespec ts;
    (void)tz;
    if (clock_gettime(CLOCK_REALTIME, &ts) != 0) return -1;
    if (tv) {
        tv->tv_sec = ts.tv_sec;
        tv->tv_usec = ts.tv_nsec / 1000;
    }
    return 0;
}

time_t time(time_t *out) {
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    if (out) *out = ts.tv_sec;
    return ts.tv_sec;
}
