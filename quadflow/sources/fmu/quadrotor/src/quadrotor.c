/*
 * quadflow quadrotor: FMI 2.0 co-simulation FMU (modelIdentifier "quadflow_quadrotor").
 *
 * The equations are the C copy of quadflow.model.QuadModel.f (DESIGN.md section 2), written with the same
 * operations in the same order so that, with motor lag and drag off and the vehicle airborne, a trajectory
 * equals QuadModel.simulate(..., substeps=n) to rounding:
 *
 *   state s = [x y z vx vy vz phi theta psi w1 w2 w3]: world frame z up (gravity along -z), ZYX Euler angles,
 *   body rates in the body Front-Left-Up frame.
 *   groups  b/m, d*b/Jx, d*b/Jy, k/Jz, Jz/Jx computed from the physical parameters;
 *   mixer   U = sum u_i^2, tx = sum yhat_i u_i^2, ty = -sum xhat_i u_i^2, tz = sum yaw_sign_i u_i^2;
 *   p' = v;  v' = R(alpha) e3 (b/m) U - g e3;  alpha' = M(alpha) w (M = I when small_angle);
 *   w' = J^-1 (-w x J w + tau) written with the inertia ratios of the groups.
 *
 * Extras (all off by default except ground contact):
 *   tau_motor > 0   first-order motor lag um' = (u - um) / tau_motor; the rotors see um (outputs um1..um4).
 *                   um starts at the inputs' values when initialisation mode is left.
 *   drag_x/y/z > 0  linear drag per unit mass in the WORLD frame: v' -= drag .* v   [1/s].
 *   ground_contact  a flat ground at z = z_ground: after every RK4 substep that ends below the ground, or on it
 *                   while moving down, the vehicle is put on the ground: z = z_ground, velocities and body rates
 *                   zero, x, y and the Euler angles kept at their values before the substep (it can neither sink
 *                   nor slide, tilt or turn on the ground). It leaves the ground as soon as the thrust lifts
 *                   it. Output on_ground.
 *
 * doStep integrates the communication step H with n = ceil(H / step_size) equal classical RK4 substeps of
 * h = H / n (so h = min(step_size, H) when H <= step_size), commands held (zero-order hold).
 *
 * Build: gcc -std=c99 -Wall -Werror -O2 -shared -fPIC -Iinclude src/quadrotor.c -o quadflow_quadrotor.so -lm
 */

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#define MODEL_IDENTIFIER "quadflow_quadrotor"
/* must equal the guid attribute of modelDescription.xml (change both when the variables change) */
#define MODEL_GUID "{6a3c1f0e-9b7d-4c52-8e21-quadflow-0002}"

/* ---- value references (Real); modelDescription.xml and fmu/README.md list the same numbers ---- */
#define VR_X 0
#define VR_Y 1
#define VR_Z 2
#define VR_VX 3
#define VR_VY 4
#define VR_VZ 5
#define VR_PHI 6
#define VR_THETA 7
#define VR_PSI 8
#define VR_W1 9
#define VR_W2 10
#define VR_W3 11
#define VR_U1 12
#define VR_U2 13
#define VR_U3 14
#define VR_U4 15
#define VR_UM1 16
#define VR_UM2 17
#define VR_UM3 18
#define VR_UM4 19
#define VR_M 20
#define VR_D 21
#define VR_JX 22
#define VR_JY 23
#define VR_JZ 24
#define VR_B 25
#define VR_K 26
#define VR_GRAVITY 27
#define VR_STEP_SIZE 28
#define VR_TAU_MOTOR 29
#define VR_DRAG_X 30
#define VR_DRAG_Y 31
#define VR_DRAG_Z 32
#define VR_Z_GROUND 33
#define VR_XHAT1 34
#define VR_YHAT1 38
#define VR_YAW_SIGN1 42
#define VR_X_0 46
#define N_REAL 58
/* Boolean value references */
#define VR_SMALL_ANGLE 0
#define VR_GROUND_CONTACT 1
#define VR_ON_GROUND 2
#define N_BOOL 3

#define NS 12 /* rigid-body states */
#define NX 16 /* integrated states: rigid body + 4 motor states */

typedef enum { M_INSTANTIATED, M_INIT, M_STEP, M_TERMINATED, M_ERROR } Mode;

/* everything that fmi2GetFMUstate copies */
typedef struct {
    double r[N_REAL];
    fmi2Boolean bo[N_BOOL];
    double time;
    int mode;
} Data;

typedef struct {
    Data v;
    fmi2CallbackFunctions cb;
    char *name;
    int logging;
} Instance;

/* derived constants of one step (computed once per doStep) */
typedef struct {
    double bm, gx, gy, gz, rz; /* groups */
    double c1, c2, c3;         /* inertia-ratio coupling coefficients, as in QuadModel.f */
    double g;
    double mix[4][4]; /* rows: U, tx, ty, tz; columns: rotors */
    double tau;
    double drag[3];
    int small_angle;
} Consts;

static const double REAL_START[N_REAL] = {
    /* states (outputs; start = initial state) */
    0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
    /* u1..u4 */
    0, 0, 0, 0,
    /* um1..um4 */
    0, 0, 0, 0,
    /* m d Jx Jy Jz b k  (paper Table 1) */
    0.65, 0.165, 0.03, 0.025, 0.045, 3.50, 0.06,
    /* gravity step_size tau_motor drag_x drag_y drag_z z_ground */
    9.81, 0.001, 0, 0, 0, 0, 0,
    /* xhat1..4, yhat1..4, yaw_sign1..4: the paper's '+' layout */
    1, 0, -1, 0, 0, 1, 0, -1, 1, -1, 1, -1,
    /* x_0 .. w3_0 */
    0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0};

static const fmi2Boolean BOOL_START[N_BOOL] = {fmi2False, fmi2True, fmi2False};

static const char *REAL_NAME[N_REAL] = {
    "x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "w1", "w2", "w3",
    "u1", "u2", "u3", "u4", "um1", "um2", "um3", "um4",
    "m", "d", "Jx", "Jy", "Jz", "b", "k", "gravity", "step_size", "tau_motor", "drag_x", "drag_y", "drag_z",
    "z_ground", "xhat1", "xhat2", "xhat3", "xhat4", "yhat1", "yhat2", "yhat3", "yhat4",
    "yaw_sign1", "yaw_sign2", "yaw_sign3", "yaw_sign4",
    "x_0", "y_0", "z_0", "vx_0", "vy_0", "vz_0", "phi_0", "theta_0", "psi_0", "w1_0", "w2_0", "w3_0"};

/* ------------------------------------------------------------------ logging */
static void logmsg(Instance *c, fmi2Status st, const char *cat, const char *fmt, ...) {
    char buf[512];
    va_list ap;
    size_t i;
    if (c == NULL || c->cb.logger == NULL) return;
    if (st == fmi2OK && !c->logging) return;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    /* the message is passed as the format string of the (variadic) logger: no conversion specifiers */
    for (i = 0; buf[i] != '\0'; i++)
        if (buf[i] == '%') buf[i] = '#';
    c->cb.logger(c->cb.componentEnvironment, c->name, st, cat, buf);
}

static fmi2Status fail(Instance *c, const char *fn, const char *fmt, const char *detail) {
    logmsg(c, fmi2Error, "logStatusError", fmt, fn, detail);
    return fmi2Error;
}

static int not_allowed(Instance *c, const char *fn, int allowed_mask) {
    if (c == NULL) return 1;
    if (!((1 << c->v.mode) & allowed_mask)) {
        static const char *mn[] = {"instantiated", "initialization", "step", "terminated", "error"};
        logmsg(c, fmi2Error, "logStatusError", "%s: not allowed in %s mode", fn, mn[c->v.mode]);
        return 1;
    }
    return 0;
}

#define ANY ((1 << M_INSTANTIATED) | (1 << M_INIT) | (1 << M_STEP) | (1 << M_TERMINATED) | (1 << M_ERROR))
#define SETUP ((1 << M_INSTANTIATED) | (1 << M_INIT))
#define RUNNING ((1 << M_INSTANTIATED) | (1 << M_INIT) | (1 << M_STEP) | (1 << M_TERMINATED))

/* ------------------------------------------------------------------ the model */
static int is_pos(double v) { return isfinite(v) && v > 0.0; }
static int is_nonneg(double v) { return isfinite(v) && v >= 0.0; }

/* check the parameters; on a problem write a message into msg and return 0 */
static int check_params(const Data *v, char *msg, size_t n) {
    int i;
    const int pos[] = {VR_M, VR_D, VR_JX, VR_JY, VR_JZ, VR_B, VR_K, VR_GRAVITY, VR_STEP_SIZE};
    const int nonneg[] = {VR_TAU_MOTOR, VR_DRAG_X, VR_DRAG_Y, VR_DRAG_Z};
    for (i = 0; i < (int)(sizeof pos / sizeof pos[0]); i++)
        if (!is_pos(v->r[pos[i]])) {
            snprintf(msg, n, "parameter %s must be finite and > 0, got %g", REAL_NAME[pos[i]], v->r[pos[i]]);
            return 0;
        }
    for (i = 0; i < (int)(sizeof nonneg / sizeof nonneg[0]); i++)
        if (!is_nonneg(v->r[nonneg[i]])) {
            snprintf(msg, n, "parameter %s must be finite and >= 0 (0 = off), got %g", REAL_NAME[nonneg[i]],
                     v->r[nonneg[i]]);
            return 0;
        }
    for (i = VR_Z_GROUND; i < N_REAL; i++)
        if (!isfinite(v->r[i])) {
            snprintf(msg, n, "parameter %s must be finite, got %g", REAL_NAME[i], v->r[i]);
            return 0;
        }
    for (i = 0; i < 4; i++) {
        double s = v->r[VR_YAW_SIGN1 + i];
        if (s != 1.0 && s != -1.0) {
            snprintf(msg, n, "parameter %s must be +1 or -1, got %g", REAL_NAME[VR_YAW_SIGN1 + i], s);
            return 0;
        }
    }
    if (v->bo[VR_GROUND_CONTACT] && v->r[VR_X_0 + 2] < v->r[VR_Z_GROUND]) {
        snprintf(msg, n, "initial height z_0 = %g is below the ground z_ground = %g (set ground_contact false "
                 "to fly below it)", v->r[VR_X_0 + 2], v->r[VR_Z_GROUND]);
        return 0;
    }
    return 1;
}

static void make_consts(const Data *v, Consts *k) {
    const double *r = v->r;
    double m = r[VR_M], d = r[VR_D], jx = r[VR_JX], jy = r[VR_JY], jz = r[VR_JZ], b = r[VR_B], kk = r[VR_K];
    double jy_jx;
    int i;
    /* quadflow.params.groups_from_params */
    k->bm = b / m;
    k->gx = d * b / jx;
    k->gy = d * b / jy;
    k->gz = kk / jz;
    k->rz = jz / jx;
    /* QuadModel.f */
    jy_jx = k->gx / k->gy;
    k->c1 = jy_jx - k->rz;
    k->c2 = (k->rz - 1.0) / jy_jx;
    k->c3 = (1.0 - jy_jx) / k->rz;
    k->g = r[VR_GRAVITY];
    /* RotorLayout.mixer_matrix */
    for (i = 0; i < 4; i++) {
        k->mix[0][i] = 1.0;
        k->mix[1][i] = r[VR_YHAT1 + i];
        k->mix[2][i] = -r[VR_XHAT1 + i];
        k->mix[3][i] = r[VR_YAW_SIGN1 + i];
    }
    k->tau = r[VR_TAU_MOTOR];
    k->drag[0] = r[VR_DRAG_X];
    k->drag[1] = r[VR_DRAG_Y];
    k->drag[2] = r[VR_DRAG_Z];
    k->small_angle = v->bo[VR_SMALL_ANGLE] ? 1 : 0;
}

/* derivative of the NX states; ucmd = held commands (the rotors see them directly when tau == 0) */
static void deriv(const Consts *k, const double *s, const double *ucmd, double *ds) {
    const double *u = (k->tau > 0.0) ? s + NS : ucmd;
    double q[4], row[4];
    double sph, cph, sth, cth, sps, cps, a, w1, w2, w3;
    int i, j;
    /* QuadModel.mix: same branches, so +-1 and 0 coefficients round identically */
    for (i = 0; i < 4; i++) q[i] = u[i] * u[i];
    for (j = 0; j < 4; j++) {
        double acc = 0.0;
        for (i = 0; i < 4; i++) {
            double c = k->mix[j][i];
            if (c == 1.0)
                acc = acc + q[i];
            else if (c == -1.0)
                acc = acc - q[i];
            else if (c != 0.0)
                acc = acc + c * q[i];
        }
        row[j] = acc;
    }
    sph = sin(s[6]);
    cph = cos(s[6]);
    sth = sin(s[7]);
    cth = cos(s[7]);
    sps = sin(s[8]);
    cps = cos(s[8]);
    w1 = s[9];
    w2 = s[10];
    w3 = s[11];
    a = k->bm * row[0];
    ds[0] = s[3];
    ds[1] = s[4];
    ds[2] = s[5];
    ds[3] = (cph * sth * cps + sph * sps) * a;
    ds[4] = (cph * sth * sps - sph * cps) * a;
    ds[5] = cph * cth * a - k->g;
    for (i = 0; i < 3; i++)
        if (k->drag[i] != 0.0) ds[3 + i] = ds[3 + i] - k->drag[i] * s[3 + i];
    if (k->small_angle) {
        ds[6] = w1;
        ds[7] = w2;
        ds[8] = w3;
    } else {
        double tth = sth / cth;
        double qq = sph * w2 + cph * w3;
        ds[6] = w1 + tth * qq;
        ds[7] = cph * w2 - sph * w3;
        ds[8] = qq / cth;
    }
    ds[9] = k->c1 * w2 * w3 + k->gx * row[1];
    ds[10] = k->c2 * w1 * w3 + k->gy * row[2];
    ds[11] = k->c3 * w1 * w2 + k->gz * row[3];
    for (i = 0; i < 4; i++) ds[NS + i] = (k->tau > 0.0) ? (ucmd[i] - s[NS + i]) / k->tau : 0.0;
}

/* one classical RK4 step of size h, in QuadModel.rk4_step's operation order */
static void rk4(const Consts *k, double *s, const double *u, double h) {
    double k1[NX], k2[NX], k3[NX], k4[NX], tmp[NX];
    double hh = 0.5 * h, h6 = h / 6.0;
    int i;
    deriv(k, s, u, k1);
    for (i = 0; i < NX; i++) tmp[i] = s[i] + hh * k1[i];
    deriv(k, tmp, u, k2);
    for (i = 0; i < NX; i++) tmp[i] = s[i] + hh * k2[i];
    deriv(k, tmp, u, k3);
    for (i = 0; i < NX; i++) tmp[i] = s[i] + h * k3[i];
    deriv(k, tmp, u, k4);
    for (i = 0; i < NX; i++) s[i] = s[i] + h6 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
}

/* ------------------------------------------------------------------ FMI functions: common */
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    Instance *in = (Instance *)c;
    (void)nCategories;
    (void)categories;
    if (in == NULL) return fmi2Error;
    in->logging = loggingOn ? 1 : 0;
    return fmi2OK;
}

static void reset_data(Data *v) {
    memcpy(v->r, REAL_START, sizeof REAL_START);
    memcpy(v->bo, BOOL_START, sizeof BOOL_START);
    v->time = 0.0;
    v->mode = M_INSTANTIATED;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    Instance *in;
    Instance tmp;
    (void)fmuResourceLocation;
    (void)visible;
    if (functions == NULL) return NULL;
    memset(&tmp, 0, sizeof tmp);
    tmp.cb = *functions;
    tmp.name = (char *)(instanceName ? instanceName : MODEL_IDENTIFIER);
    tmp.logging = loggingOn ? 1 : 0;
    if (instanceName == NULL || instanceName[0] == '\0') {
        logmsg(&tmp, fmi2Error, "logStatusError", "fmi2Instantiate: missing instance name");
        return NULL;
    }
    if (fmuType != fmi2CoSimulation) {
        logmsg(&tmp, fmi2Error, "logStatusError", "fmi2Instantiate: this FMU supports co-simulation only");
        return NULL;
    }
    if (fmuGUID == NULL || strcmp(fmuGUID, MODEL_GUID) != 0) {
        logmsg(&tmp, fmi2Error, "logStatusError", "fmi2Instantiate: GUID %s does not match the binary's %s",
               fmuGUID ? fmuGUID : "(null)", MODEL_GUID);
        return NULL;
    }
    in = (Instance *)calloc(1, sizeof(Instance));
    if (in == NULL) return NULL;
    in->name = (char *)malloc(strlen(instanceName) + 1);
    if (in->name == NULL) {
        free(in);
        return NULL;
    }
    strcpy(in->name, instanceName);
    in->cb = *functions;
    in->logging = tmp.logging;
    reset_data(&in->v);
    return (fmi2Component)in;
}

void fmi2FreeInstance(fmi2Component c) {
    Instance *in = (Instance *)c;
    if (in == NULL) return;
    free(in->name);
    free(in);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    Instance *in = (Instance *)c;
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    if (not_allowed(in, "fmi2SetupExperiment", 1 << M_INSTANTIATED)) return fmi2Error;
    in->v.time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    Instance *in = (Instance *)c;
    if (not_allowed(in, "fmi2EnterInitializationMode", 1 << M_INSTANTIATED)) return fmi2Error;
    in->v.mode = M_INIT;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Instance *in = (Instance *)c;
    char msg[400];
    int i;
    if (not_allowed(in, "fmi2ExitInitializationMode", 1 << M_INIT)) return fmi2Error;
    if (!check_params(&in->v, msg, sizeof msg)) {
        in->v.mode = M_ERROR;
        return fail(in, "fmi2ExitInitializationMode", "%s: %s", msg);
    }
    for (i = 0; i < NS; i++) in->v.r[i] = in->v.r[VR_X_0 + i];
    for (i = 0; i < 4; i++) in->v.r[VR_UM1 + i] = in->v.r[VR_U1 + i];
    in->v.bo[VR_ON_GROUND] = (in->v.bo[VR_GROUND_CONTACT] && in->v.r[VR_Z] <= in->v.r[VR_Z_GROUND]) ? fmi2True
                                                                                                    : fmi2False;
    in->v.mode = M_STEP;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    Instance *in = (Instance *)c;
    if (not_allowed(in, "fmi2Terminate", (1 << M_STEP) | (1 << M_ERROR))) return fmi2Error;
    in->v.mode = M_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    Instance *in = (Instance *)c;
    if (in == NULL) return fmi2Error;
    reset_data(&in->v);
    return fmi2OK;
}

/* ------------------------------------------------------------------ get / set */
fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    Instance *in = (Instance *)c;
    size_t i;
    int before = 0;
    if (not_allowed(in, "fmi2GetReal", ANY)) return fmi2Error;
    if (nvr > 0 && (vr == NULL || value == NULL)) return fmi2Error;
    /* before initialisation ends the outputs report what they will start with */
    before = (in->v.mode == M_INSTANTIATED || in->v.mode == M_INIT);
    for (i = 0; i < nvr; i++) {
        fmi2ValueReference r = vr[i];
        if (r >= N_REAL) {
            logmsg(in, fmi2Error, "logStatusError", "fmi2GetReal: unknown value reference %u", (unsigned)r);
            return fmi2Error;
        }
        if (before && r < NS)
            value[i] = in->v.r[VR_X_0 + r];
        else if (before && r >= VR_UM1 && r < VR_UM1 + 4)
            value[i] = in->v.r[VR_U1 + (r - VR_UM1)];
        else
            value[i] = in->v.r[r];
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    Instance *in = (Instance *)c;
    size_t i;
    if (not_allowed(in, "fmi2SetReal", RUNNING)) return fmi2Error;
    if (nvr > 0 && (vr == NULL || value == NULL)) return fmi2Error;
    for (i = 0; i < nvr; i++) {
        fmi2ValueReference r = vr[i];
        if (r >= N_REAL) {
            logmsg(in, fmi2Error, "logStatusError", "fmi2SetReal: unknown value reference %u", (unsigned)r);
            return fmi2Error;
        }
        if (r < VR_U1 || (r >= VR_UM1 && r < VR_M)) {
            logmsg(in, fmi2Error, "logStatusError", "fmi2SetReal: %s is an output and cannot be set",
                   REAL_NAME[r]);
            return fmi2Error;
        }
        if (r >= VR_M && !(in->v.mode == M_INSTANTIATED || in->v.mode == M_INIT)) {
            logmsg(in, fmi2Error, "logStatusError",
                   "fmi2SetReal: parameter %s is fixed; set it before fmi2ExitInitializationMode "
                   "(fmi2Reset to change it)", REAL_NAME[r]);
            return fmi2Error;
        }
        in->v.r[r] = value[i];
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    Instance *in = (Instance *)c;
    (void)vr;
    (void)value;
    if (not_allowed(in, "fmi2GetInteger", ANY)) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    logmsg(in, fmi2Error, "logStatusError", "fmi2GetInteger: this FMU has no Integer variables");
    return fmi2Error;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    Instance *in = (Instance *)c;
    (void)vr;
    (void)value;
    if (not_allowed(in, "fmi2SetInteger", ANY)) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    logmsg(in, fmi2Error, "logStatusError", "fmi2SetInteger: this FMU has no Integer variables");
    return fmi2Error;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    Instance *in = (Instance *)c;
    size_t i;
    if (not_allowed(in, "fmi2GetBoolean", ANY)) return fmi2Error;
    if (nvr > 0 && (vr == NULL || value == NULL)) return fmi2Error;
    for (i = 0; i < nvr; i++) {
        if (vr[i] >= N_BOOL) {
            logmsg(in, fmi2Error, "logStatusError", "fmi2GetBoolean: unknown value reference %u", (unsigned)vr[i]);
            return fmi2Error;
        }
        if (vr[i] == VR_ON_GROUND && (in->v.mode == M_INSTANTIATED || in->v.mode == M_INIT))
            value[i] = (in->v.bo[VR_GROUND_CONTACT] && in->v.r[VR_X_0 + 2] <= in->v.r[VR_Z_GROUND]);
        else
            value[i] = in->v.bo[vr[i]];
    }
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    Instance *in = (Instance *)c;
    size_t i;
    if (not_allowed(in, "fmi2SetBoolean", SETUP)) return fmi2Error;
    if (nvr > 0 && (vr == NULL || value == NULL)) return fmi2Error;
    for (i = 0; i < nvr; i++) {
        if (vr[i] >= N_BOOL) {
            logmsg(in, fmi2Error, "logStatusError", "fmi2SetBoolean: unknown value reference %u", (unsigned)vr[i]);
            return fmi2Error;
        }
        if (vr[i] == VR_ON_GROUND) {
            logmsg(in, fmi2Error, "logStatusError", "fmi2SetBoolean: on_ground is an output and cannot be set");
            return fmi2Error;
        }
        in->v.bo[vr[i]] = value[i] ? fmi2True : fmi2False;
    }
    return fmi2OK;
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    Instance *in = (Instance *)c;
    (void)vr;
    (void)value;
    if (not_allowed(in, "fmi2GetString", ANY)) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    logmsg(in, fmi2Error, "logStatusError", "fmi2GetString: this FMU has no String variables");
    return fmi2Error;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    Instance *in = (Instance *)c;
    (void)vr;
    (void)value;
    if (not_allowed(in, "fmi2SetString", ANY)) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    logmsg(in, fmi2Error, "logStatusError", "fmi2SetString: this FMU has no String variables");
    return fmi2Error;
}

/* ------------------------------------------------------------------ FMU state (a copy of Data) */
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    Instance *in = (Instance *)c;
    if (not_allowed(in, "fmi2GetFMUstate", RUNNING) || FMUstate == NULL) return fmi2Error;
    if (*FMUstate == NULL) {
        *FMUstate = calloc(1, sizeof(Data));
        if (*FMUstate == NULL) return fmi2Error;
    }
    memcpy(*FMUstate, &in->v, sizeof(Data));
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    Instance *in = (Instance *)c;
    if (not_allowed(in, "fmi2SetFMUstate", RUNNING) || FMUstate == NULL) return fmi2Error;
    memcpy(&in->v, FMUstate, sizeof(Data));
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    (void)c;
    if (FMUstate == NULL) return fmi2Error;
    free(*FMUstate);
    *FMUstate = NULL;
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    (void)c;
    (void)FMUstate;
    if (size == NULL) return fmi2Error;
    *size = sizeof(Data);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    Instance *in = (Instance *)c;
    if (FMUstate == NULL || serializedState == NULL || size != sizeof(Data))
        return fail(in, "fmi2SerializeFMUstate", "%s: %s", "bad state or buffer size");
    memcpy(serializedState, FMUstate, sizeof(Data));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    Instance *in = (Instance *)c;
    if (serializedState == NULL || FMUstate == NULL || size != sizeof(Data))
        return fail(in, "fmi2DeSerializeFMUstate", "%s: %s", "bad buffer or size");
    if (*FMUstate == NULL) {
        *FMUstate = calloc(1, sizeof(Data));
        if (*FMUstate == NULL) return fmi2Error;
    }
    memcpy(*FMUstate, serializedState, sizeof(Data));
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    (void)vUnknown_ref;
    (void)nUnknown;
    (void)vKnown_ref;
    (void)nKnown;
    (void)dvKnown;
    (void)dvUnknown;
    return fail((Instance *)c, "fmi2GetDirectionalDerivative", "%s: %s", "not supported");
}

/* ------------------------------------------------------------------ model exchange: not supported */
#define ME_UNSUPPORTED(fn) return fail((Instance *)c, fn, "%s: %s", "model exchange is not supported")

fmi2Status fmi2EnterEventMode(fmi2Component c) { ME_UNSUPPORTED("fmi2EnterEventMode"); }
fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *eventInfo) {
    (void)eventInfo;
    ME_UNSUPPORTED("fmi2NewDiscreteStates");
}
fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) { ME_UNSUPPORTED("fmi2EnterContinuousTimeMode"); }
fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint;
    (void)enterEventMode;
    (void)terminateSimulation;
    ME_UNSUPPORTED("fmi2CompletedIntegratorStep");
}
fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    (void)time;
    ME_UNSUPPORTED("fmi2SetTime");
}
fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    (void)x;
    (void)nx;
    ME_UNSUPPORTED("fmi2SetContinuousStates");
}
fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    (void)derivatives;
    (void)nx;
    ME_UNSUPPORTED("fmi2GetDerivatives");
}
fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    (void)eventIndicators;
    (void)ni;
    ME_UNSUPPORTED("fmi2GetEventIndicators");
}
fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    (void)x;
    (void)nx;
    ME_UNSUPPORTED("fmi2GetContinuousStates");
}
fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    (void)x_nominal;
    (void)nx;
    ME_UNSUPPORTED("fmi2GetNominalsOfContinuousStates");
}

/* ------------------------------------------------------------------ co-simulation */
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return fail((Instance *)c, "fmi2SetRealInputDerivatives", "%s: %s",
                "not supported (commands are held constant over a step)");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return fail((Instance *)c, "fmi2GetRealOutputDerivatives", "%s: %s", "not supported");
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    Instance *in = (Instance *)c;
    Consts k;
    double s[NX], u[4], h, hmax, zg, ratio;
    long n, j;
    int i, ground;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (not_allowed(in, "fmi2DoStep", 1 << M_STEP)) return fmi2Error;
    if (!(communicationStepSize > 0.0) || !isfinite(communicationStepSize)) {
        logmsg(in, fmi2Error, "logStatusError", "fmi2DoStep: communicationStepSize must be finite and > 0, got %g",
               communicationStepSize);
        return fmi2Error;
    }
    for (i = 0; i < 4; i++) {
        u[i] = in->v.r[VR_U1 + i];
        if (!isfinite(u[i])) {
            logmsg(in, fmi2Error, "logStatusError", "fmi2DoStep: input u%d is not finite (%g) at t = %g", i + 1,
                   u[i], currentCommunicationPoint);
            return fmi2Error;
        }
    }
    make_consts(&in->v, &k);
    hmax = in->v.r[VR_STEP_SIZE];
    /* as many equal substeps as needed so that each is <= step_size (1e-12 relative slack against rounding
       of H / step_size, e.g. 0.01 / 0.0025) */
    ratio = communicationStepSize / hmax;
    n = (long)ceil(ratio * (1.0 - 1e-12));
    if (n < 1) n = 1;
    if ((double)n > 1e9) {
        logmsg(in, fmi2Error, "logStatusError", "fmi2DoStep: %g substeps needed (step %g / step_size %g)",
               (double)n, communicationStepSize, hmax);
        return fmi2Error;
    }
    h = communicationStepSize / (double)n;
    for (i = 0; i < NS; i++) s[i] = in->v.r[i];
    for (i = 0; i < 4; i++) s[NS + i] = in->v.r[VR_UM1 + i];
    if (k.tau <= 0.0)
        for (i = 0; i < 4; i++) s[NS + i] = u[i];
    zg = in->v.r[VR_Z_GROUND];
    ground = in->v.bo[VR_ON_GROUND] ? 1 : 0;
    for (j = 0; j < n; j++) {
        double before[NS];
        memcpy(before, s, sizeof before);
        rk4(&k, s, u, h);
        if (in->v.bo[VR_GROUND_CONTACT]) {
            if (s[2] < zg || (s[2] <= zg && s[5] <= 0.0)) {
                /* resting on the ground: horizontal position and attitude as before the substep, at rest */
                s[0] = before[0];
                s[1] = before[1];
                s[2] = zg;
                for (i = 3; i < 6; i++) s[i] = 0.0;
                for (i = 6; i < 9; i++) s[i] = before[i];
                for (i = 9; i < 12; i++) s[i] = 0.0;
                ground = 1;
            } else {
                ground = 0;
            }
        }
    }
    for (i = 0; i < NX; i++)
        if (!isfinite(s[i])) {
            in->v.mode = M_ERROR;
            logmsg(in, fmi2Error, "logStatusError",
                   "fmi2DoStep: the state became non-finite (%s) in the step from t = %g; the model diverged",
                   i < NS ? REAL_NAME[i] : "motor state", currentCommunicationPoint);
            return fmi2Error;
        }
    for (i = 0; i < NS; i++) in->v.r[i] = s[i];
    for (i = 0; i < 4; i++) in->v.r[VR_UM1 + i] = s[NS + i];
    in->v.bo[VR_ON_GROUND] = ground ? fmi2True : fmi2False;
    in->v.time = currentCommunicationPoint + communicationStepSize;
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    return fail((Instance *)c, "fmi2CancelStep", "%s: %s", "not supported (doStep is synchronous)");
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)s;
    (void)value;
    return fail((Instance *)c, "fmi2GetStatus", "%s: %s", "not supported (doStep is synchronous)");
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    Instance *in = (Instance *)c;
    if (in == NULL || value == NULL) return fmi2Error;
    if (s == fmi2LastSuccessfulTime) {
        *value = in->v.time;
        return fmi2OK;
    }
    return fail(in, "fmi2GetRealStatus", "%s: %s", "only fmi2LastSuccessfulTime is supported");
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)s;
    (void)value;
    return fail((Instance *)c, "fmi2GetIntegerStatus", "%s: %s", "not supported");
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    Instance *in = (Instance *)c;
    if (in == NULL || value == NULL) return fmi2Error;
    if (s == fmi2Terminated) {
        *value = fmi2False;
        return fmi2OK;
    }
    return fail(in, "fmi2GetBooleanStatus", "%s: %s", "only fmi2Terminated is supported");
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)s;
    (void)value;
    return fail((Instance *)c, "fmi2GetStringStatus", "%s: %s", "not supported");
}
