/* Compiled form of QuadrotorPhysics.step (sitl_peg/physics/quadrotor.py): the rotor lag, the RK4 step of the
   rigid body and the ground contact of one physics period, with the same floating-point operations in the same
   order as the Python reference (QuadrotorPhysics._step_python), so both give bit-identical trajectories.

   step(consts, u, rotor, eff, p, v, q, w, ext_force_ned_n, ext_torque_body_nm, wind_ned_mps, dt_s, lag, ground_z)
     consts : (k, w_max, m, d_u, d_v, d_w, I_xx, I_yy, I_zz, d_p, d_q, d_r, mu, roll_coef[4], pitch_coef[4],
               yaw_coef[4], g), SI units, as QuadrotorPhysics builds it
     u      : four motor commands in [0, 1] (already validated)
     rotor  : list of four rotor speeds rad/s, advanced in place
     eff    : four motor efficiencies
     p, v, q, w : position NED m, velocity NED m/s, attitude (w, x, y, z), body rates FRD rad/s
     lag    : (exp(-dt/tau), (1 - e)/r, (1 - e^2)/(2 r)) of the motor lag over dt
   returns (p, v, q, w, accel_ned_mps2, thrust_n, contact, landed) */
#include "native_float.h"

#define CONTACT_EPS_M 1e-9
#define N_CONSTS 26

typedef struct {
    double du, dv, dw, im, ixx, iyy, izz, dp, dq, dr;
} Body;

/* d/dt of (v, q, omega), as QuadrotorPhysics._derivative */
static void derivative(const Body *b, const double *s, double thrust, double tx, double ty, double tz, double gx,
                       double gy, double gz, const double *wind, double *out) {
    double vx = s[0], vy = s[1], vz = s[2], qw = s[3], qx = s[4], qy = s[5], qz = s[6], wx = s[7], wy = s[8],
           wz = s[9];
    double xx = qx * qx, yy = qy * qy, zz = qz * qz;
    double xy = qx * qy, xz = qx * qz, yz = qy * qz;
    double wx_ = qw * qx, wy_ = qw * qy, wz_ = qw * qz;
    double r00 = 1.0 - 2.0 * (yy + zz), r01 = 2.0 * (xy - wz_), r02 = 2.0 * (xz + wy_);
    double r10 = 2.0 * (xy + wz_), r11 = 1.0 - 2.0 * (xx + zz), r12 = 2.0 * (yz - wx_);
    double r20 = 2.0 * (xz - wy_), r21 = 2.0 * (yz + wx_), r22 = 1.0 - 2.0 * (xx + yy);
    double ax_ = vx - wind[0], ay_ = vy - wind[1], az_ = vz - wind[2];
    double ub = r00 * ax_ + r10 * ay_ + r20 * az_;
    double vb = r01 * ax_ + r11 * ay_ + r21 * az_;
    double wb = r02 * ax_ + r12 * ay_ + r22 * az_;
    double fbx = -b->du * ub;
    double fby = -b->dv * vb;
    double fbz = -thrust - b->dw * wb;
    out[0] = gx + b->im * (r00 * fbx + r01 * fby + r02 * fbz);
    out[1] = gy + b->im * (r10 * fbx + r11 * fby + r12 * fbz);
    out[2] = gz + b->im * (r20 * fbx + r21 * fby + r22 * fbz);
    out[3] = 0.5 * (-qx * wx - qy * wy - qz * wz);
    out[4] = 0.5 * (qw * wx + qy * wz - qz * wy);
    out[5] = 0.5 * (qw * wy - qx * wz + qz * wx);
    out[6] = 0.5 * (qw * wz + qx * wy - qy * wx);
    out[7] = (tx + (b->iyy - b->izz) * wy * wz - b->dp * wx) / b->ixx;
    out[8] = (ty + (b->izz - b->ixx) * wz * wx - b->dq * wy) / b->iyy;
    out[9] = (tz + (b->ixx - b->iyy) * wx * wy - b->dr * wz) / b->izz;
}

static PyObject *rigid_body_step(PyObject *Py_UNUSED(module), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 14) {
        PyErr_Format(PyExc_TypeError, "step() takes 14 arguments, got %zd", nargs);
        return NULL;
    }
    double c[N_CONSTS], u[4], rotor[4], eff[4], p[3], s0[10], ef[3], et[3], wind[3], lag[3];
    if (read_doubles(args[0], N_CONSTS, c, "consts") || read_doubles(args[1], 4, u, "u") ||
        read_doubles(args[2], 4, rotor, "rotor") || read_doubles(args[3], 4, eff, "eff") ||
        read_doubles(args[4], 3, p, "p") || read_doubles(args[5], 3, s0, "v") ||
        read_doubles(args[6], 4, s0 + 3, "q") || read_doubles(args[7], 3, s0 + 7, "w") ||
        read_doubles(args[8], 3, ef, "ext_force_ned_n") || read_doubles(args[9], 3, et, "ext_torque_body_nm") ||
        read_doubles(args[10], 3, wind, "wind_ned_mps") || read_doubles(args[12], 3, lag, "lag"))
        return NULL;
    double dt = PyFloat_AsDouble(args[11]);
    if (dt == -1.0 && PyErr_Occurred()) return NULL;
    double gz_ground = PyFloat_AsDouble(args[13]);
    if (gz_ground == -1.0 && PyErr_Occurred()) return NULL;

    const double k = c[0], wmax = c[1], m = c[2], mu = c[12], gravity = c[25];
    const double *rc = c + 13, *pc = c + 17, *yc = c + 21;
    Body b = {c[3], c[4], c[5], 1.0 / m, c[6], c[7], c[8], c[9], c[10], c[11]};

    /* rotors: exact first-order lag, exact step-mean of w^2 */
    double e = lag[0], a1 = lag[1], a2 = lag[2];
    double thrust_w2 = 0.0, tx = 0.0, ty = 0.0, tz = 0.0;
    for (int i = 0; i < 4; i++) {
        double ci = u[i] * wmax;
        double d = rotor[i] - ci;
        double w2 = (ci * ci + 2.0 * ci * d * a1 + d * d * a2) * eff[i];
        rotor[i] = ci + d * e;
        thrust_w2 += w2;
        tx += rc[i] * w2;
        ty += pc[i] * w2;
        tz += yc[i] * w2;
    }
    double thrust = k * thrust_w2;
    tx += et[0];
    ty += et[1];
    tz += et[2];
    double fex = ef[0] / m, fey = ef[1] / m, fez = ef[2] / m + gravity;

    /* rigid body: RK4 */
    double k1[10], k2[10], k3[10], k4[10], s1[10], s2[10], s3[10];
    double h2 = 0.5 * dt;
    derivative(&b, s0, thrust, tx, ty, tz, fex, fey, fez, wind, k1);
    for (int i = 0; i < 10; i++) s1[i] = s0[i] + h2 * k1[i];
    derivative(&b, s1, thrust, tx, ty, tz, fex, fey, fez, wind, k2);
    for (int i = 0; i < 10; i++) s2[i] = s0[i] + h2 * k2[i];
    derivative(&b, s2, thrust, tx, ty, tz, fex, fey, fez, wind, k3);
    for (int i = 0; i < 10; i++) s3[i] = s0[i] + dt * k3[i];
    derivative(&b, s3, thrust, tx, ty, tz, fex, fey, fez, wind, k4);
    double h6 = dt / 6.0;
    double px = p[0] + h6 * (s0[0] + 2.0 * s1[0] + 2.0 * s2[0] + s3[0]);
    double py = p[1] + h6 * (s0[1] + 2.0 * s1[1] + 2.0 * s2[1] + s3[1]);
    double pz = p[2] + h6 * (s0[2] + 2.0 * s1[2] + 2.0 * s2[2] + s3[2]);
    double qraw[4], q[4], v[3], w[3];
    for (int i = 0; i < 4; i++) qraw[i] = s0[3 + i] + h6 * (k1[3 + i] + 2.0 * k2[3 + i] + 2.0 * k3[3 + i] + k4[3 + i]);
    q_normalize(qraw, q);
    for (int i = 0; i < 3; i++) v[i] = s0[i] + h6 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    for (int i = 0; i < 3; i++) w[i] = s0[7 + i] + h6 * (k1[7 + i] + 2.0 * k2[7 + i] + 2.0 * k3[7 + i] + k4[7 + i]);

    /* ground contact */
    int contact = pz >= gz_ground - CONTACT_EPS_M;
    int landed = 0;
    if (contact) {
        pz = gz_ground;
        v[2] = py_min(v[2], 0.0);
        double qx = q[1], qy = q[2];
        double r22 = 1.0 - 2.0 * (qx * qx + qy * qy);
        double normal_n = m * fez - thrust * r22;
        if (normal_n > 0.0 && v[2] >= 0.0) {
            landed = 1;
            double vh = py_hypot(v[0], v[1]);
            if (vh == -1.0 && PyErr_Occurred()) return NULL;
            double dv = mu * normal_n / m * dt;
            if (vh <= dv) {
                v[0] = v[1] = 0.0;
            } else {
                double scale = (vh - dv) / vh;
                v[0] *= scale;
                v[1] *= scale;
            }
            double yaw = yaw_of(q);
            q[0] = cos(0.5 * yaw);
            q[1] = 0.0;
            q[2] = 0.0;
            q[3] = sin(0.5 * yaw);
            w[0] = w[1] = w[2] = 0.0;
        }
    }
    double accel[3] = {(v[0] - s0[0]) / dt, (v[1] - s0[1]) / dt, (v[2] - s0[2]) / dt};
    double pn[3] = {px, py, pz};
    if (store_doubles(args[2], rotor, 4, "rotor")) return NULL;

    PyObject *out[8] = {tuple_of(pn, 3), tuple_of(v, 3), tuple_of(q, 4), tuple_of(w, 3), tuple_of(accel, 3),
                        PyFloat_FromDouble(thrust), PyBool_FromLong(contact), PyBool_FromLong(landed)};
    return tuple_taking(out, 8);
}

static PyMethodDef methods[] = {
    {"step", (PyCFunction)(void (*)(void))rigid_body_step, METH_FASTCALL,
     "One physics period of a quadrotor (see the module's source for the arguments)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_rigid_body",
    "Compiled physics step of sitl_peg.physics.quadrotor, bit-identical to its Python reference.", -1, methods,
};

PyMODINIT_FUNC PyInit__rigid_body(void) {
    if (import_py_hypot()) return NULL;
    return PyModule_Create(&module);
}
