// swimgait.hydrodynamics: the Aqua swimmer's water, as a MuJoCo passive-force plugin.
//
// Everything the water does to the robot is computed here, inside the compiled physics step (no Python
// callback per step, so batched mujoco.rollout keeps working). The equations, their sources and what is
// simplified are in README.md beside this file; the parameter layout is sim/hydro_plugin.py's PARAMS
// (the numeric "swimgait_hydro" in the model), which must list the same names in the same order as the
// enum below.
//
// Per physics step (compute, mjPLUGIN_PASSIVE), added to qfrc_passive:
//   hull   - hydrostatics with a free surface (the hull volume in cells, each buoyant by its submerged
//            fraction), Fossen's added-mass Coriolis-centripetal terms (Munk moment), linear and quadratic
//            damping, all relative to the water (mean current plus a gust that Python updates per period);
//   plates - a quasi-steady blade-element normal force on every flipper plate, from the plate's velocity
//            relative to the water (body motion and flapping), and the plates' buoyancy;
//   thrust - per active flipper, the reactive thrust of the flapping fin: proportional to |hinge speed|^e
//            (whose cycle average is the average-thrust model T = gain (A f)^e), reduced with the advance
//            ratio, lagged (plugin state), along the flipper's lagged mean direction, at the hip.
//
// Plugin state, 2 per flipper in model order (0 for an inactive one): lagged thrust (N), lagged angle (rad).

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <mujoco/mjplugin.h>
#include <mujoco/mujoco.h>

#define NFLIP 6
#define NSEG 4
#define NX 8
#define NY 3
#define NZ 3

enum {
  P_VERSION = 0, P_COUNT, P_RHO, P_G,
  P_HX, P_HY, P_HZ, P_VOLUME,
  P_AM_U, P_AM_V, P_AM_W, P_AI_P, P_AI_Q, P_AI_R, P_CORIOLIS,
  P_DL_U, P_DL_V, P_DL_W, P_DL_P, P_DL_Q, P_DL_R,
  P_DQ_U, P_DQ_V, P_DQ_W, P_DQ_P, P_DQ_Q, P_DQ_R,
  P_CUR_X, P_CUR_Y, P_CUR_Z,
  P_GUST_X, P_GUST_Y, P_GUST_Z, P_GUSTRATE_X, P_GUSTRATE_Y, P_GUSTRATE_Z, P_GUST_T0,
  P_PLATE_CN, P_PLATE_BUOY,
  P_THRUST_GAIN, P_THRUST_EXP, P_THRUST_NORM, P_THRUST_J0, P_THRUST_JEXP, P_THRUST_LAG, P_TIP_RADIUS,
  P_SCALE0,
  N_PARAMS = P_SCALE0 + NFLIP
};

static const char* kFlippers[NFLIP] = {"front_left", "front_right", "middle_left",
                                       "middle_right", "back_left", "back_right"};

typedef struct {
  int numeric;            // id of the numeric holding the parameters
  int hull;               // hull body id
  int plate[NFLIP];       // plate geom ids (every flipper has one)
  int joint[NFLIP];       // hinge joint id, -1 when the flipper is inactive (welded plate)
  int flipbody[NFLIP];    // flipper body id (-1 when inactive)
  mjtNum target[NFLIP];   // unlagged thrust of the last compute, N
} Instance;

static const mjtNum* params(const mjModel* m, const Instance* s) {
  return m->numeric_data + m->numeric_adr[s->numeric];
}

// Smooth submerged fraction of something whose centre is at height z (surface z = 0), of extent h.
static mjtNum submerged(mjtNum z, mjtNum h) {
  mjtNum f = 0.5 - z / (h > 1e-9 ? h : 1e-9);
  return f < 0 ? 0 : (f > 1 ? 1 : f);
}

static void water_velocity(const mjtNum* p, mjtNum time, mjtNum out[3]) {
  mjtNum dt = time - p[P_GUST_T0];
  for (int i = 0; i < 3; i++) {
    out[i] = p[P_CUR_X + i] + p[P_GUST_X + i] + p[P_GUSTRATE_X + i] * dt;
  }
}

// Velocity (world frame) of the point p of a body moving with angular velocity w and whose point o moves
// with velocity vo.
static void point_velocity(mjtNum out[3], const mjtNum vo[3], const mjtNum w[3], const mjtNum p[3],
                           const mjtNum o[3]) {
  mjtNum r[3] = {p[0] - o[0], p[1] - o[1], p[2] - o[2]}, c[3];
  mju_cross(c, w, r);
  for (int i = 0; i < 3; i++) out[i] = vo[i] + c[i];
}

// Add force f (world) at point p to a force/torque pair accumulated about point o.
static void accumulate(mjtNum force[3], mjtNum torque[3], const mjtNum f[3], const mjtNum p[3],
                       const mjtNum o[3]) {
  mjtNum r[3] = {p[0] - o[0], p[1] - o[1], p[2] - o[2]}, t[3];
  mju_cross(t, r, f);
  for (int i = 0; i < 3; i++) {
    force[i] += f[i];
    torque[i] += t[i];
  }
}

// Generalized forces of a force f and torque t (world) about point o on a body hanging off the root
// free joint directly (the hull, x: its origin) or through one hinge (a flipper: hinge dof `dof`, axis
// `axis` in the world, through o). Same as mj_applyFT for this tree, without its Jacobians.
static void apply(const mjModel* m, mjData* d, int root_dof, const mjtNum* R, const mjtNum x[3],
                  const mjtNum f[3], const mjtNum t[3], const mjtNum o[3], int dof, const mjtNum axis[3]) {
  mjtNum* q = d->qfrc_passive;
  mjtNum tx[3], r[3] = {o[0] - x[0], o[1] - x[1], o[2] - x[2]}, c[3], local[3];
  mju_cross(c, r, f);
  for (int i = 0; i < 3; i++) {
    q[root_dof + i] += f[i];  // free joint: translation in world axes
    tx[i] = t[i] + c[i];
  }
  mju_mulMatTVec3(local, R, tx);  // free joint: rotation in body axes
  for (int i = 0; i < 3; i++) q[root_dof + 3 + i] += local[i];
  if (dof >= 0) q[dof] += mju_dot3(axis, t);  // the hinge passes through o
}

static mjtNum power(mjtNum x, mjtNum e) { return e == 1 ? x : pow(x, e); }

// Unlagged thrust of an active flipper: hinge speed `speed` (rad/s), inflow `inflow` (m/s, along the
// thrust direction, relative to the water), hip height z (m).
static mjtNum thrust_target(const mjtNum* p, int i, mjtNum speed, mjtNum inflow, mjtNum z) {
  if (speed < 1e-9) return 0;
  if (inflow < 0) inflow = 0;
  mjtNum ratio = inflow / (speed * p[P_TIP_RADIUS]);
  mjtNum factor = 1 - power(ratio / p[P_THRUST_J0], p[P_THRUST_JEXP]);
  if (factor <= 0) return 0;
  return p[P_SCALE0 + i] * p[P_THRUST_GAIN] * p[P_THRUST_NORM] * power(speed, p[P_THRUST_EXP]) * factor *
         submerged(z, 0.05);
}

// Buoyancy of the hull's volume in cells with a free surface at z = 0 (force and torque about x, world);
// returns the submerged fraction.
static mjtNum buoyancy(const mjtNum* p, const mjtNum* R, const mjtNum* x, mjtNum force[3],
                       mjtNum torque[3]) {
  mjtNum half[3] = {p[P_HX], p[P_HY], p[P_HZ]};
  mjtNum cell[3] = {2 * half[0] / NX, 2 * half[1] / NY, 2 * half[2] / NZ};
  mjtNum extent = fabs(R[6]) * cell[0] + fabs(R[7]) * cell[1] + fabs(R[8]) * cell[2];
  mjtNum top = x[2] + fabs(R[6]) * half[0] + fabs(R[7]) * half[1] + fabs(R[8]) * half[2];
  mjtNum lift = p[P_RHO] * p[P_G] * p[P_VOLUME];
  if (top < -0.5 * extent) {  // fully submerged: the whole volume, at its centre
    force[2] += lift;
    return 1;
  }
  mjtNum dv = lift / (NX * NY * NZ), wet = 0;
  for (int ix = 0; ix < NX; ix++) {
    for (int iy = 0; iy < NY; iy++) {
      for (int iz = 0; iz < NZ; iz++) {
        mjtNum loc[3] = {-half[0] + (ix + 0.5) * cell[0], -half[1] + (iy + 0.5) * cell[1],
                         -half[2] + (iz + 0.5) * cell[2]};
        mjtNum arm[3];
        mju_mulMatVec3(arm, R, loc);
        mjtNum frac = submerged(x[2] + arm[2], extent);
        wet += frac;
        mjtNum f = dv * frac;
        force[2] += f;
        torque[0] += arm[1] * f;  // arm x (0, 0, f)
        torque[1] -= arm[0] * f;
      }
    }
  }
  return wet / (NX * NY * NZ);
}

// Fossen's body terms relative to the water, in the body frame: v, w the body's velocity relative to the
// water; returns force and torque (body frame) about the hull origin.
static void body_terms(const mjtNum* p, const mjtNum v[3], const mjtNum w[3], mjtNum wet, mjtNum fl[3],
                       mjtNum tl[3]) {
  // -C_A(nu_r) nu_r = [a1 x w ; a1 x v + a2 x w], a1 = M_A11 v, a2 = M_A22 w
  mjtNum a1[3] = {p[P_AM_U] * v[0], p[P_AM_V] * v[1], p[P_AM_W] * v[2]};
  mjtNum a2[3] = {p[P_AI_P] * w[0], p[P_AI_Q] * w[1], p[P_AI_R] * w[2]};
  mjtNum t2[3];
  mju_cross(fl, a1, w);
  mju_cross(tl, a1, v);
  mju_cross(t2, a2, w);
  mjtNum c = p[P_CORIOLIS] * wet;
  for (int i = 0; i < 3; i++) {
    fl[i] = c * fl[i] - wet * (p[P_DL_U + i] + p[P_DQ_U + i] * fabs(v[i])) * v[i];
    tl[i] = c * (tl[i] + t2[i]) - wet * (p[P_DL_P + i] + p[P_DQ_P + i] * fabs(w[i])) * w[i];
  }
}

// Blade-element normal force on a plate (geom g) whose centre moves with velocity vc and which turns with
// angular velocity w (world): added to force/torque about point o.
static void plate_force(const mjModel* m, const mjData* d, const mjtNum* p, int g, const mjtNum vc[3],
                        const mjtNum w[3], const mjtNum water[3], const mjtNum o[3], mjtNum force[3],
                        mjtNum torque[3]) {
  const mjtNum* c = d->geom_xpos + 3 * g;
  const mjtNum* R = d->geom_xmat + 9 * g;
  mjtNum wet = submerged(c[2], 0.02);
  if (wet <= 0) return;
  mjtNum length = 2 * m->geom_size[3 * g], chord = 2 * m->geom_size[3 * g + 1];
  mjtNum normal[3] = {R[2], R[5], R[8]}, axis[3] = {R[0], R[3], R[6]};
  mjtNum coef = 0.5 * p[P_RHO] * p[P_PLATE_CN] * chord * length / NSEG * wet;
  mjtNum rel[3] = {vc[0] - water[0], vc[1] - water[1], vc[2] - water[2]};
  mjtNum vn0 = mju_dot3(rel, normal), spin[3];
  mju_cross(spin, w, axis);  // velocity per metre along the plate
  mjtNum dvn = mju_dot3(spin, normal), fn = 0, tn = 0;  // normal force and its moment about c (along axis)
  for (int k = 0; k < NSEG; k++) {
    mjtNum r = -0.5 * length + (k + 0.5) * length / NSEG;
    mjtNum vn = vn0 + r * dvn;
    mjtNum f = -coef * fabs(vn) * vn;
    fn += f;
    tn += r * f;
  }
  mjtNum f[3], t[3], arm[3];
  for (int j = 0; j < 3; j++) {
    f[j] = fn * normal[j];
  }
  mju_cross(t, axis, normal);  // moment of the distributed force: sum r_k f_k (axis x normal)
  for (int j = 0; j < 3; j++) {
    arm[j] = c[j] - o[j];
    t[j] *= tn;
  }
  mjtNum ct[3];
  mju_cross(ct, arm, f);
  for (int j = 0; j < 3; j++) {
    force[j] += f[j];
    torque[j] += t[j] + ct[j];
  }
  force[2] += p[P_PLATE_BUOY] * wet;
  torque[0] += arm[1] * p[P_PLATE_BUOY] * wet;
  torque[1] -= arm[0] * p[P_PLATE_BUOY] * wet;
}

static int hydro_nstate(const mjModel* m, int instance) { return 2 * NFLIP; }

static int hydro_init(const mjModel* m, mjData* d, int instance) {
  Instance* s = (Instance*)calloc(1, sizeof(Instance));
  if (!s) return -1;
  s->numeric = mj_name2id(m, mjOBJ_NUMERIC, "swimgait_hydro");
  s->hull = mj_name2id(m, mjOBJ_BODY, "aqua");
  if (s->numeric < 0 || s->hull < 0) {
    mju_warning("swimgait.hydrodynamics: the model needs a numeric 'swimgait_hydro' and a body 'aqua'");
    free(s);
    return -1;
  }
  if (m->numeric_size[s->numeric] != N_PARAMS ||
      (int)m->numeric_data[m->numeric_adr[s->numeric] + P_COUNT] != N_PARAMS) {
    mju_warning("swimgait.hydrodynamics: 'swimgait_hydro' has %d entries, the plugin expects %d",
                m->numeric_size[s->numeric], N_PARAMS);
    free(s);
    return -1;
  }
  char name[64];
  for (int i = 0; i < NFLIP; i++) {
    snprintf(name, sizeof(name), "%s_plate", kFlippers[i]);
    s->plate[i] = mj_name2id(m, mjOBJ_GEOM, name);
    s->joint[i] = mj_name2id(m, mjOBJ_JOINT, kFlippers[i]);
    s->flipbody[i] = s->joint[i] < 0 ? -1 : m->jnt_bodyid[s->joint[i]];
    if (s->plate[i] < 0) {
      mju_warning("swimgait.hydrodynamics: no geom '%s'", name);
      free(s);
      return -1;
    }
  }
  d->plugin_data[instance] = (uintptr_t)s;
  return 0;
}

static void hydro_destroy(mjData* d, int instance) {
  free((void*)d->plugin_data[instance]);
  d->plugin_data[instance] = 0;
}

static void hydro_copy(mjData* dest, const mjModel* m, const mjData* src, int instance) {
  memcpy((void*)dest->plugin_data[instance], (const void*)src->plugin_data[instance], sizeof(Instance));
}

static void hydro_reset(const mjModel* m, mjtNum* plugin_state, void* plugin_data, int instance) {
  memset(plugin_state, 0, sizeof(mjtNum) * 2 * NFLIP);
  Instance* s = (Instance*)plugin_data;
  if (s) memset(s->target, 0, sizeof(s->target));
}

static void hydro_compute(const mjModel* m, mjData* d, int instance, int capability_bit) {
  Instance* s = (Instance*)d->plugin_data[instance];
  const mjtNum* p = params(m, s);
  const mjtNum* state = d->plugin_state + m->plugin_stateadr[instance];
  mjtNum water[3];
  water_velocity(p, d->time, water);
  int b = s->hull;
  const mjtNum* R = d->xmat + 9 * b;
  const mjtNum* x = d->xpos + 3 * b;
  mjtNum force[3] = {0, 0, 0}, torque[3] = {0, 0, 0};
  mjtNum wet = buoyancy(p, R, x, force, torque);
  // hull velocity: world orientation, at its origin (rot:lin); body frame relative to the water
  mjtNum vel[6];
  mj_objectVelocity(m, d, mjOBJ_XBODY, b, vel, 0);
  const mjtNum* w = vel;
  const mjtNum* vo = vel + 3;
  mjtNum rel[3] = {vo[0] - water[0], vo[1] - water[1], vo[2] - water[2]}, v_b[3], w_b[3];
  mju_mulMatTVec3(v_b, R, rel);
  mju_mulMatTVec3(w_b, R, w);
  mjtNum fl[3], tl[3], fw[3], tw[3];
  body_terms(p, v_b, w_b, wet, fl, tl);
  mju_mulMatVec3(fw, R, fl);
  mju_mulMatVec3(tw, R, tl);
  for (int i = 0; i < 3; i++) {
    force[i] += fw[i];
    torque[i] += tw[i];
  }
  mjtNum hinge_axis[3] = {-R[1], -R[4], -R[7]};  // body -y in the world
  int root_dof = m->body_dofadr[b];
  for (int i = 0; i < NFLIP; i++) {
    int g = s->plate[i];
    if (s->joint[i] < 0) {  // welded plate: moves with the hull
      mjtNum vc[3];
      point_velocity(vc, vo, w, d->geom_xpos + 3 * g, x);
      plate_force(m, d, p, g, vc, w, water, x, force, torque);
      continue;
    }
    int fb = s->flipbody[i];
    const mjtNum* hip = d->xpos + 3 * fb;
    mjtNum rate = d->qvel[m->jnt_dofadr[s->joint[i]]];
    mjtNum vh[3], wf[3], vc[3];
    point_velocity(vh, vo, w, hip, x);
    for (int j = 0; j < 3; j++) wf[j] = w[j] + rate * hinge_axis[j];
    point_velocity(vc, vh, wf, d->geom_xpos + 3 * g, hip);
    mjtNum pf[3] = {0, 0, 0}, pt[3] = {0, 0, 0};
    plate_force(m, d, p, g, vc, wf, water, hip, pf, pt);
    apply(m, d, root_dof, R, x, pf, pt, hip, m->jnt_dofadr[s->joint[i]], hinge_axis);
    // thrust: lagged magnitude along the lagged mean direction, at the hip (on the hull); the target
    // for the lag from the hinge speed and the inflow along that direction
    mjtNum angle = state[2 * i + 1];
    mjtNum dir_b[3] = {cos(angle), 0, sin(angle)}, dir[3];
    mju_mulMatVec3(dir, R, dir_b);
    mjtNum inflow = (vh[0] - water[0]) * dir[0] + (vh[1] - water[1]) * dir[1] + (vh[2] - water[2]) * dir[2];
    s->target[i] = thrust_target(p, i, fabs(rate), inflow, hip[2]);
    mjtNum T = state[2 * i];
    mjtNum tf[3] = {T * dir[0], T * dir[1], T * dir[2]};
    accumulate(force, torque, tf, hip, x);
  }
  apply(m, d, root_dof, R, x, force, torque, x, -1, NULL);
}

// After the integration step: first-order lag (exact for a held input) of thrust and direction.
static void hydro_advance(const mjModel* m, mjData* d, int instance) {
  Instance* s = (Instance*)d->plugin_data[instance];
  const mjtNum* p = params(m, s);
  mjtNum* state = d->plugin_state + m->plugin_stateadr[instance];
  mjtNum keep = exp(-m->opt.timestep / p[P_THRUST_LAG]);
  for (int i = 0; i < NFLIP; i++) {
    if (s->joint[i] < 0) continue;
    mjtNum angle = d->qpos[m->jnt_qposadr[s->joint[i]]];
    state[2 * i] = s->target[i] + (state[2 * i] - s->target[i]) * keep;
    state[2 * i + 1] = angle + (state[2 * i + 1] - angle) * keep;
  }
}

mjPLUGIN_LIB_INIT(swimgait_hydrodynamics) {
  mjpPlugin plugin;
  mjp_defaultPlugin(&plugin);
  plugin.name = "swimgait.hydrodynamics";
  plugin.capabilityflags |= mjPLUGIN_PASSIVE;
  plugin.nattribute = 0;
  plugin.attributes = NULL;
  plugin.nstate = hydro_nstate;
  plugin.init = hydro_init;
  plugin.destroy = hydro_destroy;
  plugin.copy = hydro_copy;
  plugin.reset = hydro_reset;
  plugin.compute = hydro_compute;
  plugin.advance = hydro_advance;
  mjp_registerPlugin(&plugin);
}

// The servo's reference: the PLC target x (n steps of dt, column `stride` apart; its speed xdot) followed
// with at most max_speed (rad/s) and max_accel (rad/s^2), starting at position *y and speed *v (updated
// to the end). Where the target moves within both limits the reference is the target itself; after a
// step of the command it ramps over, braking so that it arrives without overshoot. x, xdot are
// overwritten with the reference's position and speed, accel (same layout) gets its acceleration.
void swimgait_servo_reference(double* x, double* xdot, double* accel, long n, long stride, double* y,
                              double* v, double max_speed, double max_accel, double dt) {
  double pos = *y, vel = *v, dv = max_accel * dt;
  for (long k = 0; k < n; k++) {
    long i = k * stride;
    double e = x[i] - pos, want;
    double brake = sqrt(2 * max_accel * fabs(e));
    double direct = fabs(e) / dt;
    want = xdot[i] + (e > 0 ? 1 : -1) * (brake < direct ? brake : direct);
    if (want > max_speed) want = max_speed;
    if (want < -max_speed) want = -max_speed;
    double change = want - vel;
    if (change > dv) change = dv;
    if (change < -dv) change = -dv;
    vel += change;
    pos += vel * dt;
    accel[i] = change / dt;
    x[i] = pos;
    xdot[i] = vel;
  }
  *y = pos;
  *v = vel;
}
