//! Forward kinematics of the Piper, ported from piper_sdk `C_PiperForwardKinematics`
//! (default DH table, `dh_is_offset = 1`). The simulator uses it for its
//! end-pose feedback; the SDK's own outputs are in the test vectors.

use std::f64::consts::PI;

const A: [f64; 6] = [0.0, 0.0, 285.03, -21.98, 0.0, 0.0];
const ALPHA: [f64; 6] = [0.0, -PI / 2.0, 0.0, PI / 2.0, -PI / 2.0, PI / 2.0];
const THETA: [f64; 6] = [
    0.0,
    -PI * 172.22 / 180.0,
    -102.78 / 180.0 * PI,
    0.0,
    0.0,
    0.0,
];
const D: [f64; 6] = [123.0, 0.0, 0.0, 250.75, 0.0, 91.0];

type Mat = [f64; 16];

fn link(alpha: f64, a: f64, theta: f64, d: f64) -> Mat {
    let (sa, ca) = alpha.sin_cos();
    let (st, ct) = theta.sin_cos();
    [
        ct,
        -st,
        0.0,
        a, //
        st * ca,
        ct * ca,
        -sa,
        -sa * d, //
        st * sa,
        ct * sa,
        ca,
        ca * d, //
        0.0,
        0.0,
        0.0,
        1.0,
    ]
}

fn mul(x: &Mat, y: &Mat) -> Mat {
    let mut out = [0.0; 16];
    for i in 0..4 {
        for j in 0..4 {
            out[4 * i + j] = (0..4).map(|k| x[4 * i + k] * y[4 * k + j]).sum();
        }
    }
    out
}

/// The SDK's matrix → [x, y, z (mm), rx, ry, rz (deg)] (its `__MatrixToeula`).
fn to_pose(t: &Mat) -> [f64; 6] {
    let deg = 180.0 / PI;
    let (x, y, z) = (t[3], t[7], t[11]);
    if t[8] < -1.0 + 0.0001 {
        [x, y, z, t[1].atan2(t[5]) * deg, 90.0, 0.0]
    } else if t[8] > 1.0 - 0.0001 {
        [x, y, z, -t[1].atan2(t[5]) * deg, -90.0, 0.0]
    } else {
        let bt = (-t[8]).atan2((t[0] * t[0] + t[4] * t[4]).sqrt());
        let c = bt.cos();
        let rz = (t[4] / c).atan2(t[0] / c) * deg;
        let rx = (t[9] / c).atan2(t[10] / c) * deg;
        [x, y, z, rx, bt * deg, rz]
    }
}

/// End-effector pose for joint angles in rad: [x, y, z] mm, [rx, ry, rz] deg.
pub fn forward(joints_rad: &[f64; 6]) -> [f64; 6] {
    let mut t = link(ALPHA[0], A[0], joints_rad[0] + THETA[0], D[0]);
    for i in 1..6 {
        t = mul(&t, &link(ALPHA[i], A[i], joints_rad[i] + THETA[i], D[i]));
    }
    to_pose(&t)
}
