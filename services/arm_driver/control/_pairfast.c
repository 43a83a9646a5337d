/* services.arm_driver.control._pairfast: the whole PairController tick (pair.py) in one C call per pair.
 *
 * Why C: the numpy tick is about a hundred ufunc calls on [2, J] arrays, and each pays the interpreter's and
 * numpy's dispatch, which is most of its cost and moves with the host; the arithmetic itself is a few hundred
 * flops. C is a plain extension module, built when the install has a compiler (setuptools, optional = true),
 * that starts with the process (no JIT warm-up) and depends on nothing but the Python headers.
 *
 * The numpy controller stays the reference and the fallback: CompiledPairController (fast.py) builds every
 * buffer through PairController.__init__ and hands them here, so the estimates (.leader/.follower views),
 * tau_ref, the limiter's `active` and the reference buffers are the very same arrays on both paths. This file
 * repeats pair.py's, observers.py's, models.py's (parametric) and limits.py's arithmetic in the same order;
 * tests/control/test_compiled_controller.py checks both agree within 1e-12 over 10 s of random ticks in every
 * mode. Comparisons are written so that NaN propagates as numpy's maximum/minimum/sign do.
 *
 * Model-based compensation (MujocoModel): the plant model runs in MuJoCo through its Python bindings, so the
 * kernel calls model.update(pos, vel, j_n, dt) back between the velocity and the torque observers; the rest of
 * the tick stays here. That path allocates the dt float per tick (the parametric path allocates nothing).
 *
 * Compile without FMA contraction (-ffp-contract=off): a fused a*b+c rounds once where numpy rounds twice.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "../../../common/_ndarray_fields.h"

enum { M_IDLE, M_TELEOP, M_AUTONOMOUS, M_UNILATERAL, M_HOLD, M_REPLAY, M_ESTOP, N_MODES }; /* pair.MODES */
enum { C_NONE, C_DOB, C_GRAV };

/* Every float64 buffer the tick reads or writes, by the name fast.py gives it, and its size in units of n. */
#define BUFFERS(X)                                                                                           \
    X(in_pos, 2) X(in_cur, 2) X(pos, 2) X(vel, 2) X(tau_m, 2) X(tau_dis, 2) X(tau_res, 2) X(y_dob, 2)         \
    X(y_rfob, 2) X(g_v, 2) X(g_dob, 2) X(g_rfob, 2) X(j_n, 2) X(k_t_obs, 2) X(tau_ref, 2) X(comp, 2)           \
    X(out, 2) X(blend_from, 2) X(blend_off, 2) X(hold_pos, 2) X(hold_kp, 2) X(hold_kd, 2) X(k_t, 2)           \
    X(ref_pos, 1) X(ref_vel, 1) X(ref_tau, 1) X(kp, 1) X(kd, 1) X(kf, 1) X(auto_band, 1) X(auto_give, 1)      \
    X(position_law, 1)                                                                                       \
    X(grav, 2) X(fric, 2) X(total, 2) X(grav_a, 0) X(grav_b, 0) X(grav_c, 2) X(grav_s, 2) X(fc, 2) X(fv, 2)   \
    X(inv_eps, 2) X(lim_mid, 2) X(lim_half, 2) X(lim_reserve, 2) X(tau_cap, 2) X(two_a_brake, 2) X(vel_limit, 2)                \
    X(current_limit, 2) X(active, 2) X(braking, 2) X(coupling, 0)

/* The keep-out planes' buffers (limits.JointLimiter): per row and plane ([2, K]) or per plane and joint ([K, n]). */
#define PLANE_BUFFERS(X)                                                                                     \
    X(plane_off, 2) X(plane_two_a, 2) X(plane_dist, 2) X(plane_speed, 2) X(plane_active, 2)                   \
    X(plane_braking, 2) X(normals, 0) X(plane_sign, 0) X(plane_brake, 0)

#define DECL(name, rows) double *name;
#define COUNT(name, rows) +1
#define N_BUFFERS (0 BUFFERS(COUNT) PLANE_BUFFERS(COUNT))
#define MAX_PLANES 16

typedef struct {
    PyObject_HEAD
    int n;
    int n_planes; /* keep-out planes, 0..MAX_PLANES */
    int has_coupling; /* any coupled joints (walls.coupled) */
    BUFFERS(DECL)
    PLANE_BUFFERS(DECL)
    double *momentum; /* NULL: the RFOB uses J_n * g * v (parametric model) */
    Py_buffer views[N_BUFFERS + 1];
    int n_views;
    /* parameters (fixed at construction) */
    double dt, dt_max, blend_s, estop_damping, wall_kp, wall_kd, wall_margin, inv_band, vel_damping;
    int auto_any;
    /* state the Python side reads and sets between ticks */
    int mode, position_only, started, blend_pending;
    long long ticks;
    double blend_t;
    /* Python objects */
    PyObject *obs;          /* Observers: .started is kept true while this runs */
    PyObject *model_update; /* MujocoModel.update, or None for the parametric model done here */
    PyObject *py_in_pos, *py_pos, *py_vel, *py_j_n; /* the arrays model.update is called with */
    PyObject *result;       /* the (i_leader, i_follower) views tuple every step returns */
    PyObject *coerce;       /* x -> float64 contiguous [n] array, for inputs that are not already one */
} Kernel;

/* numpy's maximum/minimum/sign/abs on doubles, NaN included */
static inline double np_max(double a, double b) { return (a >= b || a != a) ? a : b; }
static inline double np_min(double a, double b) { return (a <= b || a != a) ? a : b; }
static inline double np_sign(double a) { return a > 0.0 ? 1.0 : a < 0.0 ? -1.0 : a; /* 0 -> 0, NaN -> NaN */ }
static inline double clamp_dt(const Kernel *k, double dt) { return fmin(fmax(dt, 1e-6), k->dt_max); }

/* -- plant model (models.ParametricModel) ------------------------------------------------------------------ */
static void model_parametric(Kernel *k, const double *pos, const double *vel) {
    const int n = k->n;
    for (int r = 0; r < 2; r++) {
        const double *p = pos + r * n, *v = vel + r * n;
        double *g = k->grav + r * n;
        double u[64];
        for (int j = 0; j < n; j++) { /* phi = pos @ A; u = c*cos(phi) + s*sin(phi) */
            double phi = 0.0;
            for (int i = 0; i < n; i++) phi += p[i] * k->grav_a[i * n + j];
            u[j] = cos(phi) * k->grav_c[r * n + j] + sin(phi) * k->grav_s[r * n + j];
        }
        for (int j = 0; j < n; j++) { /* grav = u @ B */
            double acc = 0.0;
            for (int i = 0; i < n; i++) acc += u[i] * k->grav_b[i * n + j];
            g[j] = acc;
        }
        for (int j = 0; j < n; j++) { /* fric = fc*tanh(v/eps) + fv*v */
            const int x = r * n + j;
            k->fric[x] = tanh(v[j] * k->inv_eps[x]) * k->fc[x] + v[j] * k->fv[x];
            k->total[x] = g[j] + k->fric[x];
        }
    }
}

static int model_update(Kernel *k, PyObject *pos, double dt, int with_dt) {
    if (k->model_update == Py_None) {
        model_parametric(k, pos == k->py_in_pos ? k->in_pos : k->pos, k->vel);
        return 0;
    }
    PyObject *args[5] = {NULL, pos, k->py_vel, k->py_j_n, NULL};
    if (with_dt && !(args[4] = PyFloat_FromDouble(dt))) return -1;
    PyObject *r = PyObject_Vectorcall(k->model_update, args + 1, (with_dt ? 4 : 3) | PY_VECTORCALL_ARGUMENTS_OFFSET,
                                      NULL);
    Py_XDECREF(args[4]);
    if (!r) return -1;
    Py_DECREF(r);
    return 0;
}

/* -- observers (observers.Observers) ----------------------------------------------------------------------- */
static void observers_reset(Kernel *k) {
    for (int x = 0; x < 2 * k->n; x++) {
        k->pos[x] = k->in_pos[x];
        k->vel[x] = 0.0;
        k->tau_m[x] = k->k_t_obs[x] * k->in_cur[x];
        k->y_dob[x] = k->total[x];
        k->y_rfob[x] = 0.0;
        k->tau_dis[x] = k->total[x];
        k->tau_res[x] = 0.0;
    }
}

static void observers_velocity(Kernel *k, double dt) {
    dt = clamp_dt(k, dt);
    for (int x = 0; x < 2 * k->n; x++) {
        double v = k->vel[x] + (k->in_pos[x] - k->pos[x]) * k->g_v[x];
        k->vel[x] = v / (k->g_v[x] * dt + 1.0);
        k->pos[x] = k->in_pos[x];
    }
}

/* first-order LPF by backward Euler: y = (y + g*dt*x) / (1 + g*dt) */
static inline double lpf(double y, double x, double g, double dt) {
    double a = g * dt;
    return (y + a * x) / (a + 1.0);
}

static void observers_torque(Kernel *k, double dt) {
    dt = clamp_dt(k, dt);
    for (int x = 0; x < 2 * k->n; x++) {
        double tm = k->k_t_obs[x] * k->in_cur[x];
        k->tau_m[x] = tm;
        double jg = k->j_n[x] * k->g_dob[x] * k->vel[x]; /* DOB */
        k->y_dob[x] = lpf(k->y_dob[x], tm + jg, k->g_dob[x], dt);
        k->tau_dis[x] = k->y_dob[x] - jg;
        jg = k->momentum ? k->g_rfob[x] * k->momentum[x] : k->j_n[x] * k->g_rfob[x] * k->vel[x]; /* RFOB */
        k->y_rfob[x] = lpf(k->y_rfob[x], (tm + jg) - k->total[x], k->g_rfob[x], dt);
        k->tau_res[x] = k->y_rfob[x] - jg;
    }
}

/* -- mode laws (pair.PairController._bilateral / _pd / _law) ----------------------------------------------- */
static void law_bilateral(Kernel *k, const double *lp, const double *lv, const double *lt, int force_first) {
    const int n = k->n;
    const double *pf = k->pos + n, *vf = k->vel + n, *rf = k->tau_res + n;
    for (int j = 0; j < n; j++) {
        double u = pf[j] - lp[j];
        if (force_first && k->auto_any) { /* soften the position error inside auto_band */
            double w = np_max(np_min(u, k->auto_band[j]), -k->auto_band[j]);
            u -= w * k->auto_give[j];
        }
        u = (u * k->kp[j] + (vf[j] - lv[j]) * k->kd[j]) * 0.5;
        double f = (lt[j] + rf[j]) * k->kf[j] * 0.5;
        k->tau_ref[j] = k->j_n[j] * u - f;
        k->tau_ref[n + j] = -(k->j_n[n + j] * u) - f;
    }
}

/* only: NULL for every joint, else the joints where only[j] != 0 (position_law: pair.py's np.putmask) */
static void law_pd(Kernel *k, int row, const double *target, const double *target_vel, const double *only) {
    const int n = k->n, o = row * n;
    for (int j = 0; j < n; j++) {
        if (only && only[j] == 0.0) continue;
        double u = (target[j] - k->pos[o + j]) * k->hold_kp[o + j];
        double w = (target_vel ? target_vel[j] - k->vel[o + j] : -k->vel[o + j]) * k->hold_kd[o + j];
        k->tau_ref[o + j] = k->j_n[o + j] * (u + w);
    }
}

static void zero_row(Kernel *k, double *a, int row) { memset(a + row * k->n, 0, sizeof(double) * k->n); }

static void law(Kernel *k) {
    const int n = k->n;
    switch (k->mode) {
    case M_TELEOP: law_bilateral(k, k->pos, k->vel, k->tau_res, 0); break;
    case M_AUTONOMOUS:
    case M_REPLAY:
        if (k->position_only) law_pd(k, 1, k->ref_pos, k->ref_vel, NULL);
        else {
            law_bilateral(k, k->ref_pos, k->ref_vel, k->ref_tau, 1);
            law_pd(k, 1, k->ref_pos, k->ref_vel, k->position_law); /* outside force_joints */
        }
        zero_row(k, k->tau_ref, 0);
        break;
    case M_UNILATERAL:
        law_pd(k, 1, k->pos, k->vel, NULL);
        zero_row(k, k->tau_ref, 0);
        break;
    case M_HOLD:
        law_pd(k, 0, k->hold_pos, NULL, NULL);
        law_pd(k, 1, k->hold_pos + n, NULL, NULL);
        break;
    case M_ESTOP:
        for (int x = 0; x < 2 * n; x++) k->tau_ref[x] = k->vel[x] * -k->estop_damping;
        break;
    }
    static const int comp_of[N_MODES][2] = {
        [M_IDLE] = {C_NONE, C_NONE}, [M_TELEOP] = {C_DOB, C_DOB},     [M_AUTONOMOUS] = {C_GRAV, C_DOB},
        [M_REPLAY] = {C_GRAV, C_DOB}, [M_UNILATERAL] = {C_GRAV, C_DOB}, [M_HOLD] = {C_DOB, C_DOB},
        [M_ESTOP] = {C_NONE, C_NONE}};
    for (int r = 0; r < 2; r++) {
        int kind = comp_of[k->mode][r];
        const double *src = kind == C_DOB ? k->tau_dis : kind == C_GRAV ? k->grav : NULL;
        if (src) memcpy(k->comp + r * n, src + r * n, sizeof(double) * n);
        else zero_row(k, k->comp, r);
    }
}

/* -- limiter (limits.JointLimiter): kept as one function so a change there ports here in one place ----------
 * limits.py's module docstring has the equations (walls the law cannot push through, the braking envelope,
 * over-speed, the keep-out planes); this is the same arithmetic per element, in numpy's order: over-speed
 * fade, keep-out fade, keep-out spring, damper and braking, coupled fade, joint walls, over-speed damper. numpy takes
 * its full path for every joint and plane when any of them needs it; for a joint or a (row, plane) that does
 * not (outside its walls, under vel_limit, inside the envelope) that path adds exact zeros, so skipping it
 * here gives the same numbers. */
static void limiter_enforce(Kernel *k, double *desired) {
    const double margin = k->wall_margin, inv_band = k->inv_band;
    const int n = k->n, np_ = k->n_planes;
    unsigned char need[128];
    int any_need = 0;
    /* over-speed fade of the joints that need the full path */
    for (int x = 0; x < 2 * n; x++) {
        const double v = k->vel[x], c = k->pos[x] - k->lim_mid[x];
        const double d = k->lim_half[x] - fabs(c); /* distance to the nearest hard limit */
        const double ov = fabs(v) - k->vel_limit[x];
        need[x] = np_max(np_max(v * v - (d - k->lim_reserve[x]) * k->two_a_brake[x], ov), margin - d) > 0.0;
        any_need |= need[x];
        if (!need[x]) continue;
        /* over-speed: the law's push along the motion fades out past vel_limit */
        const double keep = np_min(np_max(ov * inv_band, 0.0), 1.0);
        const double sv = np_sign(v);
        desired[x] -= np_max(sv * desired[x], 0.0) * keep * sv;
    }
    /* keep-out planes: distance and speed along each normal; for those that need it, the fade of every
     * joint's push toward the plane */
    double pen_of[2 * MAX_PLANES], wall_of[2 * MAX_PLANES];
    unsigned char pneed[2 * MAX_PLANES];
    for (int r = 0; r < 2; r++) {
        const double *p = k->pos + r * n, *v = k->vel + r * n;
        double *dr = desired + r * n;
        for (int q = 0; q < np_; q++) {
            const int y = r * np_ + q;
            const double *nq = k->normals + q * n, *sq = k->plane_sign + q * n;
            double dot = 0.0, spd = 0.0;
            for (int j = 0; j < n; j++) dot += p[j] * nq[j];
            for (int j = 0; j < n; j++) spd += v[j] * nq[j];
            const double d = k->plane_off[y] - dot;
            k->plane_dist[y] = d;
            k->plane_speed[y] = spd;
            pneed[y] = np_max(spd * spd - k->plane_two_a[y] * d, margin - d) > 0.0;
            if (!pneed[y]) {
                k->plane_active[y] = 0.0;
                k->plane_braking[y] = 0.0;
                continue;
            }
            const double pen = np_max(margin - d, 0.0), in_wall = np_sign(pen);
            double keep = np_max(pen * (-1.0 / margin) + 1.0, 0.0);
            const double t = sqrt(np_max(d, 0.0) * k->plane_two_a[y]);
            const double over = np_min(np_max((spd - t) * inv_band, 0.0), 1.0);
            k->plane_braking[y] = over;
            keep *= 1.0 - over;
            keep -= 1.0;
            k->plane_active[y] = np_max(in_wall, np_sign(over));
            pen_of[y] = pen, wall_of[y] = in_wall;
            for (int j = 0; j < n; j++) {
                double tin = np_max(sq[j] * dr[j], 0.0);
                tin *= keep;
                tin *= sq[j];
                dr[j] += tin;
            }
        }
    }
    /* keep-out spring and damper along each normal, braking of the joints moving toward a plane: before the
     * joint walls, which fade this push like the law's (a keep-out never shoves a joint through its limit) */
    for (int r = 0; r < 2; r++) {
        double *dr = desired + r * n;
        for (int q = 0; q < np_; q++) {
            const int y = r * np_ + q;
            if (!pneed[y]) continue;
            const double *nq = k->normals + q * n, *bq = k->plane_brake + q * n, *sq = k->plane_sign + q * n;
            const double *v = k->vel + r * n;
            const double push = pen_of[y] * k->wall_kp + k->plane_speed[y] * k->wall_kd * wall_of[y];
            const double over = k->plane_braking[y];
            for (int j = 0; j < n; j++) dr[j] -= push * nq[j];
            for (int j = 0; j < n; j++) { /* braking, on the joints moving toward the plane */
                double w = np_min(np_max(v[j] * sq[j] * inv_band, 0.0), 1.0);
                w *= bq[j];
                w *= over;
                dr[j] -= w;
            }
        }
    }
    /* coupled fade (limits.py "Coupled joints"): each joint's braking envelope fades its group's pushes in its
     * braking direction, before the joint walls so that a joint's own wall and braking are never faded */
    if (k->has_coupling && any_need) { /* no joint braking: every fade is zero */
        double up[128], dn[128];
        for (int x = 0; x < 2 * n; x++) {
            up[x] = dn[x] = 0.0;
            if (!need[x]) continue; /* outside its walls and inside its envelope: over is 0 */
            const double v = k->vel[x], c = k->pos[x] - k->lim_mid[x];
            const double d = k->lim_half[x] - fabs(c), s = np_sign(c);
            const double t = sqrt(np_max(d - k->lim_reserve[x], 0.0) * k->two_a_brake[x]);
            const double over = np_min(np_max((s * v - t) * inv_band, 0.0), 1.0);
            up[x] = np_max(-s, 0.0) * over;
            dn[x] = np_max(s, 0.0) * over;
        }
        for (int r = 0; r < 2; r++) {
            double *dr = desired + r * n;
            const double *ur = up + r * n, *nr = dn + r * n;
            for (int q = 0; q < n; q++) {
                double fu = 0.0, fd = 0.0;
                for (int j = 0; j < n; j++) fu += ur[j] * k->coupling[j * n + q];
                for (int j = 0; j < n; j++) fd += nr[j] * k->coupling[j * n + q];
                fu = np_min(fu, 1.0), fd = np_min(fd, 1.0);
                dr[q] -= np_max(dr[q], 0.0) * fu;
                dr[q] -= np_min(dr[q], 0.0) * fd;
            }
        }
    }
    /* joint walls */
    for (int x = 0; x < 2 * k->n; x++) {
        if (!need[x]) {
            k->active[x] = 0.0;
            k->braking[x] = 0.0;
            continue;
        }
        const double v = k->vel[x], c = k->pos[x] - k->lim_mid[x];
        const double d = k->lim_half[x] - fabs(c);
        /* nearest limit's direction, depth into its soft wall, the fraction of the law kept */
        const double s = np_sign(c);
        const double pen = np_max(margin - d, 0.0);
        const double in_wall = np_sign(pen);
        double keep = np_max(pen * (-1.0 / margin) + 1.0, 0.0);
        /* braking envelope */
        double t = sqrt(np_max(d - k->lim_reserve[x], 0.0) * k->two_a_brake[x]);
        const double over = np_min(np_max((s * v - t) * inv_band, 0.0), 1.0);
        k->braking[x] = over;
        keep *= 1.0 - over;
        const double tin = np_max(s * desired[x], 0.0);
        const double engaged = np_max(np_sign(over), in_wall); /* saturate the push where the wall acts */
        t = (tin - np_max(tin - k->tau_cap[x], 0.0) * engaged) * keep - tin;
        t -= pen * k->wall_kp;
        t -= k->tau_cap[x] * over;
        desired[x] += t * s;
        desired[x] += v * -k->wall_kd * in_wall; /* wall damper, only inside the wall */
        /* over-speed damper on the part of |v| beyond the limit */
        t = np_max(fabs(v) - k->vel_limit[x], 0.0);
        k->active[x] = np_max(np_max(in_wall, np_sign(t)), np_sign(over));
        desired[x] += copysign(t, v) * -k->vel_damping;
    }
}

static void limiter_clip_current(Kernel *k, double *current) {
    for (int x = 0; x < 2 * k->n; x++) {
        double lim = k->current_limit[x];
        current[x] = np_min(np_max(current[x], -lim), lim);
    }
}

/* -- the tick (pair.PairController.step) ------------------------------------------------------------------- */
static void blend(Kernel *k, double dt) {
    if (k->blend_pending) {
        for (int x = 0; x < 2 * k->n; x++) k->blend_off[x] = k->blend_from[x] - k->out[x];
        k->blend_pending = 0;
        k->blend_t = 0.0;
    }
    if (k->blend_t < k->blend_s) {
        double f = 1.0 - k->blend_t / k->blend_s;
        for (int x = 0; x < 2 * k->n; x++) k->out[x] += k->blend_off[x] * f;
        k->blend_t += fmin(fmax(dt, 1e-6), k->dt_max);
    }
}

static int tick(Kernel *k, double dt) {
    const int n2 = 2 * k->n;
    if (!k->started) {
        memcpy(k->pos, k->in_pos, sizeof(double) * n2);
        memset(k->vel, 0, sizeof(double) * n2);
        if (model_update(k, k->py_in_pos, 0.0, 0) < 0) return -1;
        observers_reset(k);
        k->started = 1;
        if (PyObject_SetAttrString(k->obs, "started", Py_True) < 0) return -1;
        memcpy(k->hold_pos, k->in_pos, sizeof(double) * n2);
    }
    observers_velocity(k, dt);
    if (model_update(k, k->py_pos, dt, 1) < 0) return -1;
    observers_torque(k, dt);
    const int idle = k->mode == M_IDLE;
    if (idle) {
        for (int x = 0; x < n2; x++) k->out[x] *= 0.0;
    } else {
        law(k);
        for (int x = 0; x < n2; x++) k->out[x] = k->tau_ref[x] + k->comp[x];
    }
    blend(k, dt);
    if (!idle) limiter_enforce(k, k->out); /* law + compensation + blend, in N*m: see pair.py */
    for (int x = 0; x < n2; x++) k->out[x] /= k->k_t[x];
    limiter_clip_current(k, k->out);
    k->ticks++;
    return 0;
}

/* inputs are read straight from an ndarray when the layout of common/_ndarray_fields.h holds (setup()
 * checks it); otherwise the buffer protocol serves, which costs numpy a small transient allocation per export */
static PyTypeObject *g_ndarray;
static PyObject *g_f8;
static int g_arrays_ok;

static PyObject *setup(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *nd, *f8, *probe;
    unsigned long long addr;
    if (!PyArg_ParseTuple(args, "O!OOK", &PyType_Type, &nd, &f8, &probe, &addr)) return NULL;
    Py_XDECREF(g_ndarray), Py_XDECREF(g_f8);
    Py_INCREF(nd), Py_INCREF(f8);
    g_ndarray = (PyTypeObject *)nd, g_f8 = f8;
    const ArrayFields *a = (const ArrayFields *)probe;
    g_arrays_ok = Py_TYPE(probe) == g_ndarray && (unsigned long long)(uintptr_t)a->data == addr && a->nd == 1 &&
                  a->dimensions[0] == 3 && a->strides[0] == 8 && a->descr == g_f8 &&
                  (a->flags & (NPY_C_CONTIGUOUS | NPY_ALIGNED)) == (NPY_C_CONTIGUOUS | NPY_ALIGNED);
    return PyBool_FromLong(g_arrays_ok);
}

/* Copy one [n] float64 input into dst: straight from the array when it is one, else from its buffer, else
 * through coerce() (lists, other dtypes, broadcasting; it raises for a wrong shape). */
static int read_input(Kernel *k, PyObject *obj, double *dst, const char *what) {
    if (g_arrays_ok && Py_TYPE(obj) == g_ndarray) {
        const ArrayFields *a = (const ArrayFields *)obj;
        if (a->nd == 1 && a->dimensions[0] == k->n && a->descr == g_f8 &&
            (a->flags & (NPY_C_CONTIGUOUS | NPY_ALIGNED)) == (NPY_C_CONTIGUOUS | NPY_ALIGNED)) {
            memcpy(dst, a->data, sizeof(double) * k->n);
            return 0;
        }
    }
    Py_buffer b;
    if (PyObject_CheckBuffer(obj) && PyObject_GetBuffer(obj, &b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) == 0) {
        int ok = b.itemsize == 8 && b.format && b.format[0] == 'd' && b.format[1] == 0 && b.ndim == 1 &&
                 b.len == (Py_ssize_t)(8 * k->n);
        if (ok) memcpy(dst, b.buf, b.len);
        PyBuffer_Release(&b);
        if (ok) return 0;
    } else {
        PyErr_Clear();
    }
    PyObject *arr = PyObject_CallFunction(k->coerce, "Os", obj, what);
    if (!arr) return -1;
    int rc = PyObject_GetBuffer(arr, &b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT);
    if (rc == 0) {
        if (b.len == (Py_ssize_t)(8 * k->n) && b.format && b.format[0] == 'd') memcpy(dst, b.buf, b.len);
        else rc = -1, PyErr_Format(PyExc_ValueError, "%s: coerce() returned a wrong array", what);
        PyBuffer_Release(&b);
    }
    Py_DECREF(arr);
    return rc;
}

static PyObject *Kernel_step(Kernel *k, PyObject *const *args, Py_ssize_t nargs, PyObject *kwnames) {
    Py_ssize_t nkw = kwnames ? PyTuple_GET_SIZE(kwnames) : 0;
    PyObject *dt_obj = nargs == 5 ? args[4] : NULL;
    if (nargs < 4 || nargs > 5 || nkw > 1 || (nkw == 1 && nargs == 5)) {
        PyErr_SetString(PyExc_TypeError, "step(leader_pos, leader_cur, follower_pos, follower_cur, dt=None)");
        return NULL;
    }
    if (nkw == 1) {
        if (!PyUnicode_Check(PyTuple_GET_ITEM(kwnames, 0)) ||
            PyUnicode_CompareWithASCIIString(PyTuple_GET_ITEM(kwnames, 0), "dt") != 0) {
            PyErr_SetString(PyExc_TypeError, "step() got an unexpected keyword argument");
            return NULL;
        }
        dt_obj = args[4];
    }
    double dt = k->dt;
    if (dt_obj && dt_obj != Py_None) {
        dt = PyFloat_AsDouble(dt_obj);
        if (dt == -1.0 && PyErr_Occurred()) return NULL;
    }
    const int n = k->n;
    if (read_input(k, args[0], k->in_pos, "leader_pos") < 0 || read_input(k, args[1], k->in_cur, "leader_cur") < 0 ||
        read_input(k, args[2], k->in_pos + n, "follower_pos") < 0 ||
        read_input(k, args[3], k->in_cur + n, "follower_cur") < 0)
        return NULL;
    if (tick(k, dt) < 0) return NULL;
    Py_INCREF(k->result);
    return k->result;
}

static PyObject *Kernel_sync(Kernel *k, PyObject *args) {
    /* sync(mode, position_only, blend_pending): set_mode's result, pushed from Python */
    if (!PyArg_ParseTuple(args, "ipp", &k->mode, &k->position_only, &k->blend_pending)) return NULL;
    if (k->mode < 0 || k->mode >= N_MODES) {
        PyErr_SetString(PyExc_ValueError, "mode index out of range");
        return NULL;
    }
    Py_RETURN_NONE;
}

static PyObject *Kernel_reset(Kernel *k, PyObject *unused) {
    (void)unused;
    k->started = 0;
    k->ticks = 0;
    Py_RETURN_NONE;
}

static int take_buffer(Kernel *k, PyObject *bufs, const char *name, Py_ssize_t expect, double **dst) {
    PyObject *obj = PyDict_GetItemString(bufs, name);
    if (!obj) {
        PyErr_Format(PyExc_KeyError, "buffer %s missing", name);
        return -1;
    }
    Py_buffer *b = &k->views[k->n_views];
    if (PyObject_GetBuffer(obj, b, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE | PyBUF_FORMAT) < 0) return -1;
    k->n_views++;
    if (b->itemsize != 8 || !b->format || strcmp(b->format, "d") != 0 || b->len != 8 * expect) {
        PyErr_Format(PyExc_ValueError, "buffer %s: need %zd contiguous float64, got %zd bytes format %s", name,
                     expect, b->len, b->format ? b->format : "?");
        return -1;
    }
    *dst = (double *)b->buf;
    return 0;
}

static int Kernel_init(Kernel *k, PyObject *args, PyObject *kwds) {
    static char *kw[] = {"n", "buffers", "params", "obs", "model_update", "result", "coerce", NULL};
    PyObject *bufs, *params, *obs, *mupd, *result, *coerce;
    int n;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "iO!O!OOO!O", kw, &n, &PyDict_Type, &bufs, &PyDict_Type, &params,
                                     &obs, &mupd, &PyTuple_Type, &result, &coerce))
        return -1;
    if (k->n_views) {
        PyErr_SetString(PyExc_RuntimeError, "Kernel is initialized once");
        return -1;
    }
    if (n < 1 || n > 64) {
        PyErr_SetString(PyExc_ValueError, "n must be in 1..64");
        return -1;
    }
    k->n = n;
#define TAKE(name, rows)                                                                                         \
    if (take_buffer(k, bufs, #name, (rows) ? (Py_ssize_t)(rows) * n : (Py_ssize_t)n * n, &k->name) < 0) return -1;
    BUFFERS(TAKE)
#undef TAKE
    PyObject *planes = PyDict_GetItemString(params, "n_planes");
    if (!planes) {
        PyErr_SetString(PyExc_KeyError, "param n_planes missing");
        return -1;
    }
    k->n_planes = (int)PyLong_AsLong(planes);
    if (PyErr_Occurred()) return -1;
    if (k->n_planes < 0 || k->n_planes > MAX_PLANES) {
        PyErr_Format(PyExc_ValueError, "n_planes must be in 0..%d", MAX_PLANES);
        return -1;
    }
#define TAKE(name, rows)                                                                                         \
    if (take_buffer(k, bufs, #name, (Py_ssize_t)k->n_planes * ((rows) ? (rows) : n), &k->name) < 0) return -1;
    PLANE_BUFFERS(TAKE)
#undef TAKE
    k->has_coupling = 0;
    for (int x = 0; x < n * n; x++) k->has_coupling |= k->coupling[x] != 0.0;
    k->momentum = NULL;
    if (PyDict_GetItemString(bufs, "momentum") && take_buffer(k, bufs, "momentum", 2 * n, &k->momentum) < 0)
        return -1;
#define PARAM(field)                                                                                             \
    do {                                                                                                         \
        PyObject *v = PyDict_GetItemString(params, #field);                                                      \
        if (!v) {                                                                                                \
            PyErr_SetString(PyExc_KeyError, "param " #field " missing");                                        \
            return -1;                                                                                           \
        }                                                                                                        \
        k->field = PyFloat_AsDouble(v);                                                                          \
        if (PyErr_Occurred()) return -1;                                                                         \
    } while (0)
    PARAM(dt);
    PARAM(dt_max);
    PARAM(blend_s);
    PARAM(estop_damping);
    PARAM(wall_kp);
    PARAM(wall_kd);
    PARAM(wall_margin);
    PARAM(inv_band);
    PARAM(vel_damping);
#undef PARAM
    PyObject *any = PyDict_GetItemString(params, "auto_any");
    k->auto_any = any ? PyObject_IsTrue(any) : 0;
    if (k->auto_any < 0) return -1;
    PyObject *pos = PyDict_GetItemString(bufs, "pos"), *vel = PyDict_GetItemString(bufs, "vel"),
             *jn = PyDict_GetItemString(bufs, "j_n"), *inp = PyDict_GetItemString(bufs, "in_pos");
    Py_INCREF(obs), Py_INCREF(mupd), Py_INCREF(result), Py_INCREF(coerce);
    Py_INCREF(pos), Py_INCREF(vel), Py_INCREF(jn), Py_INCREF(inp);
    k->obs = obs, k->model_update = mupd, k->result = result, k->coerce = coerce;
    k->py_pos = pos, k->py_vel = vel, k->py_j_n = jn, k->py_in_pos = inp;
    k->mode = M_IDLE;
    return 0;
}

static void Kernel_dealloc(Kernel *k) {
    for (int i = 0; i < k->n_views; i++) PyBuffer_Release(&k->views[i]);
    Py_XDECREF(k->obs), Py_XDECREF(k->model_update), Py_XDECREF(k->result), Py_XDECREF(k->coerce);
    Py_XDECREF(k->py_pos), Py_XDECREF(k->py_vel), Py_XDECREF(k->py_j_n), Py_XDECREF(k->py_in_pos);
    Py_TYPE(k)->tp_free((PyObject *)k);
}

static PyMethodDef Kernel_methods[] = {
    {"step", (PyCFunction)(void (*)(void))Kernel_step, METH_FASTCALL | METH_KEYWORDS,
     "step(leader_pos, leader_cur, follower_pos, follower_cur, dt=None) -> (i_leader, i_follower)"},
    {"sync", (PyCFunction)Kernel_sync, METH_VARARGS, "sync(mode_index, position_only, blend_pending)"},
    {"reset", (PyCFunction)Kernel_reset, METH_NOARGS, "forget the filters: the next step starts them from rest"},
    {NULL, NULL, 0, NULL}};

static PyMemberDef Kernel_members[] = {
    {"ticks", T_LONGLONG, offsetof(Kernel, ticks), 0, "ticks since construction or reset"},
    {"started", T_INT, offsetof(Kernel, started), READONLY, "whether the observers have started"},
    {"mode_index", T_INT, offsetof(Kernel, mode), READONLY, "index into pair.MODES"},
    {"blend_t", T_DOUBLE, offsetof(Kernel, blend_t), READONLY, "seconds into the present mode blend"},
    {NULL, 0, 0, 0, NULL}};

static PyTypeObject KernelType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "services.arm_driver.control._pairfast.Kernel",
    .tp_basicsize = sizeof(Kernel),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "One pair's controller tick over buffers owned by a PairController (see fast.py).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Kernel_init,
    .tp_dealloc = (destructor)Kernel_dealloc,
    .tp_methods = Kernel_methods,
    .tp_members = Kernel_members,
};

static PyMethodDef module_methods[] = {
    {"setup", setup, METH_VARARGS,
     "setup(ndarray, float64 dtype, probe array of 3 float64, its data address) -> direct array reads on"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_pairfast",
                                    "The PairController tick in C (see services/arm_driver/control/fast.py).", -1,
                                    module_methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__pairfast(void) {
    if (PyType_Ready(&KernelType) < 0) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (!m) return NULL;
    Py_INCREF(&KernelType);
    if (PyModule_AddObject(m, "Kernel", (PyObject *)&KernelType) < 0) {
        Py_DECREF(&KernelType);
        Py_DECREF(m);
        return NULL;
    }
    if (PyModule_AddIntConstant(m, "N_MODES", N_MODES) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
