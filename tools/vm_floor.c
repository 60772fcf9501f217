/* vm_floor: the machine's own floor for a 1 kHz sleeper, measured beside a benchmark.
 *
 * A sleep-only periodic loop (clock_nanosleep TIMER_ABSTIME on CLOCK_MONOTONIC, no
 * spinning) that counts what the machine does to a C thread with no Python in the way:
 * late wakes, and missed deadlines counted exactly like hapticbridge.servo.ServoLoop's
 * host clock (after a wake, the next deadline is one period on; if the wake is one
 * period or more past that, the deadlines skipped are counted as missed and the clock
 * skips ahead). Built and started by tools/vm_floor.py; see there.
 *
 *   vm_floor [-c CPU] [-p PRIO] [-P PERIOD_US] [-s STALL_US] [-t SECONDS] [-n MAX_STALLS] [-C N]
 *            [-w TID]... [-q]
 *
 *   -c CPU      pin to this CPU (default: not pinned)
 *   -p PRIO     SCHED_FIFO priority (default 49: one below the servo thread's 50);
 *               0 = SCHED_OTHER. If SCHED_FIFO is refused it runs SCHED_OTHER and says so.
 *   -P US       period (default 1000)
 *   -s US       a wake at least this late is a stall, listed with its times (default 1000)
 *   -t S        stop after S seconds (default 0: run until SIGTERM/SIGINT or stdin EOF)
 *   -n N        keep at most N stalls (default 100000)
 *   -C N        phase calibration wakes before counting (default 100; 0: none). A servo
 *               thread of higher priority on the same CPU is busy a few hundred µs around
 *               each of its deadlines (spin + tick); the monitor sweeps its phase over the
 *               period (deadlines 1.05 periods apart, 20 phase bins) and then keeps the
 *               phase in the middle of the longest quiet stretch, so that it rarely wakes
 *               while the servo runs: its ordinary lateness is then the machine's, and a
 *               stall that starts while it waits for the servo (see run_delay) is rare.
 *   -w TID      a thread of the code being measured (repeatable, up to 16): its CPU time
 *               over each stall is recorded, so a stall during which OUR code held the CPU
 *               (the monitor runnable for at least half the stall, our threads running at
 *               least half the time since the monitor's previous wake) is told apart from
 *               the machine's
 *   -q          hold a PM QoS request /dev/cpu_dma_latency = 0 itself (standalone use;
 *               a benchmark sets its own, the monitor must not change the machine)
 *
 * Once set up it prints "READY <pid>" on stdout, then on exit one JSON object.
 * Stalls are [deadline_ns, wake_ns, run_delay_ns, skipped, watched_cpu_ns, ours] on
 * CLOCK_MONOTONIC (the clock of Python's time.perf_counter/monotonic on Linux);
 * run_delay_ns is how long the monitor was runnable but not running over that wait
 * (/proc/thread-self/schedstat): about the whole stall when something in the guest held
 * the CPU (a higher-priority thread, interrupts and softirqs, or, on a kernel without
 * preemption, any task inside the kernel), about 0 when the timer itself fired late (the
 * vCPU was not running); watched_cpu_ns the CPU time the -w threads used since the
 * monitor's previous wake (-1 without -w), ours 1 when the monitor was runnable for at
 * least half the stall and that was at least half of the time since its previous wake.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <sched.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <time.h>
#include <unistd.h>

#define HIST_US 20000
#define PHASE_BINS 20

static volatile sig_atomic_t stop_flag = 0;
static uint32_t hist[HIST_US + 1];

#define MAX_WATCH 16

struct stall {
    int64_t deadline, wake, run_delay, skipped, watched, ours;
};

static void on_signal(int sig) { (void)sig; stop_flag = 1; }

static int64_t now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

/* /proc/.../schedstat: "sum_exec_runtime run_delay timeslices"; field 0 or 1, ns */
static int64_t schedstat_field(int fd, int field) {
    char buf[128];
    if (fd < 0)
        return -1;
    ssize_t n = pread(fd, buf, sizeof buf - 1, 0);
    if (n <= 0)
        return -1;
    buf[n] = 0;
    char *p = buf;
    if (field == 1) {
        p = strchr(buf, ' ');
        if (!p)
            return -1;
        p++;
    }
    return strtoll(p, NULL, 10);
}

static int watch_fd[MAX_WATCH], n_watch = 0;

/* the CPU time of the watched threads (ns; threads that have exited keep their last value) */
static int64_t watched_ns(int64_t *last) {
    int64_t sum = 0;
    for (int i = 0; i < n_watch; i++) {
        int64_t v = schedstat_field(watch_fd[i], 0);
        if (v >= 0)
            last[i] = v;
        sum += last[i];
    }
    return sum;
}

#define run_delay_ns(fd) schedstat_field((fd), 1)

static int cmp_i64(const void *a, const void *b) {
    int64_t x = *(const int64_t *)a, y = *(const int64_t *)b;
    return (x > y) - (x < y);
}

static double pct(uint64_t total, double q, int64_t max_ns) {
    if (!total)
        return 0.0;
    uint64_t want = (uint64_t)(q * (double)total);
    if (want < 1)
        want = 1;
    uint64_t cum = 0;
    for (int i = 0; i <= HIST_US; i++) {
        cum += hist[i];
        if (cum >= want)
            return (i >= HIST_US || i > max_ns / 1000) ? max_ns / 1000.0 : (double)i;
    }
    return max_ns / 1000.0;
}

int main(int argc, char **argv) {
    int cpu = -1, prio = 49, opt, pm_qos = 0, calib = 100;
    long period_us = 1000, stall_us = 1000, max_stalls = 100000;
    double seconds = 0.0;
    while ((opt = getopt(argc, argv, "c:p:P:s:t:n:C:w:q")) != -1) {
        switch (opt) {
        case 'c': cpu = atoi(optarg); break;
        case 'p': prio = atoi(optarg); break;
        case 'P': period_us = atol(optarg); break;
        case 's': stall_us = atol(optarg); break;
        case 't': seconds = atof(optarg); break;
        case 'n': max_stalls = atol(optarg); break;
        case 'C': calib = atoi(optarg); break;
        case 'w':
            if (n_watch < MAX_WATCH) {
                char path[64];
                snprintf(path, sizeof path, "/proc/%d/schedstat", atoi(optarg));
                int fd = open(path, O_RDONLY);
                if (fd >= 0)
                    watch_fd[n_watch++] = fd;
                else
                    fprintf(stderr, "vm_floor: cannot watch thread %s: %s\n", optarg, strerror(errno));
            }
            break;
        case 'q': pm_qos = 1; break;
        default:
            fprintf(stderr, "usage: %s [-c CPU] [-p PRIO] [-P PERIOD_US] [-s STALL_US] [-t S] [-n N] [-C N] [-w TID]... [-q]\n", argv[0]);
            return 2;
        }
    }
    if (period_us < 10 || stall_us < 1 || max_stalls < 0 || calib < 0 || calib > 100000) {
        fprintf(stderr, "vm_floor: bad period, stall threshold or stall count\n");
        return 2;
    }
    char rt_error[256] = "", pin_error[256] = "", lock_error[256] = "", qos_error[256] = "";
    if (cpu >= 0) {
        cpu_set_t set;
        CPU_ZERO(&set);
        CPU_SET(cpu, &set);
        if (sched_setaffinity(0, sizeof set, &set) != 0)
            snprintf(pin_error, sizeof pin_error, "pinning to CPU %d refused: %s", cpu, strerror(errno));
    }
    const char *sched = "SCHED_OTHER";
    if (prio > 0) {
        struct sched_param sp = {.sched_priority = prio};
        if (sched_setscheduler(0, SCHED_FIFO, &sp) == 0)
            sched = "SCHED_FIFO";
        else
            snprintf(rt_error, sizeof rt_error, "SCHED_FIFO %d refused: %s", prio, strerror(errno));
    }
    struct stall *stalls = calloc((size_t)(max_stalls ? max_stalls : 1), sizeof *stalls);
    if (!stalls) {
        fprintf(stderr, "vm_floor: out of memory\n");
        return 1;
    }
    memset(stalls, 0, (size_t)(max_stalls ? max_stalls : 1) * sizeof *stalls);  /* touch: fault in now */
    int locked = mlockall(MCL_CURRENT | MCL_FUTURE) == 0;
    if (!locked)
        snprintf(lock_error, sizeof lock_error, "mlockall refused: %s", strerror(errno));
    int qos_fd = -1;
    if (pm_qos) {
        int32_t zero = 0;
        qos_fd = open("/dev/cpu_dma_latency", O_WRONLY);
        if (qos_fd < 0 || write(qos_fd, &zero, sizeof zero) != sizeof zero) {
            snprintf(qos_error, sizeof qos_error, "PM QoS request refused: %s", strerror(errno));
            if (qos_fd >= 0)
                close(qos_fd);
            qos_fd = -1;
        }
    }
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigaction(SIGTERM, &sa, NULL);
    sigaction(SIGINT, &sa, NULL);
    int sfd = open("/proc/thread-self/schedstat", O_RDONLY);
    if (sfd < 0)
        sfd = open("/proc/self/schedstat", O_RDONLY);

    const int64_t period = period_us * 1000LL, stall_ns = stall_us * 1000LL;
    /* phase calibration: deadlines 1 + 1/PHASE_BINS periods apart sweep the phase */
    const int64_t step = period / PHASE_BINS;
    int64_t t_cal = now_ns(), bin_median[PHASE_BINS];
    int phase_bin = 0, sweeps = calib / PHASE_BINS;
    if (sweeps > 0) {
        int64_t *samples = calloc((size_t)sweeps * PHASE_BINS, sizeof *samples);
        if (!samples) {
            fprintf(stderr, "vm_floor: out of memory\n");
            return 1;
        }
        for (int k = 0; k < sweeps * PHASE_BINS && !stop_flag; k++) {
            int64_t d = t_cal + period + (int64_t)k * (period + step);
            struct timespec ts = {.tv_sec = d / 1000000000LL, .tv_nsec = d % 1000000000LL};
            while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR && !stop_flag)
                ;
            int64_t late = now_ns() - d;
            samples[(k % PHASE_BINS) * sweeps + k / PHASE_BINS] = late > 0 ? late : 0;
        }
        int64_t lo = INT64_MAX;
        for (int b = 0; b < PHASE_BINS; b++) {
            qsort(samples + b * sweeps, (size_t)sweeps, sizeof *samples, cmp_i64);
            bin_median[b] = samples[b * sweeps + sweeps / 2];
            if (bin_median[b] < lo)
                lo = bin_median[b];
        }
        free(samples);
        /* the middle of the longest circular run of quiet bins (median within 30 µs of the best) */
        int best_len = 0, best_start = 0;
        for (int b = 0; b < PHASE_BINS; b++) {
            int len = 0;
            while (len < PHASE_BINS && bin_median[(b + len) % PHASE_BINS] <= lo + 30000)
                len++;
            if (len > best_len) {
                best_len = len;
                best_start = b;
            }
        }
        phase_bin = (best_start + best_len / 2) % PHASE_BINS;
    }

    printf("READY %d\n", (int)getpid());
    fflush(stdout);

    uint64_t wakes = 0, missed = 0, missed_runnable = 0, n_stalls = 0, stalls_runnable = 0;
    uint64_t missed_watched = 0, stalls_watched = 0;
    int64_t w_last[MAX_WATCH] = {0};
    int64_t w_prev = watched_ns(w_last);
    uint64_t gt100 = 0, gt500 = 0, gt1000 = 0, truncated = 0, cpus_seen = 0;
    int64_t late_max = 0, late_sum = 0, rd_stall_sum = 0;
    int64_t rd_prev = run_delay_ns(sfd);
    const int64_t start = now_ns();
    const int64_t end = seconds > 0 ? start + (int64_t)(seconds * 1e9) : INT64_MAX;
    /* the first deadline at least half a period ahead, at the chosen phase of t_cal's grid */
    int64_t deadline = t_cal + phase_bin * step;
    if (deadline < start + period / 2)
        deadline += ((start + period / 2 - deadline) / period + 1) * period;
    struct pollfd in = {.fd = 0, .events = POLLIN};
    int watch_stdin = !isatty(0);
    int64_t t = start, t_prev = start;
    while (!stop_flag && t < end) {
        struct timespec ts = {.tv_sec = deadline / 1000000000LL, .tv_nsec = deadline % 1000000000LL};
        int rc = clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
        if (rc == EINTR)
            continue;
        t = now_ns();
        int64_t rd = run_delay_ns(sfd);
        int64_t w_now = n_watch ? watched_ns(w_last) : 0;
        int c = sched_getcpu();
        if (c >= 0 && c < 64)
            cpus_seen |= 1ULL << c;
        int64_t late = t - deadline;
        if (late < 0)
            late = 0;
        wakes++;
        late_sum += late;
        if (late > late_max)
            late_max = late;
        if (late > 100000) gt100++;
        if (late > 500000) gt500++;
        if (late > 1000000) gt1000++;
        int64_t us = (late + 500) / 1000;
        hist[us < HIST_US ? us : HIST_US]++;
        int64_t this_deadline = deadline;
        /* exactly the servo loop's rule (ServoLoop._run_host) */
        deadline += period;
        int64_t behind = t - deadline, skipped = 0;
        if (behind >= period) {
            skipped = behind / period + 1;
            missed += (uint64_t)skipped;
            deadline += skipped * period;
        }
        int64_t drd = (rd >= 0 && rd_prev >= 0) ? rd - rd_prev : -1;
        int64_t dw = n_watch ? w_now - w_prev : -1;
        w_prev = w_now;
        if (late >= stall_ns) {
            int runnable = drd >= 0 && 2 * drd >= late;
            n_stalls++;
            if (runnable) {
                stalls_runnable++;
                missed_runnable += (uint64_t)skipped;
                rd_stall_sum += drd;
            }
            /* ours: the monitor was runnable for at least half the stall (its timer fired, the
             * vCPU was there) and our threads ran at least half the time since its previous
             * wake (normally a servo's spin + tick is a quarter of it). When the timer itself
             * fired late the vCPU was away: the machine's, whoever was on the CPU (a thread on
             * the CPU when the vCPU stops is charged the lost time as its own run time). */
            int ours = runnable && dw >= 0 && 2 * dw >= t - t_prev;
            if (ours) {
                stalls_watched++;
                missed_watched += (uint64_t)skipped;
            }
            if (n_stalls <= (uint64_t)max_stalls) {
                struct stall *s = &stalls[n_stalls - 1];
                s->deadline = this_deadline;
                s->wake = t;
                s->run_delay = drd;
                s->skipped = skipped;
                s->watched = dw;
                s->ours = ours;
            } else {
                truncated++;
            }
        }
        rd_prev = rd;
        t_prev = t;
        if (watch_stdin && poll(&in, 1, 0) > 0 && (in.revents & (POLLHUP | POLLIN))) {
            char b[64];
            if (read(0, b, sizeof b) <= 0)     /* the parent went away */
                break;
        }
    }
    const int64_t stop = now_ns();
    if (qos_fd >= 0)
        close(qos_fd);

    printf("{\"sched\": \"%s\", \"priority\": %d, \"cpu\": ", sched, strcmp(sched, "SCHED_FIFO") ? 0 : prio);
    if (cpu >= 0 && !pin_error[0]) printf("%d", cpu); else printf("null");
    printf(", \"cpus_seen\": [");
    for (int i = 0, first = 1; i < 64; i++)
        if (cpus_seen & (1ULL << i)) { printf(first ? "%d" : ", %d", i); first = 0; }
    printf("], \"rt_error\": ");
    if (rt_error[0] || pin_error[0])
        printf("\"%s%s%s\"", rt_error, rt_error[0] && pin_error[0] ? "; " : "", pin_error);
    else
        printf("null");
    printf(", \"mlockall\": %s", locked ? "true" : "false");
    if (lock_error[0]) printf(", \"mlockall_error\": \"%s\"", lock_error);
    if (pm_qos) printf(", \"own_pm_qos\": %s", qos_fd >= 0 || !qos_error[0] ? "true" : "false");
    if (qos_error[0]) printf(", \"pm_qos_error\": \"%s\"", qos_error);
    printf(", \"calibration_wakes\": %d, \"phase_us\": %.0f, \"phase_bin_median_late_us\": [",
           sweeps * PHASE_BINS, (double)(phase_bin * step) / 1000.0);
    for (int b = 0; sweeps > 0 && b < PHASE_BINS; b++)
        printf(b ? ", %.0f" : "%.0f", bin_median[b] / 1000.0);
    printf("]");
    printf(", \"period_us\": %ld, \"stall_us\": %ld, \"seconds\": %.6f", period_us, stall_us, (stop - start) * 1e-9);
    printf(", \"start_ns\": %lld, \"end_ns\": %lld", (long long)start, (long long)stop);
    printf(", \"wakes\": %llu, \"deadlines\": %llu, \"missed\": %llu, \"missed_runnable\": %llu",
           (unsigned long long)wakes, (unsigned long long)(wakes + missed), (unsigned long long)missed,
           (unsigned long long)missed_runnable);
    printf(", \"late_gt_100us\": %llu, \"late_gt_500us\": %llu, \"late_gt_1ms\": %llu",
           (unsigned long long)gt100, (unsigned long long)gt500, (unsigned long long)gt1000);
    printf(", \"late_mean_us\": %.1f, \"late_p50_us\": %.0f, \"late_p99_us\": %.0f, \"late_p999_us\": %.0f, \"late_max_us\": %.1f",
           wakes ? late_sum / 1000.0 / (double)wakes : 0.0, pct(wakes, 0.5, late_max), pct(wakes, 0.99, late_max),
           pct(wakes, 0.999, late_max), late_max / 1000.0);
    printf(", \"n_stalls\": %llu, \"stalls_runnable\": %llu, \"stalls_run_delay_ms\": %.3f, \"stalls_truncated\": %llu",
           (unsigned long long)n_stalls, (unsigned long long)stalls_runnable, rd_stall_sum / 1e6,
           (unsigned long long)truncated);
    printf(", \"watched_threads\": %d, \"stalls_watched\": %llu, \"missed_watched\": %llu", n_watch,
           (unsigned long long)stalls_watched, (unsigned long long)missed_watched);
    printf(", \"stalls\": [");
    uint64_t kept = n_stalls < (uint64_t)max_stalls ? n_stalls : (uint64_t)max_stalls;
    for (uint64_t i = 0; i < kept; i++)
        printf("%s[%lld, %lld, %lld, %lld, %lld, %lld]", i ? ", " : "", (long long)stalls[i].deadline,
               (long long)stalls[i].wake, (long long)stalls[i].run_delay, (long long)stalls[i].skipped,
               (long long)stalls[i].watched, (long long)stalls[i].ours);
    printf("]}\n");
    fflush(stdout);
    return 0;
}
