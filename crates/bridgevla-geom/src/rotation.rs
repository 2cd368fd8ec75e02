//! Rotations as the reference implementation handles them: quaternions in xyzw order
//! with `w >= 0`, Euler angles in scipy's extrinsic `'xyz'` convention, and the
//! per-axis discretisation into bins that the rotation head predicts.
//!
//! Euler conversion follows scipy's `Rotation.as_euler` (Bernardes & Viollet 2022),
//! including its choice in gimbal lock (third angle set to zero), so that the bins
//! computed here equal the bins the reference computes for the same quaternion.

use crate::{GeomError, Result};
use glam::DQuat;
use std::f64::consts::PI;

/// scipy's threshold for detecting gimbal lock in `as_euler`.
const GIMBAL_EPS: f64 = 1e-7;

/// Euler angles in radians, scipy's extrinsic `'xyz'`: the rotation is
/// `Rz(yaw) * Ry(pitch) * Rx(roll)`; each angle lies in `[-pi, pi]`, pitch in `[-pi/2, pi/2]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EulerXyz {
    pub roll: f64,
    pub pitch: f64,
    pub yaw: f64,
}

impl EulerXyz {
    /// From degrees.
    pub fn from_degrees(roll: f64, pitch: f64, yaw: f64) -> Self {
        Self {
            roll: roll.to_radians(),
            pitch: pitch.to_radians(),
            yaw: yaw.to_radians(),
        }
    }

    /// `[roll, pitch, yaw]` in degrees.
    pub fn to_degrees(self) -> [f64; 3] {
        [
            self.roll.to_degrees(),
            self.pitch.to_degrees(),
            self.yaw.to_degrees(),
        ]
    }

    /// The rotation, as scipy's `Rotation.from_euler('xyz', ...)`.
    pub fn to_quat(self) -> DQuat {
        DQuat::from_rotation_z(self.yaw)
            * DQuat::from_rotation_y(self.pitch)
            * DQuat::from_rotation_x(self.roll)
    }

    /// The angles of a unit quaternion, as scipy's `Rotation.as_euler('xyz')`.
    pub fn from_quat(q: DQuat) -> Self {
        // Extrinsic 'xyz': axes i=x, j=y, k=z, an even permutation (sign +1).
        let (qx, qy, qz, qw) = (q.x, q.y, q.z, q.w);
        let a = qw - qy;
        let b = qx + qz;
        let c = qy + qw;
        let d = qz - qx;
        let mut second = 2.0 * c.hypot(d).atan2(a.hypot(b));
        let locked_zero = second.abs() <= GIMBAL_EPS;
        let locked_pi = (second - PI).abs() <= GIMBAL_EPS;
        let half_sum = b.atan2(a);
        let half_diff = d.atan2(c);
        let (first, third) = if locked_zero {
            (2.0 * half_sum, 0.0)
        } else if locked_pi {
            // Extrinsic sequences negate the difference in this case.
            (-2.0 * half_diff, 0.0)
        } else {
            (half_sum - half_diff, half_sum + half_diff)
        };
        second -= PI / 2.0;
        Self {
            roll: wrap_pi(first),
            pitch: wrap_pi(second),
            yaw: wrap_pi(third),
        }
    }
}

fn wrap_pi(angle: f64) -> f64 {
    if angle < -PI {
        angle + 2.0 * PI
    } else if angle > PI {
        angle - 2.0 * PI
    } else {
        angle
    }
}

/// Normalises a quaternion and flips its sign so that `w >= 0` (the reference's
/// canonical form). Errors on a zero or non-finite quaternion.
pub fn canonical_quat(q: DQuat) -> Result<DQuat> {
    let norm = q.length();
    if !norm.is_finite() || norm < 1e-12 {
        return Err(GeomError::DegenerateQuaternion([q.x, q.y, q.z, q.w]));
    }
    let q = q / norm;
    Ok(if q.w < 0.0 { -q } else { q })
}

/// The reference's discretisation of orientation: Euler `'xyz'` in degrees plus 180,
/// `bins` bins per axis of `360 / bins` degrees, the last bin wrapping to 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RotationBins {
    bins: usize,
}

impl Default for RotationBins {
    /// 72 bins of 5 degrees, as the paper.
    fn default() -> Self {
        Self { bins: 72 }
    }
}

impl RotationBins {
    /// `bins` bins per axis; must divide 360 degrees into at least 2 bins.
    pub fn new(bins: usize) -> Result<Self> {
        if bins < 2 {
            return Err(GeomError::NotPositive {
                what: "number of rotation bins minus one",
                value: bins as f64 - 1.0,
            });
        }
        Ok(Self { bins })
    }

    /// Bins per axis.
    pub fn bins(&self) -> usize {
        self.bins
    }

    /// Width of one bin in degrees.
    pub fn resolution_deg(&self) -> f64 {
        360.0 / self.bins as f64
    }

    /// Bins `[x, y, z]` of a quaternion (any sign or norm). A pitch within one degree
    /// of +-90 is snapped to +-90 first, as the reference does to avoid gimbal noise.
    pub fn quat_to_bins(&self, q: DQuat) -> Result<[usize; 3]> {
        let q = canonical_quat(q)?;
        let mut deg = EulerXyz::from_quat(q).to_degrees();
        if deg[1] > 89.0 && deg[1] < 91.0 {
            deg[1] = 90.0;
        } else if deg[1] > -91.0 && deg[1] < -89.0 {
            deg[1] = -90.0;
        }
        let res = self.resolution_deg();
        Ok(deg.map(|d| {
            // numpy's `around` rounds half to even; so does `round_ties_even`.
            let bin = ((d + 180.0) / res).round_ties_even() as usize;
            if bin >= self.bins {
                bin - self.bins
            } else {
                bin
            }
        }))
    }

    /// The quaternion (canonical, `w >= 0`) at the centre of bins `[x, y, z]`.
    pub fn bins_to_quat(&self, bins: [usize; 3]) -> Result<DQuat> {
        for (axis, &bin) in bins.iter().enumerate() {
            if bin >= self.bins {
                return Err(GeomError::BinOutOfRange {
                    axis,
                    bin,
                    bins: self.bins,
                });
            }
        }
        let res = self.resolution_deg();
        let [x, y, z] = bins.map(|b| b as f64 * res - 180.0);
        canonical_quat(EulerXyz::from_degrees(x, y, z).to_quat())
    }
}

/// The angle in radians of the rotation that takes `a` to `b`.
pub fn angle_between(a: DQuat, b: DQuat) -> f64 {
    let dot = (a.normalize().dot(b.normalize())).abs().min(1.0);
    2.0 * dot.acos()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn hand_computed_rotations() {
        // 90 degrees about z: x-axis goes to y-axis.
        let q = EulerXyz::from_degrees(0.0, 0.0, 90.0).to_quat();
        let v = q * glam::DVec3::X;
        assert!(v.abs_diff_eq(glam::DVec3::Y, 1e-12), "{v}");
        let s = std::f64::consts::FRAC_1_SQRT_2;
        assert!(q.abs_diff_eq(DQuat::from_xyzw(0.0, 0.0, s, s), 1e-12));
        // Extrinsic order: first roll about x, then yaw about the fixed z.
        let q = EulerXyz::from_degrees(90.0, 0.0, 90.0).to_quat();
        // z-axis: roll(90) sends z to -y, yaw(90) sends -y to +x.
        assert!((q * glam::DVec3::Z).abs_diff_eq(glam::DVec3::X, 1e-12));
        // 180 about x: (1, 0, 0, 0) xyzw.
        let q = EulerXyz::from_degrees(180.0, 0.0, 0.0).to_quat();
        assert!(q.abs_diff_eq(DQuat::from_xyzw(1.0, 0.0, 0.0, 0.0), 1e-12));
    }

    #[test]
    fn euler_round_trip_away_from_gimbal_lock() {
        let e = EulerXyz::from_degrees(10.0, -20.0, 30.0);
        let back = EulerXyz::from_quat(e.to_quat());
        for (a, b) in e.to_degrees().iter().zip(back.to_degrees()) {
            assert!(close(*a, b, 1e-9), "{a} vs {b}");
        }
    }

    #[test]
    fn canonical_sign_and_errors() {
        let q = canonical_quat(DQuat::from_xyzw(0.0, 0.0, 0.0, -2.0)).unwrap();
        assert_eq!(q, DQuat::IDENTITY);
        assert!(canonical_quat(DQuat::from_xyzw(0.0, 0.0, 0.0, 0.0)).is_err());
        assert!(canonical_quat(DQuat::from_xyzw(f64::NAN, 0.0, 0.0, 1.0)).is_err());
    }

    #[test]
    fn bins_of_identity_and_wrap() {
        let bins = RotationBins::default();
        // Identity: Euler 0 -> 180 deg -> bin 36.
        assert_eq!(bins.quat_to_bins(DQuat::IDENTITY).unwrap(), [36, 36, 36]);
        // Roll of 180 deg -> 360 -> bin 72, which wraps to 0.
        let q = EulerXyz::from_degrees(180.0, 0.0, 0.0).to_quat();
        assert_eq!(bins.quat_to_bins(q).unwrap()[0], 0);
        // Half-way between bins rounds to even: 2.5 deg -> 182.5 / 5 = 36.5 -> 36.
        let q = EulerXyz::from_degrees(0.0, 0.0, 2.5).to_quat();
        assert_eq!(bins.quat_to_bins(q).unwrap()[2], 36);
        assert!(matches!(
            bins.bins_to_quat([0, 72, 0]),
            Err(GeomError::BinOutOfRange { axis: 1, .. })
        ));
        assert!(RotationBins::new(1).is_err());
    }

    #[test]
    fn gimbal_snap() {
        // With 5-degree bins any pitch in (89, 91) lands in bin 54 anyway; with
        // 1-degree bins the snap shows: 89.4 + 180 would round to 269, snapped it is 270.
        let bins = RotationBins::new(360).unwrap();
        let q = EulerXyz::from_degrees(0.0, 89.4, 0.0).to_quat();
        assert_eq!(bins.quat_to_bins(q).unwrap()[1], 270);
        let q = EulerXyz::from_degrees(0.0, -89.4, 0.0).to_quat();
        assert_eq!(bins.quat_to_bins(q).unwrap()[1], 90);
        let q = EulerXyz::from_degrees(0.0, 88.6, 0.0).to_quat();
        assert_eq!(bins.quat_to_bins(q).unwrap()[1], 269);
    }

    /// Same rotation (q or -q) to within `tol` per component.
    fn same_rotation(a: DQuat, b: DQuat, tol: f64) -> bool {
        a.abs_diff_eq(b, tol) || a.abs_diff_eq(-b, tol)
    }

    /// Rows written by `scripts/gen_rotation_table.py` with scipy.
    #[test]
    fn matches_scipy_table() {
        let text = include_str!("../tests/data/scipy_rotations.json");
        let table: serde_json::Value = serde_json::from_str(text).unwrap();
        let bins = RotationBins::default();
        let rows = table["rows"].as_array().unwrap();
        assert!(rows.len() >= 200, "table too small: {}", rows.len());
        for (i, row) in rows.iter().enumerate() {
            let get = |k: &str| -> Vec<f64> {
                row[k]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap())
                    .collect()
            };
            let q_in = get("quat");
            let q = DQuat::from_xyzw(q_in[0], q_in[1], q_in[2], q_in[3]);
            let euler = EulerXyz::from_quat(canonical_quat(q).unwrap()).to_degrees();
            let expect = get("euler_deg");
            for a in 0..3 {
                // Angles of +-180 are the same rotation; compare on the circle.
                let mut d = (euler[a] - expect[a]).abs();
                d = d.min((360.0 - d).abs());
                assert!(d < 1e-6, "row {i} axis {a}: {euler:?} vs scipy {expect:?}");
            }
            let expect_bins: Vec<usize> = get("bins").iter().map(|&b| b as usize).collect();
            assert_eq!(
                bins.quat_to_bins(q).unwrap().to_vec(),
                expect_bins,
                "row {i}: quat {q_in:?}"
            );
            let back = bins
                .bins_to_quat([expect_bins[0], expect_bins[1], expect_bins[2]])
                .unwrap();
            let expect_back = get("bins_quat");
            let eb = canonical_quat(DQuat::from_xyzw(
                expect_back[0],
                expect_back[1],
                expect_back[2],
                expect_back[3],
            ))
            .unwrap();
            assert!(
                same_rotation(back, eb, 1e-12),
                "row {i}: bins->quat {back:?} vs scipy {eb:?}"
            );
            let e_in = get("from_euler_deg");
            let q_from = EulerXyz::from_degrees(e_in[0], e_in[1], e_in[2]).to_quat();
            let q_expect = get("from_euler_quat");
            let qe = DQuat::from_xyzw(q_expect[0], q_expect[1], q_expect[2], q_expect[3]);
            assert!(
                same_rotation(q_from, qe, 1e-12),
                "row {i}: from_euler {e_in:?}"
            );
        }
    }

    fn any_quat() -> impl Strategy<Value = DQuat> {
        (-1.0f64..1.0, -1.0f64..1.0, -1.0f64..1.0, -1.0f64..1.0)
            .prop_filter("non-degenerate", |(x, y, z, w)| {
                x * x + y * y + z * z + w * w > 1e-3
            })
            .prop_map(|(x, y, z, w)| DQuat::from_xyzw(x, y, z, w).normalize())
    }

    proptest! {
        #[test]
        fn bins_round_trip_within_half_a_bin(q in any_quat()) {
            let bins = RotationBins::default();
            let b = bins.quat_to_bins(q).unwrap();
            let back = bins.bins_to_quat(b).unwrap();
            let e_in = EulerXyz::from_quat(canonical_quat(q).unwrap()).to_degrees();
            let e_back = EulerXyz::from_quat(back).to_degrees();
            if e_in[1].abs() < 85.0 {
                // Away from gimbal lock each angle is within half a bin (2.5 deg).
                for a in 0..3 {
                    let mut d = (e_in[a] - e_back[a]).abs();
                    d = d.min(360.0 - d);
                    prop_assert!(d <= 2.5 + 1e-9, "axis {} {:?} -> {:?} -> {:?}", a, e_in, b, e_back);
                }
            }
            // Everywhere: near gimbal lock roll and yaw act about one axis, so their
            // half-bin errors add (5 deg), plus half a bin of pitch and the one-degree snap.
            let limit = 5.0 + 2.5 + 1.0;
            prop_assert!(angle_between(q, back).to_degrees() <= limit);
        }

        #[test]
        fn euler_round_trip(q in any_quat()) {
            let e = EulerXyz::from_quat(canonical_quat(q).unwrap());
            prop_assert!(angle_between(e.to_quat(), q) < 1e-7);
        }
    }
}
