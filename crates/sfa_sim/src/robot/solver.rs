//! State, environment and the equilibrium solve of one substep.

use super::cholesky::cholesky_solve;
use super::model::Model;
use super::{Arr, Mat, N};
use nalgebra::{Matrix3, Vector3};

/// Where the environment holds the tip.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Env {
    Free,
    /// A constant force (N) the plate bears, opposing extension for positive z.
    Load(Vector3<f64>),
    /// The stiff fixture pulls the plate towards this anchor (mm).
    Fixture(Vector3<f64>),
}

/// The environment's force on the plate, linear in the plate position: `f_env = -k p + b`.
#[derive(Debug, Clone, Copy)]
pub(super) struct EnvLin {
    pub(super) k: f64,
    pub(super) b: Vector3<f64>,
}

impl EnvLin {
    pub(super) const FREE: EnvLin = EnvLin {
        k: 0.0,
        b: Vector3::new(0.0, 0.0, 0.0),
    };

    pub(super) fn of(env: Env, k_fix: f64) -> Self {
        match env {
            Env::Free => Self::FREE,
            Env::Load(f) => Self { k: 0.0, b: -f },
            Env::Fixture(anchor) => Self {
                k: k_fix,
                b: anchor * k_fix,
            },
        }
    }

    /// The force the tip exerts on the environment (the F/T sensor): `-f_env(p)`.
    pub(super) fn contact_force(&self, p: &Vector3<f64>) -> Vector3<f64> {
        p * self.k - self.b
    }
}

/// The physical state. Invariant after every substep: `pressure`, `tip`, `x` and `v_act`
/// satisfy the fluid balance and the plate equilibrium for the states they were solved with.
#[derive(Debug, Clone)]
pub(super) struct State {
    /// Continuous pump displacement (ml), in [0, volume_max].
    pub(super) pump_pos: Arr,
    /// Delivered volume: `pump_pos` in whole pump steps (ml).
    pub(super) v_pump: Arr,
    /// Actual pump flow (ml/s).
    pub(super) flow: Arr,
    /// Liquid in each chamber (ml).
    pub(super) v_act: Arr,
    /// Chamber pressure (kPa).
    pub(super) pressure: Arr,
    /// Extension of each actuator (mm).
    pub(super) x: Arr,
    /// Rest length of each Maxwell (stress relaxation) element (mm).
    pub(super) x_r: Arr,
    /// Force of each hysteresis element (N), |f_h| <= f_h_max.
    pub(super) f_h: Arr,
    /// Tangent stiffness of each hysteresis element for the next solve: k_h while elastic,
    /// 0 after it yielded.
    pub(super) kh_tan: Arr,
    /// Air in each line at atmospheric pressure (ml).
    pub(super) air: Arr,
    /// Plate position (mm).
    pub(super) tip: Vector3<f64>,
    /// Each actuator's axis as the last solve used it (they tilt with the chamber volume).
    pub(super) u: [Vector3<f64>; N],
    /// Transducer zero offset of each line (kPa): the slow drift the sensor adds.
    pub(super) drift: Arr,
    /// The load cable's pulley friction on the plate: its force (N) along `cable_dir` (the
    /// load's unit direction), |force| <= pulley_friction |load|, and its tangent stiffness for
    /// the next solve (the stick stiffness while it sticks, 0 while it slides). Zero without a
    /// load.
    pub(super) cable_friction_n: f64,
    pub(super) cable_friction_tan: f64,
    pub(super) cable_dir: Vector3<f64>,
    /// Liquid that has passed the line into each chamber's side (ml): the pump's volume less
    /// what the swollen line holds, `V_pump - line_c P_line`.
    pub(super) v_in: Arr,
    /// Flow out of each line into the chamber (ml/s); the damping drop is taken at it.
    pub(super) q_line: Arr,
}

impl State {
    pub(super) fn deflated(model: &Model, air: &Arr) -> Self {
        Self {
            pump_pos: [0.0; N],
            v_pump: [0.0; N],
            flow: [0.0; N],
            v_act: [0.0; N],
            pressure: [0.0; N],
            x: [0.0; N],
            x_r: [0.0; N],
            f_h: [0.0; N],
            kh_tan: [0.0; N],
            air: *air,
            tip: Vector3::zeros(),
            u: model.u,
            drift: [0.0; N],
            cable_friction_n: 0.0,
            cable_friction_tan: 0.0,
            cable_dir: Vector3::zeros(),
            v_in: [0.0; N],
            q_line: [0.0; N],
        }
    }
}

/// Result of one linear solve.
pub(super) struct Solution {
    pub(super) pressure: Arr,
    pub(super) tip: Vector3<f64>,
    /// The effective areas the solve used (N/kPa = ml/mm).
    pub(super) area: Arr,
    /// Liquid past each line (ml) and the substep it was solved over (s; 0: at rest).
    pub(super) v_in: Arr,
    pub(super) h: f64,
}

/// One implicit solve of the fluid balance and the plate equilibrium for the pump volumes in
/// `st`, linearising air about `st.pressure` and the strain-stiffening body about `st.x`, and
/// taking `A(V)` at `st.v_act` and the axes `st.u`. `relaxed` drops
/// the Maxwell elements (they carry no force when fully relaxed). `m` is scratch.
///
/// Plate: `S p = U A P + U b + b_env`, `S = U K U^T + K_s + k_env I`, so `p = p_b + W A P`
/// with `W = S^-1 U`. Fluid: `A U^T p + (C + C_air) P = r0`. Together: the SPD system
/// `(C + C_air + A U^T W A) P = r0 - A U^T p_b`.
///
/// Line (over a substep `h` > 0): the liquid past it is `V_in = V_pump - c_L P_line` with
/// `P_line = P + P_d(q)` and `q = (V_in - V_in_prev) / h`; P_d linearised about the previous
/// substep's q gives `V_in = alpha (V_pump + gamma) - alpha c_L P`, `alpha = 1 / (1 + c_L P_d' / h)`,
/// which adds `alpha c_L` to the diagonal: still SPD. At rest (`h` = 0) the line holds `c_L P`.
pub(super) fn solve(
    model: &Model,
    st: &State,
    relaxed: bool,
    env: EnvLin,
    m: &mut Mat,
    h: f64,
) -> Solution {
    let n = model.n;
    let mut area = [0.0; N];
    let u = st.u;
    let mut s = model.k_s + Matrix3::identity() * env.k;
    let mut load = env.b;
    // Pulley friction while it sticks: f + k_stick (d . p_prev - d . p) along d, implicit in p.
    let d = st.cable_dir;
    s += d * d.transpose() * st.cable_friction_tan;
    load += d * (st.cable_friction_n + st.cable_friction_tan * d.dot(&st.tip));
    for i in 0..n {
        let a = &model.act[i];
        area[i] = a.transmission(st.v_act[i]);
        let (k_r, f_r) = if relaxed {
            (0.0, 0.0)
        } else {
            (a.k_r, a.k_r * st.x_r[i])
        };
        // Elastic body about x_prev: F_e(x_prev) + k_tan (x - x_prev), implicit in x.
        let (f_e, k_e) = a.elastic(st.x[i]);
        // Hysteresis element while elastic: f_h + kh_tan (x - x_prev), implicit in x.
        let k_axial = k_e + k_r + st.kh_tan[i];
        let f_known = f_r - st.f_h[i] + st.kh_tan[i] * st.x[i] + (k_e * st.x[i] - f_e);
        s += u[i] * u[i].transpose() * k_axial;
        load += u[i] * f_known;
    }
    // S is positive definite: validate() checked it without the fluid and the fixture, which
    // only add to it. The fallback keeps the plate still rather than panic on the loop thread.
    let s_inv = s.try_inverse().unwrap_or_else(Matrix3::zeros);
    let p_b = s_inv * load;
    let mut w = [Vector3::zeros(); N];
    for j in 0..n {
        w[j] = s_inv * u[j];
    }
    let mut r = [0.0; N];
    let mut alpha = [1.0; N];
    let mut v_in_known = st.v_pump;
    for i in 0..n {
        let a = &model.act[i];
        if a.line_c > 0.0 && h > 0.0 {
            let q0 = st.q_line[i];
            let (p_d, slope) = a.damping_and_slope(q0);
            alpha[i] = 1.0 / (1.0 + a.line_c * slope / h);
            let gamma = -a.line_c * p_d + a.line_c * slope * (q0 + st.v_in[i] / h);
            v_in_known[i] = alpha[i] * (st.v_pump[i] + gamma);
        }
        let (v_air, dv_air, p_lin) = model.air(st.air[i], st.pressure[i]);
        // V_act = V_in - air0 + V_air(P_lin) + dV_air/dP (P - P_lin), V_in = known - alpha c_L P
        r[i] = v_in_known[i] - st.air[i] + v_air - dv_air * p_lin - area[i] * u[i].dot(&p_b);
        for j in 0..n {
            m[i][j] = model.c[i][j] + area[i] * u[i].dot(&w[j]) * area[j];
        }
        m[i][i] += alpha[i] * a.line_c - dv_air;
    }
    if !cholesky_solve(n, m, &mut r) {
        // Unreachable for validated parameters (the matrix is C plus PSD terms).
        r = st.pressure;
    }
    let mut tip = p_b;
    let mut v_in = [0.0; N];
    for j in 0..n {
        tip += w[j] * (area[j] * r[j]);
        v_in[j] = v_in_known[j] - alpha[j] * model.act[j].line_c * r[j];
    }
    Solution {
        pressure: r,
        tip,
        area,
        v_in,
        h,
    }
}

/// Point each tilting actuator's axis as its chamber's volume says (`st.u`; fixed axes stay the
/// model's). Called once per `write` (the axes move by hundredths of a degree in 4 ms, so the
/// substeps share them) and once per iteration of `equilibrium`.
pub(super) fn update_axes(model: &Model, st: &mut State) {
    for i in 0..model.n {
        let a = &model.act[i];
        if a.tilt_deg_per_ml != 0.0 {
            st.u[i] = a.axis_at(st.v_act[i]);
        }
    }
}

/// Store a solution: pressure, plate, extensions and chamber volumes (`V_act = A x + C P`).
pub(super) fn store(model: &Model, st: &mut State, sol: &Solution) {
    st.tip = sol.tip;
    for i in 0..model.n {
        st.q_line[i] = if sol.h > 0.0 {
            (sol.v_in[i] - st.v_in[i]) / sol.h
        } else {
            0.0
        };
    }
    st.v_in = sol.v_in;
    for i in 0..model.n {
        st.x[i] = st.u[i].dot(&sol.tip);
        let mut v = sol.area[i] * st.x[i];
        for j in 0..model.n {
            v += model.c[i][j] * sol.pressure[j];
        }
        st.v_act[i] = v;
    }
    st.pressure = sol.pressure;
}

/// Static equilibrium at pump volumes `v_pump` with the Maxwell elements fully relaxed and no
/// hysteresis force: iterate the linear solve until air and `A(V)` are self-consistent.
pub(super) fn equilibrium(model: &Model, v_pump: &Arr, air: &Arr, env: EnvLin) -> State {
    let mut st = State::deflated(model, air);
    st.v_pump = *v_pump;
    st.pump_pos = *v_pump;
    st.v_act = *v_pump;
    let mut m = [[0.0; N]; N];
    for _ in 0..200 {
        update_axes(model, &mut st);
        let sol = solve(model, &st, true, env, &mut m, 0.0);
        let old_p = st.pressure;
        let old_v = st.v_act;
        store(model, &mut st, &sol);
        let mut change: f64 = 0.0;
        for i in 0..model.n {
            change = change
                .max((st.pressure[i] - old_p[i]).abs() * 1e-3)
                .max((st.v_act[i] - old_v[i]).abs());
        }
        if change < 1e-14 {
            break;
        }
    }
    st.x_r = st.x;
    st
}
