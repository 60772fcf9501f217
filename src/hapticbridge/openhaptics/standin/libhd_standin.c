/*
 * libhd_standin.c: a stand-in for the vendor's OpenHaptics HD library (libHD),
 * for tests and CI without the hardware.
 *
 * It exports the subset of the HD API that hapticbridge's ctypes shim binds,
 * with the vendor's signatures and constant values, plus `standin_*` test
 * hooks. Behaviour, in the vendor's conventions (see the project notes on the
 * OMNI model):
 *   - one scheduler thread for all devices, ticking at hdSetSchedulerRate on
 *     absolute-time sleeps (CLOCK_MONOTONIC, TIMER_ABSTIME), calling the
 *     scheduled callbacks highest priority first;
 *   - two devices: "Default Device" (also NULL or "") and "Device2";
 *   - each device is a simulated arm: a damped rotor per joint (gravity off,
 *     no coupling) moving under the joint torques written in mN*m, or
 *     following a scripted sinusoidal path; vendor joint angles j0..j2 (rad,
 *     j2 absolute), position in mm in the vendor frame (x right, y up, z
 *     toward the user, origin at the home tip), encoder values, gimbal
 *     angles, buttons;
 *   - state is latched by hdBeginFrame(h) for that device only, forces are
 *     sent by hdEndFrame(h) and reset to zero at each hdBeginFrame;
 *   - an error stack per thread (hdGetError pops the most recent first).
 *
 * Build: cc -shared -fPIC -O2 -pthread -o libhd_standin.so libhd_standin.c -lm
 */
#define _GNU_SOURCE
#include <errno.h>
#include <limits.h>
#include <locale.h>
#include <math.h>
#include <pthread.h>
#include <stddef.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define EXPORT __attribute__((visibility("default")))

/* ---- HD types (as in the vendor headers) --------------------------------- */
typedef unsigned int HHD;
typedef unsigned int HDenum;
typedef unsigned int HDerror;
typedef unsigned int HDCallbackCode;
typedef unsigned char HDboolean;
typedef int HDint;
typedef long HDlong;
typedef unsigned long HDulong;
typedef unsigned long HDSchedulerHandle;
typedef unsigned short HDushort;
typedef float HDfloat;
typedef double HDdouble;
typedef const char *HDstring;
typedef struct { HDerror errorCode; int internalErrorCode; HHD hHD; } HDErrorInfo;
typedef HDCallbackCode (*HDSchedulerCallback)(void *pUserData);

/* ---- HD constants ------------------------------------------------------- */
#define HD_INVALID_HANDLE 0xFFFFFFFFu
#define HD_CALLBACK_DONE 0
#define HD_CALLBACK_CONTINUE 1
#define HD_WAIT_CHECK_STATUS 0
#define HD_WAIT_INFINITE 1

#define HD_SUCCESS 0x0000
#define HD_INVALID_ENUM 0x0100
#define HD_INVALID_VALUE 0x0101
#define HD_INVALID_OPERATION 0x0102
#define HD_INVALID_INPUT_TYPE 0x0103
#define HD_BAD_HANDLE 0x0104
#define HD_WARM_MOTORS 0x0200
#define HD_EXCEEDED_MAX_FORCE 0x0201
#define HD_EXCEEDED_MAX_FORCE_IMPULSE 0x0202
#define HD_EXCEEDED_MAX_VELOCITY 0x0203
#define HD_FORCE_ERROR 0x0204
#define HD_DEVICE_FAULT 0x0300
#define HD_DEVICE_ALREADY_INITIATED 0x0301
#define HD_COMM_ERROR 0x0302
#define HD_COMM_CONFIG_ERROR 0x0303
#define HD_TIMER_ERROR 0x0304
#define HD_ILLEGAL_BEGIN 0x0400
#define HD_ILLEGAL_END 0x0401
#define HD_FRAME_ERROR 0x0402
#define HD_INVALID_PRIORITY 0x0500
#define HD_SCHEDULER_FULL 0x0501
#define HD_INVALID_LICENSE 0x0600

#define HD_CURRENT_BUTTONS 0x2000
#define HD_CURRENT_SAFETY_SWITCH 0x2001
#define HD_CURRENT_INKWELL_SWITCH 0x2002
#define HD_CURRENT_ENCODER_VALUES 0x2010
#define HD_CURRENT_POSITION 0x2050
#define HD_CURRENT_VELOCITY 0x2051
#define HD_CURRENT_TRANSFORM 0x2052
#define HD_CURRENT_JOINT_ANGLES 0x2100
#define HD_CURRENT_GIMBAL_ANGLES 0x2150
#define HD_LAST_OFFSET 0x0200
#define HD_VERSION 0x2500
#define HD_DEVICE_MODEL_TYPE 0x2501
#define HD_DEVICE_DRIVER_VERSION 0x2502
#define HD_DEVICE_VENDOR 0x2503
#define HD_DEVICE_SERIAL_NUMBER 0x2504
#define HD_DEVICE_FIRMWARE_VERSION 0x2505
#define HD_MAX_WORKSPACE_DIMENSIONS 0x2550
#define HD_USABLE_WORKSPACE_DIMENSIONS 0x2551
#define HD_TABLETOP_OFFSET 0x2552
#define HD_INPUT_DOF 0x2553
#define HD_OUTPUT_DOF 0x2554
#define HD_CALIBRATION_STYLE 0x2555
#define HD_UPDATE_RATE 0x2600
#define HD_INSTANTANEOUS_UPDATE_RATE 0x2601
#define HD_NOMINAL_MAX_STIFFNESS 0x2602
#define HD_NOMINAL_MAX_FORCE 0x2603
#define HD_NOMINAL_MAX_CONTINUOUS_FORCE 0x2604
#define HD_MOTOR_TEMPERATURE 0x2605
#define HD_SOFTWARE_VELOCITY_LIMIT 0x2606
#define HD_NOMINAL_MAX_DAMPING 0x2609
#define HD_CURRENT_FORCE 0x2700
#define HD_CURRENT_JOINT_TORQUE 0x2703
#define HD_CURRENT_GIMBAL_TORQUE 0x2704
#define HD_LAST_FORCE 0x2800
#define HD_LAST_JOINT_TORQUE 0x2803

#define HD_FORCE_OUTPUT 0x4000
#define HD_MAX_FORCE_CLAMPING 0x4001
#define HD_FORCE_RAMPING 0x4002
#define HD_SOFTWARE_FORCE_LIMIT 0x4003
#define HD_ONE_FRAME_LIMIT 0x4004

#define HD_CALIBRATION_OK 0x5000
#define HD_CALIBRATION_NEEDS_UPDATE 0x5001
#define HD_CALIBRATION_NEEDS_MANUAL_INPUT 0x5002
#define HD_CALIBRATION_ENCODER_RESET 1
#define HD_CALIBRATION_AUTO 2
#define HD_CALIBRATION_INKWELL 4

/* ---- the simulated arm ------------------------------------------------- */
#define NDEV 2
#define LINK_MM 135.0              /* l1 = l2 = l3 of the OMNI (mm) */
#define INERTIA 1.2e-3             /* per joint, kg*m^2 (rotor + link, estimate) */
#define DAMPING 5.0e-3             /* viscous, N*m*s/rad */
#define MAX_JOINT_TORQUE_MNM 600.0 /* clamp with HD_MAX_FORCE_CLAMPING on */
#define COUNTS_PER_REV 15000.0
#define GIMBAL_RAD_PER_COUNT (0.0735 * M_PI / 180.0)
#define GIMBAL_CENTER 2048.0

typedef struct {
    const char *name, *model, *serial;
    int initialized;
    int caps[5];                  /* HD_FORCE_OUTPUT .. HD_ONE_FRAME_LIMIT */
    double j[3], jd[3];           /* true vendor joint angles / velocities */
    double gimbal[3];
    int buttons, inkwell;
    /* latched by hdBeginFrame */
    double fj[3], fjd[3], fg[3];
    int fbuttons, finkwell;
    double ftime;
    /* output */
    double cmd_torque[3];         /* set in the current frame (mN*m) */
    double last_torque[3];        /* as commanded at the last hdEndFrame */
    double applied[3];            /* what the motors apply (after enable/clamp) */
    int in_frame;
    unsigned long frames, clamped;
    /* calibration */
    HDenum calibration;
    int calibration_styles;
    /* scripted path: j = centre + amp * sin(2 pi f t) */
    int scripted;
    double centre[3], amp[3], freq[3], t;
    /* fault injection */
    int garbage_angles;
    int frozen_angles; double frozen[3];   /* the locale bug: constant joint angles */
    HDerror pending_error; int pending_internal;
    HDerror persistent_error;     /* comm error / device fault: every frame */
} Device;

static Device devices[NDEV];
static const char *DEVICE_NAMES[NDEV] = {"Default Device", "Device2"};
static const char *DEVICE_MODELS[NDEV] = {"PHANTOM Omni", "Touch"};
static const char *DEVICE_SERIALS[NDEV] = {"STANDIN-00001", "STANDIN-00002"};
static int last_initialized = -1;
static __thread int current_device = -1;
static HDerror fail_init_code = 0; static int fail_init_internal = 0;
static char init_locale[64] = "";   /* LC_NUMERIC seen by the last hdInitDevice */

/* ---- per-thread error stack -------------------------------------------- */
#define ERR_STACK 32
static __thread HDErrorInfo err_stack[ERR_STACK];
static __thread int err_count = 0;

static void push_error(HDerror code, int internal, HHD h)
{
    if (err_count == ERR_STACK) {  /* drop the oldest */
        memmove(err_stack, err_stack + 1, sizeof(HDErrorInfo) * (ERR_STACK - 1));
        err_count--;
    }
    err_stack[err_count].errorCode = code;
    err_stack[err_count].internalErrorCode = internal;
    err_stack[err_count].hHD = h;
    err_count++;
}

EXPORT HDErrorInfo hdGetError(void)
{
    HDErrorInfo e = {HD_SUCCESS, 0, HD_INVALID_HANDLE};
    if (err_count > 0) e = err_stack[--err_count];
    return e;
}

EXPORT HDstring hdGetErrorString(HDerror code)
{
    switch (code) {
    case HD_SUCCESS: return "No error";
    case HD_INVALID_ENUM: return "Invalid enumeration";
    case HD_INVALID_VALUE: return "Invalid value";
    case HD_INVALID_OPERATION: return "Invalid operation";
    case HD_INVALID_INPUT_TYPE: return "Invalid input type";
    case HD_BAD_HANDLE: return "Bad device handle";
    case HD_WARM_MOTORS: return "Motors are warm";
    case HD_EXCEEDED_MAX_FORCE: return "Exceeded maximum force";
    case HD_EXCEEDED_MAX_FORCE_IMPULSE: return "Exceeded maximum force impulse";
    case HD_EXCEEDED_MAX_VELOCITY: return "Exceeded maximum velocity";
    case HD_FORCE_ERROR: return "Force error";
    case HD_DEVICE_FAULT: return "Device fault";
    case HD_DEVICE_ALREADY_INITIATED: return "Device already initiated";
    case HD_COMM_ERROR: return "Communication error";
    case HD_COMM_CONFIG_ERROR: return "Communication configuration error";
    case HD_TIMER_ERROR: return "Timer error";
    case HD_ILLEGAL_BEGIN: return "Illegal begin frame";
    case HD_ILLEGAL_END: return "Illegal end frame";
    case HD_FRAME_ERROR: return "Frame error";
    case HD_INVALID_PRIORITY: return "Invalid priority";
    case HD_SCHEDULER_FULL: return "Scheduler full";
    case HD_INVALID_LICENSE: return "Invalid license";
    default: return "Unknown error";
    }
}

static pthread_mutex_t dev_lock = PTHREAD_MUTEX_INITIALIZER;

static void device_defaults(Device *d, int i)
{
    memset(d, 0, sizeof(*d));
    d->name = DEVICE_NAMES[i];
    d->model = DEVICE_MODELS[i];
    d->serial = DEVICE_SERIALS[i];
    d->j[0] = 0.0; d->j[1] = 0.3; d->j[2] = 0.6;
    d->caps[HD_MAX_FORCE_CLAMPING - HD_FORCE_OUTPUT] = 1;  /* the vendor's default */
    d->calibration = HD_CALIBRATION_OK;
    d->calibration_styles = HD_CALIBRATION_INKWELL;
}

static int defaults_done = 0;
static void ensure_defaults(void)
{
    if (!defaults_done) {
        for (int i = 0; i < NDEV; i++) device_defaults(&devices[i], i);
        defaults_done = 1;
    }
}

static Device *device_of(HHD h)
{
    if (h >= NDEV || !devices[h].initialized) return NULL;
    return &devices[h];
}

static Device *current(void)
{
    int h = current_device >= 0 ? current_device : last_initialized;
    if (h < 0) { push_error(HD_INVALID_OPERATION, 10, HD_INVALID_HANDLE); return NULL; }
    Device *d = device_of((HHD)h);
    if (!d) push_error(HD_BAD_HANDLE, 11, (HHD)h);
    return d;
}

static HHD handle_of(const Device *d) { return (HHD)(d - devices); }

/* ---- device management ------------------------------------------------- */
EXPORT HHD hdInitDevice(HDstring name)
{
    int i;
    pthread_mutex_lock(&dev_lock);
    ensure_defaults();
    {
        const char *loc = setlocale(LC_NUMERIC, NULL);
        strncpy(init_locale, loc ? loc : "", sizeof(init_locale) - 1);
    }
    if (fail_init_code) {
        HDerror c = fail_init_code; int internal = fail_init_internal;
        fail_init_code = 0;
        pthread_mutex_unlock(&dev_lock);
        push_error(c, internal, HD_INVALID_HANDLE);
        return HD_INVALID_HANDLE;
    }
    if (name == NULL || name[0] == '\0' || strcmp(name, "Default PHANToM") == 0) i = 0;
    else {
        for (i = 0; i < NDEV; i++) if (strcmp(name, DEVICE_NAMES[i]) == 0) break;
    }
    if (i == NDEV) {
        pthread_mutex_unlock(&dev_lock);
        push_error(HD_DEVICE_FAULT, 0x7001, HD_INVALID_HANDLE);  /* no such device configured */
        return HD_INVALID_HANDLE;
    }
    if (devices[i].initialized) {
        pthread_mutex_unlock(&dev_lock);
        push_error(HD_DEVICE_ALREADY_INITIATED, 0, (HHD)i);
        return HD_INVALID_HANDLE;
    }
    Device *d = &devices[i];
    d->initialized = 1;
    d->in_frame = 0;
    d->frames = 0;
    memset(d->caps, 0, sizeof(d->caps));
    d->caps[HD_MAX_FORCE_CLAMPING - HD_FORCE_OUTPUT] = 1;
    memset(d->cmd_torque, 0, sizeof(d->cmd_torque));
    memset(d->applied, 0, sizeof(d->applied));
    memcpy(d->fj, d->j, sizeof(d->j)); memcpy(d->fg, d->gimbal, sizeof(d->gimbal));
    last_initialized = i;
    current_device = i;
    pthread_mutex_unlock(&dev_lock);
    return (HHD)i;
}

EXPORT void hdMakeCurrentDevice(HHD h)
{
    if (!device_of(h)) { push_error(HD_BAD_HANDLE, 12, h); return; }
    current_device = (int)h;
}

EXPORT HHD hdGetCurrentDevice(void)
{
    int h = current_device >= 0 ? current_device : last_initialized;
    if (h < 0 || !device_of((HHD)h)) return HD_INVALID_HANDLE;
    return (HHD)h;
}

EXPORT void hdDisableDevice(HHD h)
{
    pthread_mutex_lock(&dev_lock);
    Device *d = device_of(h);
    if (!d) { pthread_mutex_unlock(&dev_lock); push_error(HD_BAD_HANDLE, 13, h); return; }
    d->initialized = 0;
    memset(d->caps, 0, sizeof(d->caps));
    memset(d->applied, 0, sizeof(d->applied));
    memset(d->cmd_torque, 0, sizeof(d->cmd_torque));
    d->in_frame = 0;
    d->persistent_error = 0; d->pending_error = 0;
    if (current_device == (int)h) current_device = -1;
    if (last_initialized == (int)h) {
        last_initialized = -1;
        for (int i = 0; i < NDEV; i++) if (devices[i].initialized) last_initialized = i;
    }
    pthread_mutex_unlock(&dev_lock);
}

/* ---- capabilities ------------------------------------------------------ */
static int cap_index(HDenum cap)
{
    if (cap < HD_FORCE_OUTPUT || cap > HD_ONE_FRAME_LIMIT) {
        push_error(HD_INVALID_ENUM, 20, hdGetCurrentDevice());
        return -1;
    }
    return (int)(cap - HD_FORCE_OUTPUT);
}

EXPORT void hdEnable(HDenum cap)
{
    Device *d = current(); int i = cap_index(cap);
    if (d && i >= 0) d->caps[i] = 1;
}

EXPORT void hdDisable(HDenum cap)
{
    Device *d = current(); int i = cap_index(cap);
    if (d && i >= 0) {
        d->caps[i] = 0;
        if (cap == HD_FORCE_OUTPUT) memset(d->applied, 0, sizeof(d->applied));
    }
}

EXPORT HDboolean hdIsEnabled(HDenum cap)
{
    Device *d = current(); int i = cap_index(cap);
    return (d && i >= 0) ? (HDboolean)d->caps[i] : 0;
}

/* ---- kinematics in the vendor frame ------------------------------------ */
static void vendor_position(const double j[3], double p[3])
{
    /* model: th1 = -j0, th2 = j1, th3 = j2 (absolute); l1 = l2 = l3 = L */
    const double l1 = LINK_MM, l2 = LINK_MM, l3 = LINK_MM;
    double th1 = -j[0], th2 = j[1], th3 = j[2];
    double r = l2 * cos(th2) + l3 * sin(th3);
    double xb = cos(th1) * r, yb = sin(th1) * r, zb = l1 + l2 * sin(th2) - l3 * cos(th3);
    /* p_base = (l2 + z_hd, x_hd, l1 - l3 + y_hd), all in mm here */
    p[0] = yb;
    p[1] = zb - (l1 - l3);
    p[2] = xb - l2;
}

static void vendor_velocity(const double j[3], const double jd[3], double v[3])
{
    const double L = LINK_MM;
    double th1 = -j[0], th2 = j[1], th3 = j[2];
    double d1 = -jd[0], d2 = jd[1], d3 = jd[2];
    double s1 = sin(th1), c1 = cos(th1), s2 = sin(th2), c2 = cos(th2), s3 = sin(th3), c3 = cos(th3);
    double r = L * c2 + L * s3, rd = -L * s2 * d2 + L * c3 * d3;
    double vx = -s1 * r * d1 + c1 * rd, vy = c1 * r * d1 + s1 * rd, vz = L * c2 * d2 + L * s3 * d3;
    v[0] = vy; v[1] = vz; v[2] = vx;
}

/* ---- frames ------------------------------------------------------------ */
static double now_s(void)
{
    struct timespec ts; clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

EXPORT void hdBeginFrame(HHD h)
{
    Device *d = device_of(h);
    if (!d) { push_error(HD_BAD_HANDLE, 30, h); return; }
    current_device = (int)h;
    if (d->in_frame) { push_error(HD_ILLEGAL_BEGIN, 31, h); return; }
    d->in_frame = 1;
    if (d->pending_error) {
        HDerror c = d->pending_error;
        push_error(c, d->pending_internal, h);
        d->pending_error = 0;
        if ((c & 0xFF00) == 0x0300) d->persistent_error = c;
        if ((c & 0xFF00) == 0x0200) {  /* the vendor's safety cuts the forces */
            d->caps[0] = 0;
            memset(d->applied, 0, sizeof(d->applied));
        }
    } else if (d->persistent_error) {
        push_error(d->persistent_error, d->pending_internal, h);
    }
    if (!d->persistent_error) {   /* a dead link latches nothing new */
        pthread_mutex_lock(&dev_lock);
        memcpy(d->fj, d->j, sizeof(d->j));
        memcpy(d->fjd, d->jd, sizeof(d->jd));
        memcpy(d->fg, d->gimbal, sizeof(d->gimbal));
        d->fbuttons = d->buttons; d->finkwell = d->inkwell;
        pthread_mutex_unlock(&dev_lock);
        if (d->calibration == HD_CALIBRATION_NEEDS_MANUAL_INPUT && d->inkwell)
            d->calibration = HD_CALIBRATION_NEEDS_UPDATE;
    }
    memset(d->cmd_torque, 0, sizeof(d->cmd_torque));
    d->ftime = now_s();
}

EXPORT void hdEndFrame(HHD h)
{
    Device *d = device_of(h);
    if (!d) { push_error(HD_BAD_HANDLE, 32, h); return; }
    if (!d->in_frame) { push_error(HD_ILLEGAL_END, 33, h); return; }
    d->in_frame = 0;
    d->frames++;
    pthread_mutex_lock(&dev_lock);
    memcpy(d->last_torque, d->cmd_torque, sizeof(d->cmd_torque));
    for (int i = 0; i < 3; i++) {
        double t = d->caps[0] && !d->persistent_error ? d->cmd_torque[i] : 0.0;
        if (d->caps[1] && fabs(t) > MAX_JOINT_TORQUE_MNM) {
            t = t > 0 ? MAX_JOINT_TORQUE_MNM : -MAX_JOINT_TORQUE_MNM;
            d->clamped++;
        }
        d->applied[i] = t;
    }
    pthread_mutex_unlock(&dev_lock);
}

/* ---- parameters -------------------------------------------------------- */
static int is_state_param(HDenum p)
{
    HDenum base = (p >= 0x2200 && p < 0x2400) ? p - HD_LAST_OFFSET : p;
    return base >= 0x2000 && base < 0x2200;
}

/* Fill up to 16 doubles; returns the count, 0 for an unknown parameter. */
static int get_param(Device *d, HDenum p, double *out)
{
    if (p >= 0x2200 && p < 0x2400) p -= HD_LAST_OFFSET;   /* HD_LAST_*: same latched frame */
    switch (p) {
    case HD_CURRENT_BUTTONS: out[0] = d->fbuttons; return 1;
    case HD_CURRENT_SAFETY_SWITCH: out[0] = 1; return 1;
    case HD_CURRENT_INKWELL_SWITCH: out[0] = d->finkwell; return 1;
    case HD_CURRENT_ENCODER_VALUES:
        for (int i = 0; i < 3; i++) out[i] = floor(d->fj[i] * COUNTS_PER_REV / (2 * M_PI) + 0.5);
        for (int i = 0; i < 3; i++) out[3 + i] = floor(GIMBAL_CENTER + d->fg[i] / GIMBAL_RAD_PER_COUNT + 0.5);
        return 6;
    case HD_CURRENT_POSITION: vendor_position(d->fj, out); return 3;
    case HD_CURRENT_VELOCITY: vendor_velocity(d->fj, d->fjd, out); return 3;
    case HD_CURRENT_TRANSFORM: {
        double pos[3]; vendor_position(d->fj, pos);
        memset(out, 0, 16 * sizeof(double));
        out[0] = out[5] = out[10] = out[15] = 1.0;  /* orientation not simulated */
        out[12] = pos[0]; out[13] = pos[1]; out[14] = pos[2];
        return 16;
    }
    case HD_CURRENT_JOINT_ANGLES:
        if (d->garbage_angles) { out[0] = 1.0e300; out[1] = NAN; out[2] = -1.0e300; return 3; }
        if (d->frozen_angles) { memcpy(out, d->frozen, 3 * sizeof(double)); return 3; }
        memcpy(out, d->fj, 3 * sizeof(double)); return 3;
    case HD_CURRENT_GIMBAL_ANGLES: memcpy(out, d->fg, 3 * sizeof(double)); return 3;
    case HD_DEVICE_FIRMWARE_VERSION: out[0] = 192.0; return 1;
    case HD_MAX_WORKSPACE_DIMENSIONS:
        out[0] = -210; out[1] = -110; out[2] = -85; out[3] = 210; out[4] = 205; out[5] = 130; return 6;
    case HD_USABLE_WORKSPACE_DIMENSIONS:
        out[0] = -80; out[1] = -60; out[2] = -35; out[3] = 80; out[4] = 60; out[5] = 35; return 6;
    case HD_TABLETOP_OFFSET: out[0] = 110; return 1;
    case HD_INPUT_DOF: out[0] = 6; return 1;
    case HD_OUTPUT_DOF: out[0] = 3; return 1;
    case HD_CALIBRATION_STYLE: out[0] = d->calibration_styles; return 1;
    case HD_UPDATE_RATE: out[0] = 0; return -1;                  /* filled by the scheduler */
    case HD_INSTANTANEOUS_UPDATE_RATE: out[0] = 0; return -2;
    case HD_NOMINAL_MAX_STIFFNESS: out[0] = 0.7; return 1;       /* N/mm */
    case HD_NOMINAL_MAX_FORCE: out[0] = 3.3; return 1;           /* N */
    case HD_NOMINAL_MAX_CONTINUOUS_FORCE: out[0] = 0.88; return 1;
    case HD_NOMINAL_MAX_DAMPING: out[0] = 0.005; return 1;       /* N*s/mm */
    case HD_MOTOR_TEMPERATURE: out[0] = out[1] = out[2] = 0.1; return 3;
    case HD_SOFTWARE_VELOCITY_LIMIT: out[0] = 2000.0; return 1; /* mm/s */
    case HD_CURRENT_FORCE: out[0] = out[1] = out[2] = 0.0; return 3;
    case HD_CURRENT_JOINT_TORQUE: memcpy(out, d->cmd_torque, 3 * sizeof(double)); return 3;
    case HD_LAST_JOINT_TORQUE: memcpy(out, d->last_torque, 3 * sizeof(double)); return 3;
    default: return 0;
    }
}

static double sched_rate = 1000.0;
static double last_period = 0.0;

static int get_common(HDenum p, double *out)
{
    Device *d = current();
    if (!d) return 0;
    if (is_state_param(p) && !d->in_frame) {
        push_error(HD_INVALID_OPERATION, 40, handle_of(d));   /* state belongs inside a frame */
        return 0;
    }
    int n = get_param(d, p, out);
    if (n == -1) { out[0] = sched_rate; n = 1; }
    else if (n == -2) { out[0] = last_period > 0 ? 1.0 / last_period : 0.0; n = 1; }
    if (n == 0) push_error(HD_INVALID_ENUM, 41, handle_of(d));
    return n;
}

EXPORT void hdGetDoublev(HDenum p, HDdouble *v)
{ double b[16]; int n = get_common(p, b); for (int i = 0; i < n; i++) v[i] = b[i]; }
EXPORT void hdGetFloatv(HDenum p, HDfloat *v)
{ double b[16]; int n = get_common(p, b); for (int i = 0; i < n; i++) v[i] = (float)b[i]; }
EXPORT void hdGetIntegerv(HDenum p, HDint *v)
{ double b[16]; int n = get_common(p, b); for (int i = 0; i < n; i++) v[i] = (int)lround(b[i]); }
EXPORT void hdGetLongv(HDenum p, HDlong *v)
{ double b[16]; int n = get_common(p, b); for (int i = 0; i < n; i++) v[i] = lround(b[i]); }
EXPORT void hdGetBooleanv(HDenum p, HDboolean *v)
{ double b[16]; int n = get_common(p, b); for (int i = 0; i < n; i++) v[i] = b[i] != 0.0; }

EXPORT HDstring hdGetString(HDenum p)
{
    Device *d = current();
    if (!d) return "";
    switch (p) {
    case HD_VERSION: return "3.00.66 (hapticbridge stand-in)";
    case HD_DEVICE_MODEL_TYPE: return d->model;
    case HD_DEVICE_DRIVER_VERSION: return "standin-1.0";
    case HD_DEVICE_VENDOR: return "hapticbridge stand-in";
    case HD_DEVICE_SERIAL_NUMBER: return d->serial;
    default: push_error(HD_INVALID_ENUM, 42, handle_of(d)); return "";
    }
}

static void set_common(HDenum p, const double *v)
{
    Device *d = current();
    if (!d) return;
    switch (p) {
    case HD_CURRENT_JOINT_TORQUE:
        if (!d->in_frame) { push_error(HD_INVALID_OPERATION, 50, handle_of(d)); return; }
        for (int i = 0; i < 3; i++) {
            if (!isfinite(v[i])) { push_error(HD_INVALID_VALUE, 51, handle_of(d)); return; }
        }
        memcpy(d->cmd_torque, v, 3 * sizeof(double));
        return;
    case HD_CURRENT_FORCE: case HD_CURRENT_GIMBAL_TORQUE:
        if (!d->in_frame) { push_error(HD_INVALID_OPERATION, 52, handle_of(d)); return; }
        return;  /* accepted; the stand-in arm is driven by joint torques only */
    default:
        push_error(HD_INVALID_ENUM, 53, handle_of(d));
    }
}

EXPORT void hdSetDoublev(HDenum p, const HDdouble *v) { set_common(p, v); }
EXPORT void hdSetFloatv(HDenum p, const HDfloat *v)
{ double b[3] = {v[0], v[1], v[2]}; set_common(p, b); }
EXPORT void hdSetIntegerv(HDenum p, const HDint *v)
{ double b[3] = {v[0], v[1], v[2]}; set_common(p, b); }
EXPORT void hdSetLongv(HDenum p, const HDlong *v)
{ double b[3] = {(double)v[0], (double)v[1], (double)v[2]}; set_common(p, b); }
EXPORT void hdSetBooleanv(HDenum p, const HDboolean *v)
{ (void)v; Device *d = current(); if (d) push_error(HD_INVALID_INPUT_TYPE, 54, handle_of(d)); (void)p; }

/* ---- calibration ------------------------------------------------------- */
EXPORT HDenum hdCheckCalibration(void)
{
    Device *d = current();
    return d ? d->calibration : HD_CALIBRATION_NEEDS_MANUAL_INPUT;
}

EXPORT void hdUpdateCalibration(HDenum style)
{
    Device *d = current();
    if (!d) return;
    if (!(style == 1 || style == 2 || style == 4) || !(d->calibration_styles & (int)style)) {
        push_error(HD_INVALID_VALUE, 60, handle_of(d));
        return;
    }
    if (d->calibration == HD_CALIBRATION_NEEDS_UPDATE) d->calibration = HD_CALIBRATION_OK;
}

/* ---- the scheduler ----------------------------------------------------- */
#define MAX_CALLBACKS 64
#define TIMING_RING 65536
typedef struct {
    HDSchedulerCallback cb; void *data;
    HDushort priority;
    HDSchedulerHandle handle;
    int active, sync, done;
    unsigned long seq;
} Entry;

static pthread_mutex_t sched_lock;
static pthread_cond_t sched_cond = PTHREAD_COND_INITIALIZER;
static pthread_once_t sched_once = PTHREAD_ONCE_INIT;
static Entry entries[MAX_CALLBACKS];
static unsigned long entry_seq = 0;
/* handles above 2^32 so that a shim truncating them to 32 bits is caught */
static HDSchedulerHandle next_handle = 0x100000000ul + 1;
static pthread_t sched_thread;
static volatile int sched_running = 0, sched_stop = 0;
static __thread int in_scheduler_thread = 0;
static double tick_start = 0.0;
static double timing_period[TIMING_RING], timing_dispatch[TIMING_RING];
static unsigned long timing_n = 0, ticks_total = 0, late_ticks = 0;

static void sched_init(void)
{
    pthread_mutexattr_t a;
    pthread_mutexattr_init(&a);
    pthread_mutexattr_settype(&a, PTHREAD_MUTEX_RECURSIVE);
    pthread_mutex_init(&sched_lock, &a);
    pthread_mutexattr_destroy(&a);
}

static void step_device(Device *d, double dt)
{
    pthread_mutex_lock(&dev_lock);
    d->t += dt;
    if (d->scripted) {
        for (int i = 0; i < 3; i++) {
            double w = 2 * M_PI * d->freq[i];
            d->j[i] = d->centre[i] + d->amp[i] * sin(w * d->t);
            d->jd[i] = d->amp[i] * w * cos(w * d->t);
        }
    } else {
        static const double lo[3] = {-0.98, 0.0, -0.81}, hi[3] = {0.98, 1.75, 1.25};
        for (int i = 0; i < 3; i++) {
            double tau = d->applied[i] * 1e-3;  /* mN*m -> N*m */
            d->jd[i] += dt * (tau - DAMPING * d->jd[i]) / INERTIA;
            d->j[i] += dt * d->jd[i];
        }
        for (int i = 0; i < 2; i++) {
            if (d->j[i] < lo[i]) { d->j[i] = lo[i]; d->jd[i] = 0; }
            if (d->j[i] > hi[i]) { d->j[i] = hi[i]; d->jd[i] = 0; }
        }
        double rel = d->j[2] - d->j[1];    /* the elbow's stop is relative */
        if (rel < lo[2]) { d->j[2] = d->j[1] + lo[2]; d->jd[2] = d->jd[1]; }
        if (rel > hi[2]) { d->j[2] = d->j[1] + hi[2]; d->jd[2] = d->jd[1]; }
    }
    pthread_mutex_unlock(&dev_lock);
}

static void dispatch(void)
{
    int order[MAX_CALLBACKS], n = 0;
    pthread_mutex_lock(&sched_lock);
    for (int i = 0; i < MAX_CALLBACKS; i++) {
        if (!entries[i].active) continue;
        int k = n++;   /* insertion sort: priority high first, then first scheduled */
        while (k > 0 && (entries[order[k - 1]].priority < entries[i].priority ||
                         (entries[order[k - 1]].priority == entries[i].priority &&
                          entries[order[k - 1]].seq > entries[i].seq))) {
            order[k] = order[k - 1]; k--;
        }
        order[k] = i;
    }
    for (int k = 0; k < n; k++) {
        Entry *e = &entries[order[k]];
        if (!e->active) continue;        /* unscheduled by an earlier callback */
        HDCallbackCode rc = e->cb(e->data);
        if (rc != HD_CALLBACK_CONTINUE || e->sync) {
            if (rc == HD_CALLBACK_CONTINUE && e->sync) continue;  /* sync: until DONE */
            e->active = 0; e->done = 1;
            pthread_cond_broadcast(&sched_cond);
        }
    }
    pthread_mutex_unlock(&sched_lock);
}

/* Absolute-time sleep on CLOCK_MONOTONIC (macOS lacks clock_nanosleep). */
static void sleep_until(const struct timespec *deadline)
{
#if defined(__APPLE__)
    for (;;) {
        struct timespec now, rel;
        clock_gettime(CLOCK_MONOTONIC, &now);
        long long ns = (long long)(deadline->tv_sec - now.tv_sec) * 1000000000LL
                       + (deadline->tv_nsec - now.tv_nsec);
        if (ns <= 0) return;
        rel.tv_sec = (time_t)(ns / 1000000000LL);
        rel.tv_nsec = (long)(ns % 1000000000LL);
        if (nanosleep(&rel, NULL) == 0) return;
    }
#else
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, deadline, NULL) == EINTR) {}
#endif
}

static void *scheduler_main(void *arg)
{
    (void)arg;
    in_scheduler_thread = 1;
    struct timespec next; clock_gettime(CLOCK_MONOTONIC, &next);
    double prev = now_s();
    while (!sched_stop) {
        long period_ns = (long)(1e9 / sched_rate + 0.5);
        next.tv_nsec += period_ns;
        while (next.tv_nsec >= 1000000000L) { next.tv_nsec -= 1000000000L; next.tv_sec++; }
        sleep_until(&next);
        double t = now_s();
        /* more than two periods late: skip ahead instead of bursting */
        double behind = t - ((double)next.tv_sec + 1e-9 * (double)next.tv_nsec);
        if (behind > 2.0 / sched_rate) {
            clock_gettime(CLOCK_MONOTONIC, &next);
            late_ticks++;
        }
        last_period = t - prev; prev = t;
        tick_start = t;
        for (int i = 0; i < NDEV; i++) if (devices[i].initialized) step_device(&devices[i], 1.0 / sched_rate);
        dispatch();
        double t1 = now_s();
        unsigned long slot = timing_n % TIMING_RING;
        timing_period[slot] = last_period;
        timing_dispatch[slot] = t1 - t;
        timing_n++; ticks_total++;
    }
    return NULL;
}

EXPORT void hdSetSchedulerRate(HDulong hz)
{
    if (hz < 100 || hz > 4000) { push_error(HD_INVALID_VALUE, 70, hdGetCurrentDevice()); return; }
    sched_rate = (double)hz;
}

EXPORT void hdStartScheduler(void)
{
    pthread_once(&sched_once, sched_init);
    pthread_mutex_lock(&sched_lock);
    if (sched_running) { pthread_mutex_unlock(&sched_lock); return; }
    sched_stop = 0;
    timing_n = 0; late_ticks = 0; last_period = 0.0;
    if (pthread_create(&sched_thread, NULL, scheduler_main, NULL) != 0) {
        pthread_mutex_unlock(&sched_lock);
        push_error(HD_TIMER_ERROR, 71, hdGetCurrentDevice());
        return;
    }
    sched_running = 1;
    pthread_mutex_unlock(&sched_lock);
}

EXPORT void hdStopScheduler(void)
{
    pthread_once(&sched_once, sched_init);
    if (!sched_running) return;
    if (in_scheduler_thread) { push_error(HD_INVALID_OPERATION, 72, hdGetCurrentDevice()); return; }
    sched_stop = 1;
    pthread_join(sched_thread, NULL);
    pthread_mutex_lock(&sched_lock);
    sched_running = 0;
    /* pending synchronous calls return; asynchronous ones stay scheduled */
    for (int i = 0; i < MAX_CALLBACKS; i++) {
        if (entries[i].active && entries[i].sync) { entries[i].active = 0; entries[i].done = 1; }
    }
    pthread_cond_broadcast(&sched_cond);
    pthread_mutex_unlock(&sched_lock);
}

static Entry *add_entry(HDSchedulerCallback cb, void *data, HDushort prio, int sync)
{
    for (int i = 0; i < MAX_CALLBACKS; i++) {
        if (!entries[i].active && !entries[i].sync) {   /* a sync slot frees when its caller wakes */
            Entry *e = &entries[i];
            e->cb = cb; e->data = data; e->priority = prio; e->sync = sync;
            e->done = 0; e->seq = entry_seq++;
            e->handle = next_handle++;
            e->active = 1;
            return e;
        }
    }
    push_error(HD_SCHEDULER_FULL, 80, hdGetCurrentDevice());
    return NULL;
}

EXPORT HDSchedulerHandle hdScheduleAsynchronous(HDSchedulerCallback cb, void *data, HDushort prio)
{
    pthread_once(&sched_once, sched_init);
    if (!cb) { push_error(HD_INVALID_VALUE, 81, hdGetCurrentDevice()); return 0; }
    pthread_mutex_lock(&sched_lock);
    Entry *e = add_entry(cb, data, prio, 0);
    HDSchedulerHandle h = e ? e->handle : 0;
    pthread_mutex_unlock(&sched_lock);
    return h;
}

EXPORT void hdScheduleSynchronous(HDSchedulerCallback cb, void *data, HDushort prio)
{
    pthread_once(&sched_once, sched_init);
    if (!cb) { push_error(HD_INVALID_VALUE, 82, hdGetCurrentDevice()); return; }
    if (!sched_running || in_scheduler_thread) {
        /* no scheduler thread (or called from a callback): run it here */
        for (int n = 0; n < 100000; n++) if (cb(data) != HD_CALLBACK_CONTINUE) return;
        return;
    }
    pthread_mutex_lock(&sched_lock);
    Entry *e = add_entry(cb, data, prio, 1);
    if (!e) { pthread_mutex_unlock(&sched_lock); return; }
    while (!e->done) pthread_cond_wait(&sched_cond, &sched_lock);
    e->sync = 0;   /* the slot is free again */
    pthread_mutex_unlock(&sched_lock);
}

static Entry *find_entry(HDSchedulerHandle h)
{
    for (int i = 0; i < MAX_CALLBACKS; i++)
        if (entries[i].handle == h && (entries[i].active || entries[i].done)) return &entries[i];
    return NULL;
}

EXPORT void hdUnschedule(HDSchedulerHandle h)
{
    pthread_once(&sched_once, sched_init);
    /* takes the dispatch lock: once this returns, the callback is not running
     * and will not be called again */
    pthread_mutex_lock(&sched_lock);
    Entry *e = find_entry(h);
    if (!e || !e->active || e->sync) {
        pthread_mutex_unlock(&sched_lock);
        push_error(HD_INVALID_OPERATION, 90, hdGetCurrentDevice());
        return;
    }
    e->active = 0; e->done = 1;
    pthread_cond_broadcast(&sched_cond);
    pthread_mutex_unlock(&sched_lock);
}

EXPORT HDboolean hdWaitForCompletion(HDSchedulerHandle h, HDint param)
{
    pthread_once(&sched_once, sched_init);
    pthread_mutex_lock(&sched_lock);
    Entry *e = find_entry(h);
    if (!e) { pthread_mutex_unlock(&sched_lock); push_error(HD_INVALID_OPERATION, 91, hdGetCurrentDevice()); return 0; }
    if (param == HD_WAIT_INFINITE) {
        while (e->active && sched_running && !in_scheduler_thread) pthread_cond_wait(&sched_cond, &sched_lock);
    }
    HDboolean still = (HDboolean)e->active;
    pthread_mutex_unlock(&sched_lock);
    return still;
}

EXPORT HDdouble hdGetSchedulerTimeStamp(void)
{
    return sched_running ? now_s() - tick_start : 0.0;
}

/* ---- test hooks -------------------------------------------------------- */
static Device *hook_dev(int i) { ensure_defaults(); return (i >= 0 && i < NDEV) ? &devices[i] : NULL; }

EXPORT int standin_device_count(void) { return NDEV; }
EXPORT const char *standin_device_name(int i) { return (i >= 0 && i < NDEV) ? DEVICE_NAMES[i] : NULL; }
EXPORT int standin_is_initialized(int i) { Device *d = hook_dev(i); return d ? d->initialized : -1; }

/* Restore every device's simulated state and fault settings (not init state). */
EXPORT void standin_reset(void)
{
    pthread_mutex_lock(&dev_lock);
    ensure_defaults();
    for (int i = 0; i < NDEV; i++) {
        Device *d = &devices[i];
        int init = d->initialized, caps[5];
        memcpy(caps, d->caps, sizeof(caps));
        device_defaults(d, i);
        d->initialized = init;
        if (init) memcpy(d->caps, caps, sizeof(caps));
    }
    fail_init_code = 0;
    pthread_mutex_unlock(&dev_lock);
    err_count = 0;
}

EXPORT int standin_set_joint_angles(int i, const double *j)
{
    Device *d = hook_dev(i); if (!d) return -1;
    pthread_mutex_lock(&dev_lock);
    d->scripted = 0;
    for (int k = 0; k < 3; k++) { d->j[k] = j[k]; d->jd[k] = 0.0; }
    pthread_mutex_unlock(&dev_lock);
    return 0;
}

/* A test hook's read of one of a device's double[3] fields, under the device lock. */
static int hook_read3(int i, size_t offset, double *out)
{
    Device *d = hook_dev(i); if (!d) return -1;
    pthread_mutex_lock(&dev_lock);
    memcpy(out, (const char *)d + offset, 3 * sizeof(double));
    pthread_mutex_unlock(&dev_lock);
    return 0;
}

EXPORT int standin_get_joint_angles(int i, double *out) { return hook_read3(i, offsetof(Device, j), out); }

EXPORT int standin_get_joint_velocities(int i, double *out) { return hook_read3(i, offsetof(Device, jd), out); }

/* Scripted path: j_k(t) = centre_k + amp_k * sin(2 pi freq_k t), t from now. */
EXPORT int standin_set_path(int i, const double *centre, const double *amp, const double *freq)
{
    Device *d = hook_dev(i); if (!d) return -1;
    pthread_mutex_lock(&dev_lock);
    for (int k = 0; k < 3; k++) { d->centre[k] = centre[k]; d->amp[k] = amp[k]; d->freq[k] = freq[k]; }
    d->t = 0.0;
    d->scripted = 1;
    pthread_mutex_unlock(&dev_lock);
    return 0;
}

EXPORT int standin_stop_path(int i)
{ Device *d = hook_dev(i); if (!d) return -1; d->scripted = 0; return 0; }

EXPORT int standin_set_gimbal(int i, const double *g)
{
    Device *d = hook_dev(i); if (!d) return -1;
    pthread_mutex_lock(&dev_lock);
    memcpy(d->gimbal, g, 3 * sizeof(double));
    pthread_mutex_unlock(&dev_lock);
    return 0;
}

EXPORT int standin_set_buttons(int i, int mask) { Device *d = hook_dev(i); if (!d) return -1; d->buttons = mask; return 0; }
EXPORT int standin_set_inkwell(int i, int in) { Device *d = hook_dev(i); if (!d) return -1; d->inkwell = in; return 0; }
EXPORT int standin_set_garbage_joint_angles(int i, int on) { Device *d = hook_dev(i); if (!d) return -1; d->garbage_angles = on; return 0; }

/* HD_CURRENT_JOINT_ANGLES stays at the present angles while the arm (and its
 * encoder values) keep moving, as reported under decimal-comma locales. */
EXPORT int standin_set_frozen_joint_angles(int i, int on)
{
    Device *d = hook_dev(i); if (!d) return -1;
    pthread_mutex_lock(&dev_lock);
    memcpy(d->frozen, d->j, sizeof(d->j));
    d->frozen_angles = on;
    pthread_mutex_unlock(&dev_lock);
    return 0;
}

/* status: HD_CALIBRATION_*; styles: bitmask of supported styles (0 keeps it) */
EXPORT int standin_set_calibration(int i, unsigned status, int styles)
{
    Device *d = hook_dev(i); if (!d) return -1;
    d->calibration = status;
    if (styles) d->calibration_styles = styles;
    return 0;
}

/* Deliver an HD error at the next hdBeginFrame of device i (in that thread).
 * 0x03xx (device/comm) errors persist on every later frame; 0x02xx (safety)
 * errors also switch the force output off, as the vendor's safety does. */
EXPORT int standin_inject_error(int i, unsigned code, int internal)
{
    Device *d = hook_dev(i); if (!d) return -1;
    d->pending_internal = internal;
    d->pending_error = code;
    return 0;
}

/* The next hdInitDevice fails with this error (one shot). */
EXPORT void standin_fail_init(unsigned code, int internal) { fail_init_code = code; fail_init_internal = internal; }

/* The LC_NUMERIC locale the last hdInitDevice ran under (the vendor driver
 * misreads its configuration under decimal-comma locales). */
EXPORT const char *standin_init_locale(void) { return init_locale; }

EXPORT int standin_get_last_torque(int i, double *out) { return hook_read3(i, offsetof(Device, last_torque), out); }

EXPORT int standin_get_applied_torque(int i, double *out) { return hook_read3(i, offsetof(Device, applied), out); }

EXPORT int standin_is_enabled(int i, unsigned cap)
{
    Device *d = hook_dev(i); if (!d) return -1;
    if (cap < HD_FORCE_OUTPUT || cap > HD_ONE_FRAME_LIMIT) return -1;
    return d->caps[cap - HD_FORCE_OUTPUT];
}

EXPORT unsigned long standin_frames(int i) { Device *d = hook_dev(i); return d ? d->frames : 0; }
EXPORT int standin_scheduler_running(void) { return sched_running; }
EXPORT double standin_scheduler_rate(void) { return sched_rate; }

EXPORT int standin_active_callbacks(void)
{
    pthread_once(&sched_once, sched_init);
    int n = 0;
    pthread_mutex_lock(&sched_lock);
    for (int i = 0; i < MAX_CALLBACKS; i++) n += entries[i].active && !entries[i].sync;
    pthread_mutex_unlock(&sched_lock);
    return n;
}

/* Copy the latest ticks' periods and dispatch times (s), oldest first. */
EXPORT int standin_get_timing(double *periods, double *dispatch_s, int max)
{
    unsigned long n = timing_n < TIMING_RING ? timing_n : TIMING_RING;
    if ((unsigned long)max < n) n = (unsigned long)max;
    unsigned long start = timing_n - n;
    for (unsigned long k = 0; k < n; k++) {
        unsigned long slot = (start + k) % TIMING_RING;
        periods[k] = timing_period[slot];
        dispatch_s[k] = timing_dispatch[slot];
    }
    return (int)n;
}

EXPORT void standin_clear_timing(void) { timing_n = 0; }
EXPORT unsigned long standin_late_ticks(void) { return late_ticks; }

/* A servo callback written in C doing the shim's per-frame work (the
 * benchmark's baseline). pUserData points at the device handle. */
EXPORT HDCallbackCode standin_c_servo_callback(void *data)
{
    HHD h = *(HHD *)data;
    double j[3], g[3], tq[3] = {0, 0, 0};
    int b;
    hdMakeCurrentDevice(h);
    hdBeginFrame(h);
    hdGetDoublev(HD_CURRENT_JOINT_ANGLES, j);
    hdGetDoublev(HD_CURRENT_GIMBAL_ANGLES, g);
    hdGetIntegerv(HD_CURRENT_BUTTONS, &b);
    (void)hdGetSchedulerTimeStamp();
    hdSetDoublev(HD_CURRENT_JOINT_TORQUE, tq);
    hdEndFrame(h);
    HDErrorInfo e = hdGetError();
    return e.errorCode == HD_SUCCESS ? HD_CALLBACK_CONTINUE : HD_CALLBACK_DONE;
}
