/* The floor for the loop's wake-up: a plain C loop on clock_nanosleep(TIMER_ABSTIME) at a
 * fixed rate, timer slack as given; with RT_PRIORITY > 0 under SCHED_FIFO at it, memory locked
 * (as the daemon's real-time mode). Prints one JSON line: lateness percentiles (µs), CPU, and
 * `late_by_a_period` (ticks that woke after the next one was due) and overruns as the daemon's
 * loop counts them: a tick that ends a whole period after the next deadline, whose missed ticks
 * are then skipped, not bunched.
 * usage: floor RATE_HZ SECONDS SLACK_NS [RT_PRIORITY] */
#define _GNU_SOURCE
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <errno.h>
#include <sched.h>
#include <sys/mman.h>
#include <sys/prctl.h>
#include <sys/resource.h>
#include <time.h>

static long long now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (long long)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static int cmp(const void *a, const void *b) {
    long long x = *(const long long *)a, y = *(const long long *)b;
    return (x > y) - (x < y);
}

static double pct(const long long *v, long n, double p) {
    long k = (long)(p / 100.0 * (double)(n - 1) + 0.5);
    return (double)v[k] / 1e3;
}

int main(int argc, char **argv) {
    if (argc != 4 && argc != 5) {
        fprintf(stderr, "usage: floor RATE_HZ SECONDS SLACK_NS [RT_PRIORITY]\n");
        return 2;
    }
    double rate = atof(argv[1]), seconds = atof(argv[2]);
    long slack = atol(argv[3]);
    int rt_priority = argc == 5 ? atoi(argv[4]) : 0;
    if (rate <= 0 || seconds <= 0 || slack < 1 || rt_priority < 0 || rt_priority > 99) {
        fprintf(stderr, "floor: bad arguments\n");
        return 2;
    }
    if (rt_priority > 0) {
        struct sched_param sp = {.sched_priority = rt_priority};
        if (mlockall(MCL_CURRENT | MCL_FUTURE) != 0 ||
            sched_setscheduler(0, SCHED_FIFO, &sp) != 0) {
            printf("{\"error\": \"real-time refused: %s\"}\n", strerror(errno));
            return 0;
        }
    }
    prctl(PR_SET_TIMERSLACK, (unsigned long)slack, 0, 0, 0);
    long n = (long)(rate * seconds), period = (long)(1e9 / rate);
    long long *late = malloc(sizeof(long long) * (size_t)n);
    if (!late) return 1;
    long long t0 = now_ns() + period;
    struct rusage r0, r1;
    getrusage(RUSAGE_SELF, &r0);
    long long wall0 = now_ns();
    long ticks = 0, overruns = 0, late_by_a_period = 0;
    for (long i = 0; i < n; i++) {
        long long due = t0 + (long long)i * period;
        struct timespec ts = {(time_t)(due / 1000000000LL), (long)(due % 1000000000LL)};
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) != 0) {
        }
        long long now = now_ns();
        late[ticks++] = now - due;
        late_by_a_period += now - due >= period;
        long long behind = (now - (due + period)) / period;
        if (behind > 0) {
            overruns++;
            i += (long)behind;
        }
    }
    double wall = (double)(now_ns() - wall0) / 1e9;
    getrusage(RUSAGE_SELF, &r1);
    double cpu = (double)(r1.ru_utime.tv_sec - r0.ru_utime.tv_sec + r1.ru_stime.tv_sec -
                          r0.ru_stime.tv_sec) +
                 (double)(r1.ru_utime.tv_usec - r0.ru_utime.tv_usec + r1.ru_stime.tv_usec -
                          r0.ru_stime.tv_usec) / 1e6;
    qsort(late, (size_t)ticks, sizeof(long long), cmp);
    printf("{\"ticks\": %ld, \"p50\": %.3f, \"p99\": %.3f, \"p999\": %.3f, \"max\": %.3f, "
           "\"late_by_a_period\": %ld, \"overruns\": %ld, \"cpu_percent\": %.3f, "
           "\"rt_priority\": %d}\n",
           ticks, pct(late, ticks, 50), pct(late, ticks, 99), pct(late, ticks, 99.9),
           pct(late, ticks, 100), late_by_a_period, overruns, 100.0 * cpu / wall, rt_priority);
    free(late);
    return 0;
}
