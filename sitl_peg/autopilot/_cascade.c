/* Compiled form of ControlCascade's TrajectorySetpoint path (sitl_peg/autopilot/control.py): filters, position
   and velocity loops, thrust limits with anti-windup, reduced-attitude P, body-rate PID and the quad X mixer of one
   control period. Every floating-point operation is the Python reference's, in its order (see native_float.h), so
   the compiled and the Python cascade give the same bits; the Python methods _update_filters, _trajectory,
   _attitude, _rates and _mix are that reference.

   trajectory_step(params, p, v, q, w, vel_prev, rate_prev, acc_f, dw_f, vel_int, rate_int, sat_pos, sat_neg,
                   yaw_hold, pos_sp, vel_ff, acc_ff, yaw_sp, yaw_rate, dt_s, landed, alpha_v, alpha_w)
     params  : the cascade's cached parameter tuple (ControlCascade._native_params, order below)
     p, v, q, w : position NED m, velocity NED m/s, attitude (w, x, y, z; normalised here), body rates FRD rad/s
     vel_prev, rate_prev : the previous step's v and w, or None
     acc_f, dw_f, vel_int, rate_int : lists of three floats, updated in place
     sat_pos, sat_neg : lists of three bools (the mixer's saturation), updated in place
     yaw_hold : held heading rad, or None
     pos_sp, vel_ff, acc_ff : setpoint vectors (NaN = free), yaw_sp, yaw_rate : setpoint yaw, yaw rate (NaN = free)
   returns (motors [4], collective thrust, attitude setpoint (w, x, y, z), rate setpoint [3], yaw_hold) */
#include "../physics/native_float.h"

enum {
    P_GAIN_POS = 0, P_GAIN_VEL_P = 3, P_GAIN_VEL_D = 6, P_GAIN_VEL_I = 9, P_VXY_MAX = 12, P_VZ_UP, P_VZ_DN, P_HOVER,
    P_THR_MIN, P_COS_TILT, P_TAN_TILT, P_THR_MAX, P_XY_MARGIN, P_XY_VP, P_YAW_RATE_MAX, P_YAW_W, P_ROLL_P, P_PITCH_P,
    P_YAW_P_EFF, P_RATE_MAX, P_RATE_P = P_RATE_MAX + 3, P_RATE_I = P_RATE_P + 3, P_RATE_D = P_RATE_I + 3,
    P_RATE_INT_LIM = P_RATE_D + 3, P_I_FACTOR = P_RATE_INT_LIM + 3, P_G, P_MIX_ROLL, P_MIX_PITCH = P_MIX_ROLL + 4,
    P_MIX_YAW = P_MIX_PITCH + 4, N_PARAMS = P_MIX_YAW + 4
};

static void qmul(const double *a, const double *b, double *out) {
    double w0 = a[0], x0 = a[1], y0 = a[2], z0 = a[3], w1 = b[0], x1 = b[1], y1 = b[2], z1 = b[3];
    out[0] = w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1;
    out[1] = w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1;
    out[2] = w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1;
    out[3] = w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1;
}

static void qconj(const double *q, double *out) {
    out[0] = q[0];
    out[1] = -q[1];
    out[2] = -q[2];
    out[3] = -q[3];
}

static void body_z_ned(const double *q, double *out) {
    double w = q[0], x = q[1], y = q[2], z = q[3];
    out[0] = 2.0 * (x * z + w * y);
    out[1] = 2.0 * (y * z - w * x);
    out[2] = 1.0 - 2.0 * (x * x + y * y);
}

static void qrotate(const double *q, const double *v, double *out) {
    double w = q[0], x = q[1], y = q[2], z = q[3], vx = v[0], vy = v[1], vz = v[2];
    double tx = 2.0 * (y * vz - z * vy);
    double ty = 2.0 * (z * vx - x * vz);
    double tz = 2.0 * (x * vy - y * vx);
    out[0] = vx + w * tx + y * tz - z * ty;
    out[1] = vy + w * ty + z * tx - x * tz;
    out[2] = vz + w * tz + x * ty - y * tx;
}

static void quat_between(const double *u, const double *v, double *out) {
    double q[4];
    double cx = u[1] * v[2] - u[2] * v[1];
    double cy = u[2] * v[0] - u[0] * v[2];
    double cz = u[0] * v[1] - u[1] * v[0];
    double d = u[0] * v[0] + u[1] * v[1] + u[2] * v[2];
    q[0] = 1.0 + d;
    q[1] = cx;
    q[2] = cy;
    q[3] = cz;
    q_normalize(q, out);
}

static void matrix_columns_to_quat(const double *c0, const double *c1, const double *c2, double *out) {
    double r00 = c0[0], r10 = c0[1], r20 = c0[2], r01 = c1[0], r11 = c1[1], r21 = c1[2], r02 = c2[0], r12 = c2[1],
           r22 = c2[2];
    double tr = r00 + r11 + r22, s, q[4], n[4];
    if (tr > 0.0) {
        s = sqrt(tr + 1.0) * 2.0;
        q[0] = 0.25 * s, q[1] = (r21 - r12) / s, q[2] = (r02 - r20) / s, q[3] = (r10 - r01) / s;
    } else if (r00 > r11 && r00 > r22) {
        s = sqrt(1.0 + r00 - r11 - r22) * 2.0;
        q[0] = (r21 - r12) / s, q[1] = 0.25 * s, q[2] = (r01 + r10) / s, q[3] = (r02 + r20) / s;
    } else if (r11 > r22) {
        s = sqrt(1.0 + r11 - r00 - r22) * 2.0;
        q[0] = (r02 - r20) / s, q[1] = (r01 + r10) / s, q[2] = 0.25 * s, q[3] = (r12 + r21) / s;
    } else {
        s = sqrt(1.0 + r22 - r00 - r11) * 2.0;
        q[0] = (r10 - r01) / s, q[1] = (r02 + r20) / s, q[2] = (r12 + r21) / s, q[3] = 0.25 * s;
    }
    q_normalize(q, n);
    if (n[0] >= 0.0) {
        for (int i = 0; i < 4; i++) out[i] = n[i];
    } else {
        for (int i = 0; i < 4; i++) out[i] = -n[i];
    }
}

static void attitude_from_body_z(const double *body_z, double yaw, double *out) {
    double zx = body_z[0], zy = body_z[1], zz = body_z[2];
    double ycx = -sin(yaw), ycy = cos(yaw);
    double bx[3] = {ycy * zz, -ycx * zz, ycx * zy - ycy * zx};
    double n = sqrt(bx[0] * bx[0] + bx[1] * bx[1] + bx[2] * bx[2]);
    if (n < 1e-9) {
        bx[0] = ycy, bx[1] = -ycx, bx[2] = 0.0;
        n = 1.0;
    }
    double bxn[3] = {bx[0] / n, bx[1] / n, bx[2] / n};
    double by[3] = {zy * bxn[2] - zz * bxn[1], zz * bxn[0] - zx * bxn[2], zx * bxn[1] - zy * bxn[0]};
    matrix_columns_to_quat(bxn, by, body_z, out);
}

/* Limit |v0 + v1| to vmax keeping v0 first (as control._constrain_xy); -1 with a Python error set. */
static int constrain_xy(double v0x, double v0y, double v1x, double v1y, double vmax, double *out) {
    double sx = v0x + v1x, sy = v0y + v1y;
    if (sx * sx + sy * sy <= vmax * vmax) {
        out[0] = sx, out[1] = sy;
        return 0;
    }
    double n0 = py_hypot(v0x, v0y);
    if (n0 == -1.0 && PyErr_Occurred()) return -1;
    if (n0 >= vmax) {
        out[0] = v0x / n0 * vmax, out[1] = v0y / n0 * vmax;
        return 0;
    }
    double a = v1x * v1x + v1y * v1y;
    double b = 2.0 * (v0x * v1x + v0y * v1y);
    double c = n0 * n0 - vmax * vmax;
    double s = a > 0.0 ? (-b + sqrt(py_max(b * b - 4.0 * a * c, 0.0))) / (2.0 * a) : 0.0;
    out[0] = v0x + s * v1x, out[1] = v0y + s * v1y;
    return 0;
}

static double clamp(double lo, double hi, double x) { return py_max(lo, py_min(hi, x)); }

static int is_nan(double x) { return x != x; }

static int read_bools(PyObject *list, int *out, const char *name) {
    if (!PyList_Check(list) || PyList_GET_SIZE(list) != 3) {
        PyErr_Format(PyExc_TypeError, "%s must be a list of 3 bools", name);
        return -1;
    }
    for (int i = 0; i < 3; i++) {
        int t = PyObject_IsTrue(PyList_GET_ITEM(list, i));
        if (t < 0) return -1;
        out[i] = t;
    }
    return 0;
}

static void store_bools(PyObject *list, const int *x) {
    for (int i = 0; i < 3; i++) {
        PyObject *b = x[i] ? Py_True : Py_False;
        PyObject *old = PyList_GET_ITEM(list, i);
        Py_INCREF(b);
        PyList_SET_ITEM(list, i, b);
        Py_XDECREF(old);
    }
}

static PyObject *trajectory_step(PyObject *Py_UNUSED(module), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 23) {
        PyErr_Format(PyExc_TypeError, "trajectory_step() takes 23 arguments, got %zd", nargs);
        return NULL;
    }
    double P[N_PARAMS], p[3], v[3], qs[4], w[3], vp[3], wp[3], acc_f[3], dw_f[3], vel_int[3], rate_int[3];
    double pos_sp[3], vel_ff[3], acc_ff[3];
    int sat_pos[3], sat_neg[3];
    int has_vp = args[5] != Py_None, has_wp = args[6] != Py_None, has_hold = args[13] != Py_None;
    if (read_doubles(args[0], N_PARAMS, P, "params") || read_doubles(args[1], 3, p, "p") ||
        read_doubles(args[2], 3, v, "v") || read_doubles(args[3], 4, qs, "q") || read_doubles(args[4], 3, w, "w") ||
        (has_vp && read_doubles(args[5], 3, vp, "vel_prev")) ||
        (has_wp && read_doubles(args[6], 3, wp, "rate_prev")) || read_doubles(args[7], 3, acc_f, "acc_f") ||
        read_doubles(args[8], 3, dw_f, "dw_f") || read_doubles(args[9], 3, vel_int, "vel_int") ||
        read_doubles(args[10], 3, rate_int, "rate_int") || read_bools(args[11], sat_pos, "sat_pos") ||
        read_bools(args[12], sat_neg, "sat_neg") || read_doubles(args[14], 3, pos_sp, "pos_sp") ||
        read_doubles(args[15], 3, vel_ff, "vel_ff") || read_doubles(args[16], 3, acc_ff, "acc_ff"))
        return NULL;
    double yaw_hold = has_hold ? PyFloat_AsDouble(args[13]) : 0.0;
    double yaw_sp = PyFloat_AsDouble(args[17]), yaw_rate = PyFloat_AsDouble(args[18]);
    double dt = PyFloat_AsDouble(args[19]);
    int landed = PyObject_IsTrue(args[20]);
    double alpha_v = PyFloat_AsDouble(args[21]), alpha_w = PyFloat_AsDouble(args[22]);
    if (PyErr_Occurred() || landed < 0) return NULL;
    const double G = P[P_G];

    double q[4];
    q_normalize(qs, q);
    double yaw_now = yaw_of(q);

    /* filters (ControlCascade._update_filters) */
    if (has_vp)
        for (int i = 0; i < 3; i++) acc_f[i] += alpha_v * ((v[i] - vp[i]) / dt - acc_f[i]);
    if (has_wp)
        for (int i = 0; i < 3; i++) dw_f[i] += alpha_w * ((w[i] - wp[i]) / dt - dw_f[i]);

    /* ---- ControlCascade._trajectory ---- */
    if (!has_hold) yaw_hold = yaw_now;
    double yaw_rate_ff = 0.0;
    if (!is_nan(yaw_sp)) {
        yaw_hold = yaw_sp;
        if (!is_nan(yaw_rate)) yaw_rate_ff = yaw_rate;
    } else if (!is_nan(yaw_rate)) {
        double yrm = P[P_YAW_RATE_MAX];
        yaw_rate = py_max(-yrm, py_min(yrm, yaw_rate));
        yaw_hold = py_mod(yaw_hold + yaw_rate * dt + M_PI, 2.0 * M_PI) - M_PI;
        yaw_rate_ff = yaw_rate;
    }

    double vsp[3] = {NAN, NAN, NAN}, vpos[3] = {0.0, 0.0, 0.0};
    for (int i = 0; i < 3; i++) {
        int has_p = !is_nan(pos_sp[i]), has_v = !is_nan(vel_ff[i]);
        if (has_p) {
            vpos[i] = P[P_GAIN_POS + i] * (pos_sp[i] - p[i]);
            vsp[i] = vpos[i] + (has_v ? vel_ff[i] : 0.0);
        } else if (has_v) {
            vsp[i] = vel_ff[i];
        }
    }
    double vxy = P[P_VXY_MAX];
    if (!is_nan(vsp[0]) && !is_nan(vsp[1])) {
        double c[2];
        if (constrain_xy(vpos[0], vpos[1], vsp[0] - vpos[0], vsp[1] - vpos[1], vxy, c)) return NULL;
        vsp[0] = c[0], vsp[1] = c[1];
    } else if (!is_nan(vsp[0]) || !is_nan(vsp[1])) {
        for (int i = 0; i < 2; i++)
            if (!is_nan(vsp[i])) vsp[i] = clamp(-vxy, vxy, vsp[i]);
    }
    if (!is_nan(vsp[2])) vsp[2] = py_max(-P[P_VZ_UP], py_min(P[P_VZ_DN], vsp[2]));

    double acc[3] = {0.0, 0.0, 0.0}, verr[3] = {0.0, 0.0, 0.0};
    for (int i = 0; i < 3; i++) {
        double ff = is_nan(acc_ff[i]) ? 0.0 : acc_ff[i];
        if (!is_nan(vsp[i])) {
            verr[i] = vsp[i] - v[i];
            acc[i] = P[P_GAIN_VEL_P + i] * verr[i] + vel_int[i] - P[P_GAIN_VEL_D + i] * acc_f[i] + ff;
        } else {
            acc[i] = ff;
        }
    }

    double h_over_g = P[P_HOVER] / G;
    double up = (G - acc[2]) * h_over_g;
    double hx = acc[0] * h_over_g, hy = acc[1] * h_over_g;
    double thr_min = P[P_THR_MIN];
    double up_min = thr_min * P[P_COS_TILT];
    int sat_low = up < up_min;
    if (sat_low) up = up_min;
    double hmax = up * P[P_TAN_TILT];
    double hn = py_hypot(hx, hy);
    if (hn == -1.0 && PyErr_Occurred()) return NULL;
    if (hn > hmax) hx = hx / hn * hmax, hy = hy / hn * hmax, hn = hmax;
    double thr_max = P[P_THR_MAX];
    double up_cap = sqrt(py_max(thr_max * thr_max - pow(py_min(hn, P[P_XY_MARGIN]), 2.0), 0.0));
    int sat_high = up > up_cap;
    if (sat_high) up = up_cap;
    double h_cap = sqrt(py_max(thr_max * thr_max - up * up, 0.0));
    if (hn > h_cap) {
        if (hn > 0.0)
            hx = hx / hn * h_cap, hy = hy / hn * h_cap, hn = h_cap;
        else
            hx = 0.0, hy = 0.0, hn = 0.0;
    }
    double collective = sqrt(hn * hn + up * up);
    if (collective < thr_min) {
        double scale = collective > 1e-9 ? thr_min / collective : 0.0;
        double up_new = collective > 1e-9 ? up * scale : thr_min;
        hx = hx * scale, hy = hy * scale, up = up_new;
        collective = thr_min;
    }

    if ((sat_low && verr[2] >= 0.0) || (sat_high && verr[2] <= 0.0)) verr[2] = 0.0;
    if (!is_nan(vsp[0]) && !is_nan(vsp[1])) {
        double ax_prod = hx / h_over_g, ay_prod = hy / h_over_g;
        if (acc[0] * acc[0] + acc[1] * acc[1] > ax_prod * ax_prod + ay_prod * ay_prod) {
            double arw = 2.0 / P[P_XY_VP];
            verr[0] -= arw * (acc[0] - ax_prod);
            verr[1] -= arw * (acc[1] - ay_prod);
        }
    }
    if (!landed)
        for (int i = 0; i < 3; i++)
            if (!is_nan(vsp[i])) vel_int[i] += verr[i] * P[P_GAIN_VEL_I + i] * dt;
    vel_int[2] = py_max(-G, py_min(G, vel_int[2]));

    double n = collective;
    double body_z[3] = {-hx / n, -hy / n, up / n};
    double q_sp[4];
    attitude_from_body_z(body_z, yaw_hold, q_sp);

    /* ---- ControlCascade._attitude ---- */
    double e_z[3], e_zd[3], qd_red[4], tmp[4], conj[4], q_mix[4], qd_mixed[4], qe[4];
    body_z_ned(q, e_z);
    body_z_ned(q_sp, e_zd);
    double dot = e_z[0] * e_zd[0] + e_z[1] * e_zd[1] + e_z[2] * e_zd[2];
    if (dot < -1.0 + 1e-6) {
        for (int i = 0; i < 4; i++) qd_red[i] = q_sp[i];
    } else {
        quat_between(e_z, e_zd, tmp);
        qmul(tmp, q, qd_red);
    }
    qconj(qd_red, conj);
    qmul(conj, q_sp, q_mix);
    if (q_mix[0] < 0.0)
        for (int i = 0; i < 4; i++) q_mix[i] = -q_mix[i];
    double yw = P[P_YAW_W];
    double mw = py_max(-1.0, py_min(1.0, q_mix[0]));
    double mz = py_max(-1.0, py_min(1.0, q_mix[3]));
    double yaw_q[4] = {cos(yw * acos(mw)), 0.0, 0.0, sin(yw * asin(mz))};
    qmul(qd_red, yaw_q, qd_mixed);
    qconj(q, conj);
    qmul(conj, qd_mixed, qe);
    double sgn = qe[0] >= 0.0 ? 2.0 : -2.0;
    double ex = sgn * qe[1], ey = sgn * qe[2], ez = sgn * qe[3];
    double rx = P[P_ROLL_P] * ex, ry = P[P_PITCH_P] * ey, rz = P[P_YAW_P_EFF] * ez;
    if (yaw_rate_ff != 0.0) {
        static const double down[3] = {0.0, 0.0, 1.0};
        double zb[3];
        qconj(q, conj);
        qrotate(conj, down, zb);
        double nx = rx + zb[0] * yaw_rate_ff, ny = ry + zb[1] * yaw_rate_ff, nz = rz + zb[2] * yaw_rate_ff;
        rx = nx, ry = ny, rz = nz;
    }
    double rate_sp[3] = {clamp(-P[P_RATE_MAX], P[P_RATE_MAX], rx), clamp(-P[P_RATE_MAX + 1], P[P_RATE_MAX + 1], ry),
                         clamp(-P[P_RATE_MAX + 2], P[P_RATE_MAX + 2], rz)};

    /* ---- ControlCascade._rates ---- */
    double torque[3];
    for (int i = 0; i < 3; i++) {
        double err = rate_sp[i] - w[i];
        if (landed) {
            rate_int[i] = 0.0;
        } else {
            int blocked = (sat_pos[i] && err > 0.0) || (sat_neg[i] && err < 0.0);
            if (!blocked) {
                double i_factor = py_max(0.0, 1.0 - pow(err / P[P_I_FACTOR], 2.0));
                double a = rate_int[i] + i_factor * P[P_RATE_I + i] * err * dt;
                double lim = P[P_RATE_INT_LIM + i];
                rate_int[i] = py_max(-lim, py_min(lim, a));
            }
        }
        torque[i] = P[P_RATE_P + i] * err + rate_int[i] - P[P_RATE_D + i] * dw_f[i];
    }

    /* ---- ControlCascade._mix ---- */
    double roll = torque[0], pitch = torque[1], yaw = torque[2];
    double rp[4], base[4], motors[4];
    for (int i = 0; i < 4; i++) rp[i] = P[P_MIX_ROLL + i] * roll + P[P_MIX_PITCH + i] * pitch;
    double lo = rp[0], hi = rp[0];
    for (int i = 1; i < 4; i++) {
        if (rp[i] < lo) lo = rp[i];
        if (rp[i] > hi) hi = rp[i];
    }
    double spread = hi - lo;
    int new_pos[3] = {0, 0, 0}, new_neg[3] = {0, 0, 0};
    if (spread > 1.0) {
        double s = 1.0 / spread;
        for (int i = 0; i < 4; i++) rp[i] = rp[i] * s;
        lo = lo * s, hi = hi * s;
        if (roll > 0.0) new_pos[0] = 1;
        else if (roll < 0.0) new_neg[0] = 1;
        if (pitch > 0.0) new_pos[1] = 1;
        else if (pitch < 0.0) new_neg[1] = 1;
    }
    double t = py_min(py_max(collective, -lo), 1.0 - hi);
    for (int i = 0; i < 4; i++) base[i] = t + rp[i];
    double ys = 1.0;
    for (int i = 0; i < 4; i++) {
        double dy = P[P_MIX_YAW + i] * yaw;
        if (dy > 0.0 && base[i] + dy > 1.0) ys = py_min(ys, (1.0 - base[i]) / dy);
        else if (dy < 0.0 && base[i] + dy < 0.0) ys = py_min(ys, -base[i] / dy);
    }
    ys = py_max(0.0, ys);
    if (ys < 1.0) {
        if (yaw > 0.0) new_pos[2] = 1;
        else if (yaw < 0.0) new_neg[2] = 1;
    }
    for (int i = 0; i < 4; i++) {
        double f = base[i] + ys * P[P_MIX_YAW + i] * yaw;
        f = f < 0.0 ? 0.0 : py_min(f, 1.0);
        motors[i] = sqrt(f);
    }

    if (store_doubles(args[7], acc_f, 3, "acc_f") || store_doubles(args[8], dw_f, 3, "dw_f") ||
        store_doubles(args[9], vel_int, 3, "vel_int") || store_doubles(args[10], rate_int, 3, "rate_int"))
        return NULL;
    store_bools(args[11], new_pos);
    store_bools(args[12], new_neg);
    PyObject *out[5] = {list_of(motors, 4), PyFloat_FromDouble(collective), tuple_of(q_sp, 4), list_of(rate_sp, 3),
                        PyFloat_FromDouble(yaw_hold)};
    return tuple_taking(out, 5);
}

static PyMethodDef methods[] = {
    {"trajectory_step", (PyCFunction)(void (*)(void))trajectory_step, METH_FASTCALL,
     "One control period of the cascade on a TrajectorySetpoint (see the module's source for the arguments)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_cascade",
    "Compiled TrajectorySetpoint path of sitl_peg.autopilot.control, bit-identical to its Python reference.", -1,
    methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__cascade(void) {
    if (import_py_hypot()) return NULL;
    return PyModule_Create(&module);
}
